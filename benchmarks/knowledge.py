"""Figures of the knowledge stage: planning speed and path centring, segmentation, tip detection."""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from collections.abc import Callable

import numpy as np

from kvd.planning import BDAStarPlanner
from kvd.planning.synthetic import arch_mask

Point = tuple[float, float]
TARGETS = ("LSA", "LCA", "BCA")


def _scene(width_px: int, height_px: int) -> tuple[np.ndarray, Point, dict[str, Point], str]:
    """The default phantom's lumen mask from the sim camera, else a synthetic arch."""
    try:
        from kvd.phantom import Phantom
        from kvd.sim import CameraConfig, SimCamera
    except ImportError:
        vessels = arch_mask((height_px, width_px))
        return vessels.mask, vessels.start_px, vessels.targets_px, "synthetic"
    phantom = Phantom.default()
    cam = SimCamera(phantom, CameraConfig(width_px=width_px, height_px=height_px))
    cal = cam.calibration
    start = tuple(float(v) for v in cal.mm_to_px(phantom.start_position_mm))
    goals = {k: tuple(float(v) for v in cal.mm_to_px(phantom.targets_mm[k])) for k in TARGETS}
    return cam.lumen_mask(), start, goals, f"sim:{phantom.name}"  # type: ignore[return-value]


def _median_ms(fn: Callable[[], object], runs: int) -> tuple[float, float]:
    """Median wall and CPU (this process) time in ms; CPU time is steadier on a shared machine."""
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def planning_section(runs: int = 5) -> dict[str, float | str]:
    """Plan time (NDT cached in the planner) and boundary distances of BDA-star vs A*.

    ``ndt_ms``: building a planner for the mask (distance maps and cost array), median of 3.
    Plan times are medians over ``runs`` plans from the start to the BCA target (the longest
    path, over the whole arch), after one warm-up plan (numba compilation excluded). The
    boundary figures are over the three paths start -> LSA, LCA, BCA on the full frame:
    the mean of the per-path means, and the minimum over all path pixels.
    """
    out: dict[str, float | str] = {}
    warm = arch_mask((64, 64))
    BDAStarPlanner(warm.mask).plan(warm.start_px, warm.targets_px["LCA"])  # numba compile/load
    for w_px, h_px in ((2448, 2048), (1024, 1024)):
        mask, start, goals, source = _scene(w_px, h_px)
        tag = f"{w_px}x{h_px}"
        out[f"mask_source_{tag}"] = source
        # Building a planner: boundary distance, NDT and the cost array (once per mask).
        out[f"ndt_ms_{tag}"], out[f"ndt_cpu_ms_{tag}"] = _median_ms(
            lambda m=mask: BDAStarPlanner(m).node_cost(), 3
        )
        planner = BDAStarPlanner(mask)
        goal = goals["BCA"]
        out[f"plan_ms_{tag}"], out[f"plan_cpu_ms_{tag}"] = _median_ms(
            lambda p=planner, s=start, g=goal: p.plan(s, g), runs
        )
        if tag != "2448x2048":
            continue
        # One weight at a time: the planner keeps one cost array (they are 40 MB each here).
        bda = [planner.plan(start, goals[k]) for k in TARGETS]
        astar = [planner.plan(start, goals[k], boundary_weight=0.0) for k in TARGETS]
        out[f"astar_ms_{tag}"], out[f"astar_cpu_ms_{tag}"] = _median_ms(
            lambda p=planner, s=start, g=goal: p.plan(s, g, boundary_weight=0.0), runs
        )
        for name, paths in (("bda", bda), ("astar", astar)):
            out[f"{name}_mean_boundary_px"] = float(np.mean([p.mean_boundary_px for p in paths]))
            out[f"{name}_min_boundary_px"] = float(min(p.min_boundary_px for p in paths))
            out[f"{name}_mean_ndt"] = float(np.mean([p.mean_ndt for p in paths]))
            out[f"{name}_length_px"] = float(np.mean([p.length_px for p in paths]))
    return out


def _missing(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except ModuleNotFoundError:
        return True


def segmentation_section(runs: int = 5) -> dict[str, float | str]:
    """Vessel-segmentation figures; skipped while ``kvd.perception.segmentation`` is missing."""
    if _missing("kvd.perception.segmentation"):
        print("# segmentation: skipped (kvd.perception.segmentation not installed)")
        return {}
    from kvd.perception.segmentation import VesselSegmenter, evaluate_segmentation

    # The shipped weights on 20 frames of phantoms never seen in training, full resolution.
    figures = evaluate_segmentation(VesselSegmenter(), progress=True)
    return {
        "seg_dice": float(figures["seg_dice"]),
        "seg_dice_min": float(figures["seg_dice_min"]),
        "seg_cldice": float(figures["seg_cldice"]),
        "seg_ms": float(figures["seg_ms"]),
    }


def tip_section(runs: int = 5) -> dict[str, float | str]:
    """Tip-detection figures; skipped while ``kvd.perception.tip`` is missing."""
    if _missing("kvd.perception.tip"):
        print("# tip: skipped (kvd.perception.tip not installed)")
        return {}
    from kvd.perception.tip import YoloTipDetector, evaluate_tip_detector
    from kvd.perception.tip.dataset import SimDriveConfig, sim_episodes
    from kvd.seeds import TIP_EVAL_PHANTOM_SEED

    # The shipped detector with its tracker on phantoms disjoint from its training seeds, in
    # the perception evaluation's held-out set (`kvd perception eval-tip --seed 1`), outside
    # the seeds reserved for independent checks.
    seed0 = TIP_EVAL_PHANTOM_SEED + 1000
    drive = SimDriveConfig(
        phantom_seeds=tuple(range(seed0, seed0 + 10)),
        episodes_per_phantom=2,
        moves_per_episode=10,
        seed=2,
    )
    figures = evaluate_tip_detector(
        YoloTipDetector(), sim_episodes(drive), use_tracker=True, total=drive.n_episodes
    )
    keys = ("tip_median_px", "tip_p95_px", "tip_median_mm", "tip_miss_rate", "tip_ms")
    return {k: float(figures[k]) for k in keys}


SECTIONS: dict[str, Callable[[int], dict[str, float | str]]] = {
    "planning": planning_section,
    "segmentation": segmentation_section,
    "tip": tip_section,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=5, help="timed repetitions per figure")
    parser.add_argument(
        "--section", choices=sorted(SECTIONS), action="append", help="default: all sections"
    )
    args = parser.parse_args()
    for name in args.section or list(SECTIONS):
        for key, value in SECTIONS[name](args.runs).items():
            print(f"{key}: {value:.2f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
