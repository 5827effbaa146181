"""Compile kvd's numba kernels once and cache them on disk (``python -m kvd.warmup``).

numba compiles each kernel the first time it runs (40-90 s for the rod solver, lumen SDF,
distance transform and BDA-star together on this 2-core machine) and keeps the result in its
on-disk cache (``cache=True``), so only the very first run of a fresh install pays for it.
``scripts/setup.sh`` runs this, so a newcomer's first ``kvd demo`` is as fast as the second.
"""

from __future__ import annotations

import os
import time

from kvd.phantom import Phantom
from kvd.phantom.geometry import NAMED_PARAMS
from kvd.planning import BDAStarPlanner
from kvd.sim import CameraConfig, SimPlatform


def warm_numba_caches() -> float:
    """Run every numba kernel once on a small scene: phantom (lumen SDF), guidewire moves
    with wall contact, distance transform and a BDA-star plan. Returns the seconds taken."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    t0 = time.perf_counter()
    import numpy as np

    phantom = Phantom.from_params(NAMED_PARAMS["arch-I"])  # the lumen SDF kernels
    platform = SimPlatform(phantom, camera=CameraConfig(width_px=306, height_px=256))
    for t_mm, r_deg in ((20.0, 45.0), (20.0, -90.0), (20.0, 0.0), (-10.0, 30.0)):
        platform.move(t_mm, r_deg)  # the rod solver, in contact with the wall
    gt = platform.ground_truth()
    planner = BDAStarPlanner(np.asarray(gt.lumen_mask, dtype=bool))
    target = platform.calibration.mm_to_px(np.asarray(phantom.targets_mm["LSA"])[:2])
    planner.plan(gt.tip_px, target)
    phantom.sdf.query(phantom.start_position_mm[None])
    return time.perf_counter() - t0


def main() -> None:
    print(
        "compiling kvd's numba kernels into their on-disk cache (40-90 s on 2 cores the first time)"
    )
    seconds = warm_numba_caches()
    print(f"done in {seconds:.0f} s: later runs load the compiled kernels")


if __name__ == "__main__":
    main()
