"""Full KVD on a bench that looks different: success of the navigation policies with given
perception weights on the sim rendered in the held-out ``foreign`` style.

The ``state`` policies see only the knowledge stage (mask, tip, path), so the new look reaches
them through FR-UNet and YOLOv8 alone; the ``kvd`` image policies also see the frame itself
(the explicit observation through the frozen CNN), so they meet the new look directly.
Test mode as ``kvd eval`` / ``kvd run``: deterministic policy, reset seeds 0..N-1 on the
default phantom, FR-UNet on the first frame, YOLOv8 + tracker on every 2448x2048 frame.

    OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE NUMBA_NUM_THREADS=1 nice -n 10 \
        python -m benchmarks.adaptation_nav --seg-weights runs/adaptation/seg/frunet.pt \
        --tip-weights runs/adaptation/tip/tip_yolov8n.pt --policies state kvd --episodes 20

Prints ``sr_SET_TARGET`` (success rate), ``failed_SET_TARGET`` (seeds missed) and
``mean_steps_SET_TARGET``. Each episode's trajectory is saved under ``--out`` as it finishes;
a rerun skips the episodes already there (delete the folder to start again). ``--policy-dir``
runs other policies (e.g. retrained ones) instead of a shipped set.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seg-weights", type=Path, default=None, help="default: shipped")
    p.add_argument("--tip-weights", type=Path, default=None, help="default: shipped")
    p.add_argument("--policies", nargs="+", default=["state", "kvd"], help="shipped sets")
    p.add_argument("--policy-dir", type=Path, default=None, help="nav_T.pt files instead")
    p.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--appearance", choices=("nominal", "training", "foreign"), default="foreign")
    p.add_argument("--phantom", default="arch-I")
    p.add_argument("--out", type=Path, default=Path("runs/adaptation_nav"))
    args = p.parse_args(argv)

    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    from kvd.agents.loading import load_policy, make_run_env
    from kvd.cli.demo import DEMO_HEIGHT_PX, DEMO_WIDTH_PX, shipped_policy_path
    from kvd.cli.sim import load_phantom
    from kvd.envs import sim_camera
    from kvd.evaluation.rollout import PlatformTap, Trajectory, run_episode
    from kvd.perception.weights import resolve_weights
    from kvd.sim import SimPlatform, appearance_style

    weights = resolve_weights(args.seg_weights, args.tip_weights)
    print(weights.describe())
    look = None if args.appearance == "nominal" else appearance_style(args.appearance)
    sets = ["dir"] if args.policy_dir is not None else args.policies
    results: dict[str, dict] = {}
    t0 = time.perf_counter()
    for name in sets:
        for target in args.targets:
            path = shipped_policy_path(target, args.policy_dir, "state" if name == "dir" else name)
            policy = load_policy(path)
            env_cfg = policy.config.env
            camera = sim_camera(env_cfg, DEMO_WIDTH_PX, DEMO_HEIGHT_PX)
            platform = SimPlatform(
                load_phantom(args.phantom),
                camera=camera,
                limits=env_cfg.task.limits,
                appearance=look,
            )
            env = make_run_env(
                policy,
                PlatformTap(platform),
                target=target,
                tip_source="detector",
                detector_weights=str(weights.tip),
                segmenter_weights=str(weights.seg),
            )
            folder = args.out / args.appearance / name / target
            folder.mkdir(parents=True, exist_ok=True)
            outcome: dict[int, tuple[bool, int]] = {}
            seeds = range(args.first_seed, args.first_seed + args.episodes)
            for seed in tqdm(seeds, desc=f"{name} {target}", unit="episode"):
                file = folder / f"seed_{seed:04d}.json"
                if file.exists():  # finished in an earlier run
                    saved = json.loads(file.read_text())
                    outcome[seed] = (bool(saved["summary"]["success"]), saved["summary"]["steps"])
                    continue
                try:
                    traj: Trajectory = run_episode(env, policy, seed=seed, deterministic=True)
                except Exception as exc:  # e.g. no tip or no path in the first frame: a failure
                    print(
                        f"{name} {target} seed {seed}: episode failed: {type(exc).__name__}: {exc}"
                    )
                    outcome[seed] = (False, 0)
                    continue
                traj.save(file)
                outcome[seed] = (bool(traj.success), traj.n_steps)
            env.close()
            results[f"{name}_{target}"] = outcome
    for key, outcome in results.items():
        n = len(outcome)
        print(f"sr_{key}: {sum(s for s, _ in outcome.values()) / n:.2f}")
    for key, outcome in results.items():
        failed = [str(k) for k, (s, _) in outcome.items() if not s]
        print(f"failed_{key}: {' '.join(failed) or '-'}")
    for key, outcome in results.items():
        steps = [n for s, n in outcome.values() if s]
        print(f"mean_steps_{key}: {sum(steps) / len(steps) if steps else float('nan'):.1f}")
    print(f"episodes_per_target: {args.episodes}")
    print(f"appearance: {args.appearance}")
    print(f"total_s: {time.perf_counter() - t0:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
