"""Shared test settings: a tiny SAC configuration and a tiny trained policy on the fake platform."""

from __future__ import annotations

from pathlib import Path
from typing import Any

# Tiny SAC settings (test-cnn encoder, 40 px observations) that train in seconds.
TINY_TRAIN: dict[str, Any] = dict(
    batch_size=32,
    learning_starts=50,
    train_freq=4,
    encoder="test-cnn",
    obs_size_px=40,
    net_arch=(32, 32),
    buffer_size=1000,
    checkpoint_every=0,
    eval_every=0,
    env={"max_episode_steps": 20},
)


def train_tiny_policy(out: Path, max_episode_steps: int = 20, variant: str = "kvd") -> Path:
    """A 40-step SAC run folder on the fake platform (enough to load and run a policy)."""
    from kvd.agents.sac import TrainConfig, train
    from kvd.envs.testing import FakePlatform

    cfg = TrainConfig(
        **{
            **TINY_TRAIN,
            "variant": variant,
            "total_steps": 40,
            "batch_size": 8,
            "learning_starts": 20,
            "net_arch": (8, 8),
            "buffer_size": 100,
            "progress": False,
            "env": {"max_episode_steps": max_episode_steps},
        }
    )
    train(cfg, out, platform_factory=FakePlatform)
    return out


def fuzz_examples(share: float) -> int:
    """Examples for a fuzz test: ``share`` of the hypothesis profile's ``max_examples``
    (default profile 100, ``HYPOTHESIS_PROFILE=slow`` 5000; tests/conftest.py)."""
    from hypothesis import settings

    return max(5, round(share * settings().max_examples))
