"""Fixtures shared across test folders (a phantom pool, a tiny two-seed reproduce cell) and
the hypothesis profiles of the fuzz tests.

``HYPOTHESIS_PROFILE=slow make test`` (or ``pytest tests -k fuzz``) runs every fuzz test with
50x the examples of the default profile; the default keeps ``make test`` fast.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

from tests.helpers import TINY_TRAIN

# Fuzz tests ask for a share of max_examples (tests.helpers.fuzz_examples), so one number
# per profile scales them all. No deadline: this machine is shared and timings vary 10x.
settings.register_profile(
    "default",
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.register_profile(
    "slow",
    max_examples=5000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="session")
def phantom_pool(tmp_path_factory):
    """A phantom pool of ``Phantom.random(0..2)``, built once per test session (~4 s)."""
    from kvd.phantom.pool import PhantomPool

    pool = PhantomPool(tmp_path_factory.mktemp("phantom_pool"))
    report = pool.build(range(3), jobs=1, progress=False, log=None)
    assert report.built == [0, 1, 2] and not report.failed
    return pool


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


@pytest.fixture
def default_sigint():
    """Python's own Ctrl-C handler for the test, whatever the runner inherited: a test runner
    started in the background of a non-interactive shell has SIGINT ignored, and then
    ``_thread.interrupt_main()`` does nothing."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)
