"""Fixtures shared across test folders."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def phantom_pool(tmp_path_factory):
    """A phantom pool of ``Phantom.random(0..2)``, built once per test session (~4 s)."""
    from kvd.phantom.pool import PhantomPool

    pool = PhantomPool(tmp_path_factory.mktemp("phantom_pool"))
    report = pool.build(range(3), jobs=1, progress=False, log=None)
    assert report.built == [0, 1, 2] and not report.failed
    return pool
