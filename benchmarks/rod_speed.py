"""Speed and health of the quasi-static guidewire under random full-range actions (one core)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from kvd.sim.rod import Guidewire, RodConfig


def _world() -> tuple[object, np.ndarray, np.ndarray, str]:
    """The default phantom, or an analytic curved tube when the phantom module is missing."""
    try:
        from kvd.phantom import Phantom

        ph = Phantom.default()
        return ph.sdf, ph.start_position_mm, ph.start_direction, ph.name
    except ImportError:  # pragma: no cover - only before kvd.phantom exists
        from kvd.phantom.sdf import SDFGrid

        def tube(p: np.ndarray) -> np.ndarray:
            return np.hypot(p[:, 0], p[:, 2]) - 10.0

        sdf = SDFGrid.from_function(tube, [-12, -10, -12], [12, 300, 12], 0.5)
        return sdf, np.zeros(3), np.array([0.0, 1.0, 0.0]), "straight-tube"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--actions", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-inserted-mm", type=float, default=100.0)
    parser.add_argument("--max-inserted-mm", type=float, default=250.0)
    parser.add_argument("--mu", type=float, default=RodConfig().friction_coefficient)
    parser.add_argument("--episode", type=int, default=100, help="actions per reset")
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="FIELD=VALUE", help="RodConfig overrides"
    )
    args = parser.parse_args()

    sdf, p0, d0, name = _world()
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.set)}
    for key in ("max_iterations", "extra_iterations", "line_search_steps", "cleanup_passes"):
        if key in overrides:
            overrides[key] = int(overrides[key])
    config = RodConfig(friction_coefficient=args.mu, **overrides)  # type: ignore[arg-type]
    rod = Guidewire(sdf, p0, d0, config)  # compiles / loads cache
    rng = np.random.default_rng(args.seed)
    lo, hi = args.min_inserted_mm, args.max_inserted_mm
    times, cpu, inserted, pens, stretches = [], [], [], [], []
    stalls = 0
    n_inc = 0
    n_its = 0
    for i in range(args.actions):
        if i % args.episode == 0:
            rod.reset(
                rotation_deg=float(rng.uniform(-180, 180)), inserted_mm=float(rng.uniform(lo, hi))
            )
        t_mm = float(rng.uniform(-20.0, 20.0))
        r_deg = float(rng.uniform(-90.0, 90.0))
        if not lo <= rod.inserted_mm + t_mm <= hi:  # keep the insertion in the band studied
            t_mm = -t_mm
        inserted.append(rod.inserted_mm)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        res = rod.step(t_mm, r_deg)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        n_inc += res.n_increments
        n_its += res.iterations
        pens.append(res.max_penetration_mm)
        stretches.append(res.max_stretch)
        stalls += res.stalled
        if not np.all(np.isfinite(rod.nodes_mm)):
            raise RuntimeError(f"non-finite wire after action {i}")
    ms = np.array(times) * 1e3
    cpu_ms = np.array(cpu) * 1e3
    ins = np.array(inserted)
    print(f"world: {name}")
    print(f"actions: {args.actions}")
    print(f"friction_coefficient: {args.mu}")
    print(f"physics_actions_per_s: {1e3 / np.median(ms):.0f}")
    print(f"mean_actions_per_s: {1e3 / np.mean(ms):.0f}")
    print(f"median_action_ms: {np.median(ms):.2f}")
    print(f"p95_action_ms: {np.percentile(ms, 95):.2f}")
    print(f"p99_action_ms: {np.percentile(ms, 99):.2f}")
    # CPU time of this thread: less inflated than wall time when other jobs share the cores.
    print(f"cpu_actions_per_s: {1e3 / np.median(cpu_ms):.0f}")
    print(f"cpu_p95_action_ms: {np.percentile(cpu_ms, 95):.2f}")
    print(f"increments_per_action: {n_inc / args.actions:.1f}")
    print(f"iterations_per_increment: {n_its / max(n_inc, 1):.2f}")
    for a, b in ((lo, (lo + hi) / 2), ((lo + hi) / 2, hi)):
        sel = (ins >= a) & (ins < b)
        if sel.any():
            print(f"median_action_ms_inserted_{a:.0f}_{b:.0f}: {np.median(ms[sel]):.2f}")
            print(f"cpu_median_action_ms_inserted_{a:.0f}_{b:.0f}: {np.median(cpu_ms[sel]):.2f}")
    print(f"max_penetration_mm: {max(pens):.4f}")
    print(f"p99_penetration_mm: {np.percentile(pens, 99):.4f}")
    print(f"max_stretch: {max(stretches):.4f}")
    print(f"p99_stretch: {np.percentile(stretches, 99):.4f}")
    print(f"stalled_fraction: {stalls / args.actions:.3f}")


if __name__ == "__main__":
    main()
