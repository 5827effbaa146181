"""Agents: frozen pre-trained encoders, the SAC ablation variants, training with resume.

Import-light: torch and stable-baselines3 load when a name is first used.
"""

from __future__ import annotations

import importlib
from typing import Any

from kvd.agents.variants import VARIANT_NAMES

_LAZY = {
    "ENCODERS": "encoders",
    "DEFAULT_ENCODER": "encoders",
    "EncoderSpec": "encoders",
    "EncoderWrapper": "encoders",
    "FrozenEncoder": "encoders",
    "VARIANTS": "sac",
    "Variant": "sac",
    "TrainConfig": "sac",
    "TrainResult": "sac",
    "latest_checkpoint": "sac",
    "make_env": "sac",
    "make_model": "sac",
    "train": "sac",
    "ProgressCallback": "callbacks",
    "ReplayCheckpointCallback": "callbacks",
}

__all__ = ["VARIANT_NAMES", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"kvd.agents.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
