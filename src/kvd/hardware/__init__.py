"""kvd.hardware."""
