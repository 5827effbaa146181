"""Agents: frozen pre-trained encoders, SAC policies and their training, loading and export.

- :mod:`~kvd.agents.encoders`: the frozen pre-trained CNNs (the paper's PC).
- :mod:`~kvd.agents.policies`: SB3 policy keywords and features extractors.
- :mod:`~kvd.agents.envs`: the env a policy trains and runs in.
- :mod:`~kvd.agents.run_folder`: every file name of a run.
- :mod:`~kvd.agents.train`: the training loop, starting weights, resume.
- :mod:`~kvd.agents.loading`, :mod:`~kvd.agents.export`: trained policies in and out.
- :mod:`~kvd.agents.demos`: scripted demonstrations for the replay buffer.

Import-light: torch and stable-baselines3 load when a name is first used.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "ENCODERS": "encoders",
    "DEFAULT_ENCODER": "encoders",
    "EncoderSpec": "encoders",
    "EncoderWrapper": "encoders",
    "FrozenEncoder": "encoders",
    "RunFolder": "run_folder",
    "TrainResult": "train",
    "make_env": "envs",
    "make_model": "train",
    "train": "train",
    "load_policy": "loading",
    "make_run_env": "loading",
    "LoadedPolicy": "loading",
    "ProgressCallback": "callbacks",
    "ReplayCheckpointCallback": "callbacks",
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"kvd.agents.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
