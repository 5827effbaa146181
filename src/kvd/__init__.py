"""kvd: knowledge-driven visual guidance for autonomous robotic guidewire navigation."""

__version__ = "0.1.0"

from kvd.registration import register_envs as _register_envs  # noqa: E402

_register_envs()  # gymnasium ids, cheaply (kvd.registration imports no env code)
