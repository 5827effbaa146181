"""kvd.envs."""
