"""Shared fixtures: a tiny two-seed reproduce cell (LSA kvd) run once per session, locally."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.helpers import TINY_TRAIN


def two_seed_config(**kw: Any) -> Any:
    """LSA kvd with seeds 0 and 1, 240 tiny steps each, a checkpoint every 80."""
    from kvd.evaluation.reproduce import ReproduceConfig

    fields: dict[str, Any] = dict(
        targets=("LSA",),
        variants=("kvd",),
        seeds=(0, 1),
        steps=240,
        episodes=1,
        train_overrides={**TINY_TRAIN, "checkpoint_every": 80},
        probe_steps=0,
        progress=False,
        poll_s=0.5,
    )
    return ReproduceConfig(**{**fields, **kw})


@pytest.fixture(scope="session")
def two_seed_local(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """``(folder, ReproduceResult)`` of :func:`two_seed_config` on the local backend."""
    from kvd.envs.testing import FakePlatform
    from kvd.evaluation.reproduce import reproduce

    out = tmp_path_factory.mktemp("two_seed_local")
    return out, reproduce(two_seed_config(), out, platform_factory=FakePlatform)
