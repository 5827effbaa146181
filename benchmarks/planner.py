"""The privileged lookahead planner on random arches: success by the section and the point, effort, speed.

For each phantom ``Phantom.random(seed)`` of the chosen arch types and each target, one episode
from ``SimPlatform.reset(seed=--episode-seed)``: the planner (:mod:`kvd.experts.lookahead`) acts
in the env's action space (S, R, the movement range) for at most ``--steps`` moves, aiming at the
target's cross-section first and then at the point. Prints ``key: value`` lines, overall and per
arch type: ``sr_section_T`` (the tip within delta of the target's cross-section of the lumen
inside the target branch, ground truth, mm), ``sr_point_T`` (within delta of the target point
in the image plane: the paper's criterion), ``median_steps_section_T`` / ``median_steps_point_T``
(over the successes), ``movement_ratio_T`` (mean wire moved at the robot, pushes and pulls, over
the tip's start distance to the target along the centreline tree, up to the section),
``retraction_mm_T`` (mean pulled back, up to the section), ``missed_T`` (seeds), and the
planner's ``decisions_per_s`` and seconds per decision (the process's CPU time: mean, p90, max;
and wall time, which other work on the machine inflates), overall and for the decisions aimed
at the section and at the point (after the section). Every miss gets a picture
``SEED_TARGET.png`` under ``--out`` (the tip's path, the wire at its closest approach and at the
end, over the first frame) and a ``closest_T`` line (nearest approach to the section and to the
point, mm; inf for the section: never in the target branch).

Run by hand: ``nice -n 10 python -m benchmarks.planner [--phantoms 20] [--first-seed 5000]
[--arch-types I II] [--targets LSA LCA BCA] [--steps 50] [--workers 1] [--out DIR]``; keep seeds
below 10000 (10000-99999 are reserved for independent checks).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

CAMERA_PX = (612, 512)  # the env's default frame size (delta stays 40 px of the 2448 px frame)


def _episodes(job: tuple[int, tuple[str, ...], dict]) -> list[dict]:
    """All targets on one phantom (runs in a worker process)."""
    seed, targets, opts = job
    import numpy as np

    from kvd.experts.lookahead import LookaheadPlanner, run_episode
    from kvd.phantom import Phantom
    from kvd.robot import ActionLimits
    from kvd.sim import CameraConfig, SimPlatform

    limits = ActionLimits(
        max_translation_mm=opts["S"],
        max_rotation_deg=opts["R"],
        forward_range_mm=opts["forward"],
        backward_range_mm=opts["backward"],
    )
    phantom = Phantom.random(seed)
    plat = SimPlatform(
        phantom, camera=CameraConfig(width_px=CAMERA_PX[0], height_px=CAMERA_PX[1]), limits=limits
    )
    planner = LookaheadPlanner()
    rows = []
    for target in targets:
        plat.reset(seed=opts["episode_seed"])
        frame = plat.capture() if opts["out"] else None
        res = run_episode(plat, target, planner, limits=limits, max_steps=opts["steps"])
        n_sec = res.steps_section or len(res.translations_mm)
        upto = np.asarray(res.translations_mm[:n_sec])
        row = dict(
            seed=seed,
            arch=phantom.arch_type,
            target=target,
            steps_section=res.steps_section,
            steps_point=res.steps_point,
            moved_mm=float(np.abs(upto).sum()),
            retraction_mm=float(-np.minimum(upto, 0.0).sum()),
            path_mm=res.path_mm,
            closest_section_mm=res.closest_section_mm,
            closest_point_mm=res.closest_point_mm,
            closest_step=res.closest_step,
            tolerance_mm=res.tolerance_mm,
            decision_s=res.decision_s,
            decision_cpu_s=res.decision_cpu_s,
            aims=res.aims,
            rehearsed=res.rehearsed,
            out_of_range=res.out_of_range,
            steps=len(res.translations_mm),
        )
        if opts["out"] and (res.steps_section is None or res.steps_point is None):
            row["picture"] = str(
                _picture(plat, phantom, target, res, frame, Path(opts["out"]), seed)
            )
        rows.append(row)
    return rows


def _picture(plat, phantom, target, res, frame, out: Path, seed: int) -> Path:
    """The miss: first frame, the path to the target, the tip's way, the wire at its closest
    approach (orange) and at the end (red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from kvd.phantom.navigation import target_path_mm

    cal = plat.calibration
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.imshow(frame, cmap="gray", vmin=0, vmax=255)
    path, _ = target_path_mm(phantom, target)
    pp = cal.mm_to_px(path[:, :2])
    ax.plot(pp[:, 0], pp[:, 1], "-", color="tab:blue", lw=1, alpha=0.7, label="centre line")
    ax.plot(res.tip_px[:, 0], res.tip_px[:, 1], ".-", color="yellow", ms=3, lw=0.6, label="tip")
    if len(res.wire_closest_mm):
        wc = cal.mm_to_px(res.wire_closest_mm[:, :2])
        ax.plot(wc[:, 0], wc[:, 1], "-", color="orange", lw=1.2, label="wire, closest")
    we = cal.mm_to_px(np.asarray(plat.ground_truth().wire_mm)[:, :2])
    ax.plot(we[:, 0], we[:, 1], "-", color="red", lw=1.2, label="wire, end")
    goal = cal.mm_to_px(np.asarray(phantom.targets_mm[target])[:2])
    ax.plot([goal[0]], [goal[1]], "x", color="lime", ms=9, mew=2, label=target)
    sec = "-" if res.steps_section is None else res.steps_section
    pt = "-" if res.steps_point is None else res.steps_point
    ax.set_title(
        f"seed {seed} ({phantom.arch_type}) {target}: section {sec}, point {pt} steps; closest "
        f"{res.closest_section_mm:.1f} / {res.closest_point_mm:.1f} mm (delta {res.tolerance_mm:.1f})",
        fontsize=8,
    )
    ax.legend(fontsize=6, loc="lower right")
    ax.axis("off")
    file = out / f"{seed}_{target}.png"
    fig.savefig(file, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return file


def _report(rows: list[dict], targets: tuple[str, ...], prefix: str = "") -> None:
    import numpy as np

    for target in targets:
        r = [x for x in rows if x["target"] == target]
        if not r:
            continue
        n = len(r)
        sec = [x for x in r if x["steps_section"] is not None]
        pt = [x for x in r if x["steps_point"] is not None]
        print(f"{prefix}sr_section_{target}: {len(sec) / n:.2f} ({len(sec)}/{n})")
        print(f"{prefix}sr_point_{target}: {len(pt) / n:.2f} ({len(pt)}/{n})")
        med = np.median([x["steps_section"] for x in sec]) if sec else math.nan
        print(f"{prefix}median_steps_section_{target}: {med:.0f}")
        med = np.median([x["steps_point"] for x in pt]) if pt else math.nan
        print(f"{prefix}median_steps_point_{target}: {med:.0f}")
        if sec:
            ratio = np.mean([x["moved_mm"] / x["path_mm"] for x in sec])
            print(f"{prefix}movement_ratio_{target}: {ratio:.2f}")
            print(
                f"{prefix}retraction_mm_{target}: {np.mean([x['retraction_mm'] for x in sec]):.1f}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--phantoms", type=int, default=20, help="arches (default 20)")
    parser.add_argument(
        "--first-seed", type=int, default=5000, help="first phantom seed (default 5000)"
    )
    parser.add_argument("--arch-types", nargs="+", default=["I", "II"], help="default I II")
    parser.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    parser.add_argument(
        "--steps", type=int, default=50, help="step budget per episode (default 50, the env's)"
    )
    parser.add_argument("--max-translation-mm", type=float, default=20.0, help="S (default 20)")
    parser.add_argument("--max-rotation-deg", type=float, default=90.0, help="R (default 90)")
    parser.add_argument("--forward-range-mm", type=float, default=400.0, help="d_f (default 400)")
    parser.add_argument("--backward-range-mm", type=float, default=20.0, help="d_b (default 20)")
    parser.add_argument(
        "--episode-seed", type=int, default=0, help="reset seed of every episode (default 0)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes (default 1; at most 2, on an idle machine)",
    )
    parser.add_argument(
        "--out", default="runs/planner", help="failure pictures (default runs/planner)"
    )
    args = parser.parse_args()
    if not 1 <= args.workers <= 2:
        raise SystemExit("--workers must be 1 or 2 (a 2-core machine shared with others)")
    if args.steps < 1 or args.phantoms < 1:
        raise SystemExit("--steps and --phantoms must be >= 1")
    if args.first_seed < 0 or (
        args.first_seed + args.phantoms > 10000 and args.first_seed < 100000
    ):
        raise SystemExit("seeds 10000-99999 are reserved for independent checks")

    import numpy as np
    from tqdm import tqdm

    from kvd.evaluation.generalization import select_seeds

    seeds = select_seeds(args.first_seed, args.phantoms, args.arch_types)
    if any(10000 <= s < 100000 for s in seeds):
        raise SystemExit(
            "the arch-type filter reached the reserved seeds 10000-99999; lower --phantoms"
        )
    opts = dict(
        S=args.max_translation_mm,
        R=args.max_rotation_deg,
        forward=args.forward_range_mm,
        backward=args.backward_range_mm,
        steps=args.steps,
        episode_seed=args.episode_seed,
        out=args.out,
    )
    jobs = [(s, tuple(args.targets), opts) for s in seeds]
    t0 = time.perf_counter()
    rows: list[dict] = []
    if args.workers == 1:
        for job in tqdm(jobs, desc="arches"):
            rows += _episodes(job)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            for out in tqdm(pool.imap(_episodes, jobs), total=len(jobs), desc="arches"):
                rows += out
    wall = time.perf_counter() - t0
    targets = tuple(args.targets)
    print(
        f"phantoms: {len(seeds)} (seeds {seeds[0]}-{seeds[-1]}, types {' '.join(args.arch_types)})"
    )
    print(
        f"steps: {args.steps}, S {args.max_translation_mm:g} mm, R {args.max_rotation_deg:g} deg, "
        f"range [-{args.backward_range_mm:g}, {args.forward_range_mm:g}] mm"
    )
    print(f"tolerance_mm: {rows[0]['tolerance_mm']:.2f}")
    _report(rows, targets)
    for arch in sorted({x["arch"] for x in rows}):
        _report([x for x in rows if x["arch"] == arch], targets, prefix=f"type_{arch}_")
    for target in targets:
        miss = [
            x
            for x in rows
            if x["target"] == target and (x["steps_section"] is None or x["steps_point"] is None)
        ]
        print(
            f"missed_section_{target}: {' '.join(str(x['seed']) for x in miss if x['steps_section'] is None) or '-'}"
        )
        print(
            f"missed_point_{target}: {' '.join(str(x['seed']) for x in miss if x['steps_point'] is None) or '-'}"
        )
        print(
            f"closest_{target}: "
            + (
                " ".join(
                    f"{x['seed']}:{x['closest_section_mm']:.1f}/{x['closest_point_mm']:.1f}"
                    f"{'(oor)' if x['out_of_range'] else ''}"
                    for x in miss
                )
                or "-"
            )
            + " (section/point mm; oor: left the movement range)"
        )
    reh = np.concatenate([x["rehearsed"] for x in rows])
    print(
        f"decisions: {len(reh)}, rehearsed moves per decision: {reh.mean():.1f} (max {reh.max():.0f})"
    )
    for aim in ("section", "point", None):
        sel = [
            (w, c)
            for x in rows
            for w, c, a in zip(x["decision_s"], x["decision_cpu_s"], x["aims"], strict=True)
            if aim is None or a == aim
        ]
        if not sel:
            continue
        wall_s, cpu_s = np.array(sel).T
        name = "" if aim is None else f"_{aim}"
        print(
            f"s_per_decision{name}: cpu mean {cpu_s.mean():.3f} p90 {np.quantile(cpu_s, 0.9):.3f} "
            f"max {cpu_s.max():.3f}; wall mean {wall_s.mean():.3f} ({len(sel)} decisions)"
        )
        print(f"decisions_per_s{name}: {1.0 / cpu_s.mean():.1f} (cpu, one core)")
    print(f"pictures: {args.out}")
    print(f"wall_s: {wall:.0f}")


if __name__ == "__main__":
    main()
