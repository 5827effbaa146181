"""kvd.perception."""
