"""kvd.agents."""
