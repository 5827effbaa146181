"""Is the target point reachable at all? The ground-truth controller, then a search from where it stops.

The generalization targets count the paper's point (the tip within delta of a point on the
branch's centre line, in the image). The scripted controller reaches it in fewer arches than the
target's cross-section (docs/generalization.md, "A point target in a branch wider than delta"),
so this asks whether the point is out of reach of the wire or only of the controller: for each
arch it drives the scripted controller to the cross-section (``success_region='section'``, 400
moves), and where the tip is then in the target branch but not within delta of the point, it
searches on copies of the bench (``SimPlatform.state`` / ``set_state``) from that state: a pull
(0-14 mm), a rotation (-150..180 deg in 30 deg steps) and 1.5 mm pushes until the tip has gone
back to 8 mm past where it was, and spirals (1 mm pushes with 15-45 deg turns each), checking
the point after every move. An exhaustive search is not possible (the wire's state is
continuous); a miss here is "not found by this search", not a proof.

Prints ``point_T`` (the controller alone, counted at the point), ``section_T``, ``found_T`` (the
search found the point from the section's end state), ``reachable_T`` (point or found, the
lower bound on what any controller can reach from these starts), ``unreached_T`` (seeds) and
``closest_mm_T`` (over the unreached: the nearest in-plane approach to the point the search
made, and the tolerance). Run by hand: ``python -m benchmarks.reachability [--phantoms 100]
[--first-seed 5000] [--arch-types I II III] [--targets BCA]``; keep seeds below 10000 (10000-99999
are reserved for independent checks).
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

PULLS_MM = (0.0, 4.0, 8.0, 14.0)
ROTATIONS_DEG = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0)
PUSH_MM = 1.5
PAST_MM = 8.0  # pushes go on until this much past the start's insertion
SPIRALS_DEG = (15.0, -15.0, 30.0, -30.0, 45.0, -45.0)
SPIRAL_MOVES = 12


def search(platform, goal, tol_mm: float) -> tuple[bool, float, int]:
    """Search from the platform's state for a tip within ``tol_mm`` of ``goal`` in the image
    plane. Returns (found, closest in-plane distance, moves of the try that found it, else
    of all tries); restores the state."""
    import numpy as np

    from kvd.experts.scripted import clip_to_range

    def dist() -> float:
        return float(np.linalg.norm(platform.ground_truth().tip_mm[:2] - goal[:2]))

    saved = platform.state()
    closest, tried = dist(), 0
    r_max = platform.limits.max_rotation_deg
    tries: list[list[tuple[float, float]]] = []
    for pull in PULLS_MM:
        for rot in ROTATIONS_DEG:
            n_turn = math.ceil(abs(rot) / r_max - 1e-9)
            seq = [(-pull, 0.0)] if pull else []
            seq += [(0.0, rot / n_turn)] * n_turn if n_turn else []
            seq += [(PUSH_MM, 0.0)] * math.ceil((pull + PAST_MM) / PUSH_MM)
            tries.append(seq)
    tries += [[(1.0, r)] * SPIRAL_MOVES for r in SPIRALS_DEG]
    try:
        for seq in tries:
            platform.set_state(saved)
            for k, (t_mm, r_deg) in enumerate(seq):
                platform.move(clip_to_range(platform, t_mm), r_deg)
                tried += 1
                d = dist()
                closest = min(closest, d)
                if d <= tol_mm:
                    return True, d, k + 1
    finally:
        platform.set_state(saved)
    return False, closest, tried


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--phantoms", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=5000)
    parser.add_argument("--arch-types", nargs="+", default=["I", "II", "III"])
    parser.add_argument("--targets", nargs="+", default=["BCA"])
    args = parser.parse_args()
    if args.first_seed + args.phantoms > 10000 and args.first_seed < 100000:
        raise SystemExit("seeds 10000-99999 are reserved for independent checks")

    import numpy as np
    from tqdm import tqdm

    from kvd.evaluation.generalization import select_seeds
    from kvd.experts.scripted import ScriptedConfig, drive_to_target, tolerance_mm
    from kvd.phantom import Phantom
    from kvd.phantom.navigation import Locator
    from kvd.sim import CameraConfig, SimPlatform

    cfg = ScriptedConfig(success_region="section")
    camera = CameraConfig(width_px=612, height_px=512)
    seeds = select_seeds(args.first_seed, args.phantoms, args.arch_types)
    t0 = time.perf_counter()
    rows: dict[str, list[tuple[int, bool, bool, bool, float]]] = {t: [] for t in args.targets}
    extra: dict[str, list[int]] = {t: [] for t in args.targets}  # moves of the found tries
    tol = math.nan
    for seed in tqdm(seeds, desc="arches"):
        phantom = Phantom.random(seed)
        plat = SimPlatform(phantom, camera=camera)
        for target in args.targets:
            plat.reset(seed=0)
            res = drive_to_target(plat, target, cfg)
            tol = tolerance_mm(plat.calibration, cfg)
            goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
            point = res.final_distance_mm <= tol
            found, closest = point, res.final_distance_mm
            in_target = (
                Locator(phantom, target, cfg.commit_mm).where(plat.ground_truth().tip_mm).vessel
                == target
            )
            if not point and in_target:
                found, closest, moves = search(plat, goal, tol)
                if found:
                    extra[target].append(moves)
            rows[target].append((seed, point, bool(res.success), found, closest))
    print(
        f"phantoms: {len(seeds)} (seeds {seeds[0]}-{seeds[-1]}, types {' '.join(args.arch_types)})"
    )
    print(f"tolerance_mm: {tol:.2f}")
    for target, r in rows.items():
        n = len(r)
        print(f"point_{target}: {sum(x[1] for x in r) / n:.2f}")
        print(f"section_{target}: {sum(x[2] for x in r) / n:.2f}")
        print(f"found_{target}: {sum(x[3] and not x[1] for x in r)}")
        print(f"found_moves_{target}: {' '.join(map(str, extra[target])) or '-'}")
        print(f"reachable_{target}: {sum(x[3] for x in r) / n:.2f}")
        un = [x for x in r if not x[3]]
        print(f"unreached_{target}: {' '.join(str(x[0]) for x in un) or '-'}")
        print(
            f"closest_mm_{target}: {' '.join(f'{x[4]:.2f}' for x in un) or '-'} (tolerance {tol:.2f})"
        )
    print(f"wall_s: {time.perf_counter() - t0:.0f}")


if __name__ == "__main__":
    main()
