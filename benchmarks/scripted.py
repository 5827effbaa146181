"""The scripted (ground-truth) controller on arch-I and on random phantoms: moves and success.

Prints ``key: value`` lines: ``moves_arch-I_T`` and ``success_arch-I_T`` for each target on the
default phantom (episode seeds 0..E-1, median moves), then ``sr_random_T``, ``median_moves_random_T``
and ``failed_random_T`` over ``Phantom.random(FIRST .. FIRST+N-1)`` (one episode each).
Run by hand: ``python -m benchmarks.scripted [--phantoms 20] [--first-seed 0]``; keep seeds
below 10000 (10000-99999 are reserved for independent checks).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--phantoms", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5, help="episodes per target on arch-I")
    parser.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    args = parser.parse_args()
    if args.first_seed + args.phantoms > 10000 and args.first_seed < 100000:
        raise SystemExit("seeds 10000-99999 are reserved for independent checks")

    import numpy as np
    from tqdm import tqdm

    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform
    from kvd.sim.scripted import drive_to_target

    camera = CameraConfig(width_px=612, height_px=512)
    t0 = time.perf_counter()
    plat = SimPlatform(Phantom.default(), camera=camera)
    for target in args.targets:
        moves, ok = [], 0
        for ep in range(args.episodes):
            plat.reset(seed=ep)
            res = drive_to_target(plat, target)
            moves.append(res.steps)
            ok += int(res.success)
        print(f"moves_arch-I_{target}: {np.median(moves):.0f} ({' '.join(map(str, moves))})")
        print(f"success_arch-I_{target}: {ok}/{args.episodes}")
    results: dict[str, tuple[list[int], list[int]]] = {t: ([], []) for t in args.targets}
    seeds = range(args.first_seed, args.first_seed + args.phantoms)
    for seed in tqdm(seeds, desc="random phantoms", leave=False):
        plat = SimPlatform(Phantom.random(seed), camera=camera)
        for target in args.targets:
            plat.reset(seed=0)
            res = drive_to_target(plat, target)
            moves, failed = results[target]
            if res.success:
                moves.append(res.steps)
            else:
                failed.append(seed)
    for target, (moves, failed) in results.items():
        print(f"sr_random_{target}: {1.0 - len(failed) / args.phantoms:.2f}")
        print(f"median_moves_random_{target}: {np.median(moves) if moves else float('nan'):.0f}")
        print(f"failed_random_{target}: {' '.join(map(str, failed)) or '-'}")
    print(f"wall_s: {time.perf_counter() - t0:.0f}")


if __name__ == "__main__":
    main()
