"""kvd: knowledge-driven visual guidance for autonomous robotic guidewire navigation."""

__version__ = "0.1.0"
