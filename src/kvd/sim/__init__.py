"""kvd.sim."""
