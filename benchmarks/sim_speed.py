"""Speed of the simulated bench: random full-range actions with and without a camera frame each,
and the Newton iterations per increment of the converged contact solver."""

from __future__ import annotations

import argparse
import time

import numpy as np

from kvd.sim import CameraConfig, SimPlatform

EPISODE_STEPS = 50  # the paper's episode length; the wire is reset (untimed) between episodes


def _actions(rng: np.random.Generator, n: int, s_mm: float, r_deg: float) -> np.ndarray:
    return np.stack([rng.uniform(-s_mm, s_mm, n), rng.uniform(-r_deg, r_deg, n)], axis=1)


def _run(platform: SimPlatform, actions: np.ndarray, render: bool) -> dict[str, float]:
    action_s, render_s, pen = [], [], 0.0
    refused = 0
    steps = []  # RodStepResult of every move (iterations per increment, convergence)
    rod_step = platform.rod.step

    def recording_step(translation_mm: float, rotation_deg: float):  # type: ignore[no-untyped-def]
        res = rod_step(translation_mm, rotation_deg)
        steps.append(res)
        return res

    platform.rod.step = recording_step  # type: ignore[method-assign]
    for k, (t_mm, r_deg) in enumerate(actions):
        if k % EPISODE_STEPS == 0:
            platform.reset(seed=k)
        lim = platform.limits
        # Keep every action a real move: flip a push/pull that the movement range would refuse.
        if not lim.in_range(platform.accumulated_translation_mm + t_mm):
            t_mm = -t_mm
        t0 = time.perf_counter()
        report = platform.move(float(t_mm), float(r_deg))
        t1 = time.perf_counter()
        if render:
            platform.capture()
        t2 = time.perf_counter()
        action_s.append(t2 - t0)
        render_s.append(t2 - t1)
        refused += int(report.refused)
        pen = max(pen, report.extra.get("max_penetration_mm", 0.0))
    platform.rod.step = rod_step  # type: ignore[method-assign]
    its = np.concatenate([np.asarray(r.increment_iterations) for r in steps if r.n_increments])
    n_inc = sum(r.n_increments for r in steps)
    a = np.array(action_s)
    return {
        "median_iterations": float(np.median(its)),
        "p95_iterations": float(np.percentile(its, 95)),
        "nonconverged_fraction": sum(r.nonconverged_increments for r in steps) / max(n_inc, 1),
        "actions_per_s": len(a) / a.sum(),
        "p95_action_ms": float(np.percentile(a, 95) * 1e3),
        "median_action_ms": float(np.median(a) * 1e3),
        "render_ms": float(np.median(render_s) * 1e3),
        "render_p95_ms": float(np.percentile(render_s, 95) * 1e3),
        "max_penetration_mm": pen,
        "refused": refused,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--actions", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width-px", type=int, default=2448)
    parser.add_argument("--height-px", type=int, default=2048)
    args = parser.parse_args()

    import cv2

    cv2.setNumThreads(1)  # single process, single core
    platform = SimPlatform(camera=CameraConfig(width_px=args.width_px, height_px=args.height_px))
    lim = platform.limits
    warm = _actions(
        np.random.default_rng(args.seed + 1), 4, lim.max_translation_mm, lim.max_rotation_deg
    )
    _run(platform, warm, render=True)  # numba compile / caches, not timed
    actions = _actions(
        np.random.default_rng(args.seed), args.actions, lim.max_translation_mm, lim.max_rotation_deg
    )
    rendered = _run(platform, actions, render=True)
    physics = _run(platform, actions, render=False)
    print(f"phantom: {platform.phantom.name}")
    print(f"camera_px: {args.width_px}x{args.height_px}")
    print(f"actions: {args.actions}")
    print(f"friction_coefficient: {platform.rod.config.friction_coefficient}")
    print(f"rendered_actions_per_s: {rendered['actions_per_s']:.1f}")
    print(f"physics_actions_per_s: {physics['actions_per_s']:.1f}")
    print(f"render_ms: {rendered['render_ms']:.2f}")
    print(f"render_p95_ms: {rendered['render_p95_ms']:.2f}")
    print(f"median_action_ms: {rendered['median_action_ms']:.2f}")
    print(f"p95_action_ms: {rendered['p95_action_ms']:.2f}")
    print(f"physics_p95_action_ms: {physics['p95_action_ms']:.2f}")
    print(
        f"max_penetration_mm: {max(rendered['max_penetration_mm'], physics['max_penetration_mm']):.4f}"
    )
    print(f"refused_moves: {rendered['refused']}")
    print(f"median_iterations_per_increment: {rendered['median_iterations']:.0f}")
    print(f"p95_iterations_per_increment: {rendered['p95_iterations']:.0f}")
    print(f"nonconverged_fraction: {rendered['nonconverged_fraction']:.4f}")


if __name__ == "__main__":
    main()
