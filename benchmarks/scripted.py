"""The scripted (ground-truth) controller on arch-I and on random phantoms: moves and success.

Prints ``key: value`` lines: ``moves_arch-I_T`` and ``success_arch-I_T`` for each target on the
default phantom (episode seeds 0..E-1, median moves), then ``sr_random_T``, ``median_moves_random_T``
and ``failed_random_T`` over ``Phantom.random(FIRST .. FIRST+N-1)`` (one episode each), and
``sr_type_A_T`` per arch type A. ``--arch-types bovine`` takes the first N phantoms of those
types from FIRST on instead. Run by hand: ``python -m benchmarks.scripted [--phantoms 20]
[--first-seed 0] [--arch-types bovine] [--episodes 0] [--max-moves 50] [--success-region section]``;
keep seeds below 10000
(10000-99999 are reserved for independent checks).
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
    parser.add_argument("--arch-types", nargs="+", default=None, help="I II III bovine")
    parser.add_argument(
        "--randomize-wire",
        action="store_true",
        help="a guidewire drawn per episode from `kvd train --randomize wire`'s ranges",
    )
    parser.add_argument(
        "--max-moves",
        type=int,
        default=400,
        help="moves the controller may make per episode (default 400; the env's episodes have 50)",
    )
    parser.add_argument(
        "--success-region",
        choices=("point", "section"),
        default="point",
        help="what counts as arrived: the target point (paper, default) or the target's "
        "cross-section of the lumen (ScriptedConfig.success_region)",
    )
    args = parser.parse_args()
    if args.max_moves < 1:
        raise SystemExit("--max-moves must be >= 1")
    if args.first_seed + args.phantoms > 10000 and args.first_seed < 100000:
        raise SystemExit("seeds 10000-99999 are reserved for independent checks")

    import numpy as np
    from tqdm import tqdm

    from kvd.evaluation.generalization import select_seeds
    from kvd.experts.scripted import ScriptedConfig, drive_to_target
    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform

    scripted = ScriptedConfig(max_steps=args.max_moves, success_region=args.success_region)

    def new_wire(plat, seed: int) -> None:
        """Draw the episode's wire (``--randomize-wire``): the env's randomization code."""
        if not args.randomize_wire:
            return
        import dataclasses

        from kvd.config import RandomizationConfig
        from kvd.envs.randomization import draw
        from kvd.sim.rod import RodConfig

        base = RodConfig()  # the platforms here are built with the default wire
        d = draw(
            RandomizationConfig.groups(["wire"]),
            np.random.default_rng(seed),
            base_rod=base,
            phantom=None,
        )
        plat.set_wire(dataclasses.replace(base, **d.rod))
        wires.append(d.rod)

    wires: list[dict] = []

    camera = CameraConfig(width_px=612, height_px=512)
    t0 = time.perf_counter()
    plat = SimPlatform(Phantom.default(), camera=camera)
    for target in args.targets if args.episodes > 0 else []:
        moves, ok = [], 0
        for ep in range(args.episodes):
            new_wire(plat, ep)
            plat.reset(seed=ep)
            res = drive_to_target(plat, target, scripted)
            moves.append(res.steps)
            ok += int(res.success)
        print(f"moves_arch-I_{target}: {np.median(moves):.0f} ({' '.join(map(str, moves))})")
        print(f"success_arch-I_{target}: {ok}/{args.episodes}")
    results: dict[str, tuple[list[int], list[int]]] = {t: ([], []) for t in args.targets}
    by_type: dict[tuple[str, str], list[bool]] = {}
    seeds = select_seeds(args.first_seed, args.phantoms, args.arch_types)
    for seed in tqdm(seeds, desc="random phantoms", leave=False):
        phantom = Phantom.random(seed)
        plat = SimPlatform(phantom, camera=camera)
        for k, target in enumerate(args.targets):
            new_wire(plat, 1000 * seed + k)
            plat.reset(seed=0)
            res = drive_to_target(plat, target, scripted)
            moves, failed = results[target]
            by_type.setdefault((phantom.arch_type, target), []).append(bool(res.success))
            if args.randomize_wire and not res.success:
                print(f"missed: seed {seed} {target} with {wires[-1]}")
            if res.success:
                moves.append(res.steps)
            else:
                failed.append(seed)
    print(
        f"phantoms: {len(seeds)} (seeds {seeds[0]}-{seeds[-1]}, types {args.arch_types or 'all'})"
    )
    for target, (moves, failed) in results.items():
        print(f"sr_random_{target}: {1.0 - len(failed) / len(seeds):.2f}")
        print(f"median_moves_random_{target}: {np.median(moves) if moves else float('nan'):.0f}")
        print(f"failed_random_{target}: {' '.join(map(str, failed)) or '-'}")
    for (arch, target), ok in sorted(by_type.items()):
        print(f"sr_type_{arch}_{target}: {np.mean(ok):.2f} ({sum(ok)}/{len(ok)})")
    print(f"wall_s: {time.perf_counter() - t0:.0f}")


if __name__ == "__main__":
    main()
