"""`python -m kvd.warmup` (run by scripts/setup.sh) leaves every numba kernel in the cache."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# Prints the cache index file of every numba kernel of kvd, one per line, "path exists".
_LIST = """
import importlib, os
from numba.core.registry import CPUDispatcher
for m in ("kvd.phantom.sdf", "kvd.phantom.lumen", "kvd.planning.ndt", "kvd.planning.bda_star",
          "kvd.sim._rod_energy", "kvd.sim._rod_kernels"):
    for name, obj in vars(importlib.import_module(m)).items():
        if isinstance(obj, CPUDispatcher) and obj.__module__ == m:
            p = obj._cache._cache_file._index_path
            print(m + "." + name, os.path.exists(p))
"""


def _python(code: str, **env: str) -> str:
    full = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", **env}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full)
    assert out.returncode == 0, out.stderr
    return out.stdout


def _uncached(**env: str) -> list[str]:
    rows = [line.split() for line in _python(_LIST, **env).splitlines()]
    assert len(rows) >= 15  # the rod solver, lumen, SDF, NDT and BDA-star kernels
    return [name for name, ok in rows if ok != "True"]


def test_warmup_runs_and_every_kernel_is_cached():
    from kvd.warmup import warm_numba_caches

    assert warm_numba_caches() > 0
    assert _uncached() == []


@pytest.mark.slow
def test_warmup_fills_a_cold_cache(tmp_path):
    # A fresh install: nothing cached, the warm-up compiles everything (~40-90 s here).
    cache = str(tmp_path / "numba")
    assert len(_uncached(NUMBA_CACHE_DIR=cache)) >= 15
    _python("from kvd.warmup import warm_numba_caches; warm_numba_caches()", NUMBA_CACHE_DIR=cache)
    assert _uncached(NUMBA_CACHE_DIR=cache) == []
