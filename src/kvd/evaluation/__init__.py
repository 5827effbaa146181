"""kvd.evaluation."""
