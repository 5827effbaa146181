"""kvd.planning."""
