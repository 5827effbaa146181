"""Success of navigation policies on anatomies they were not trained on (random phantoms).

Prints ``key: value`` lines: ``sr_TARGET`` (fraction of ``Phantom.random(seed)`` phantoms,
seeds FIRST..FIRST+N-1, on which one deterministic test episode reached the target) and
``failed_TARGET`` (the seeds missed). Default: the shipped policies, oracle tip, 612x512
render. Run by hand: ``python -m benchmarks.generalization [--phantoms 20] [--policy-dir D]``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--phantoms", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--episode-seed", type=int, default=0)
    parser.add_argument("--policy-dir", type=Path, default=None)
    parser.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    args = parser.parse_args()

    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    from kvd.cli.demo import shipped_policy_path
    from kvd.evaluation.rollout import PlatformTap, load_policy, make_run_env, run_episode
    from kvd.phantom import Phantom
    from kvd.sim import SimPlatform

    results = {}
    for target in args.targets:
        policy = load_policy(shipped_policy_path(target, args.policy_dir))
        env_cfg = policy.config.env_config()
        camera = env_cfg.camera()
        seeds = range(args.first_seed, args.first_seed + args.phantoms)
        failed = []
        for seed in tqdm(seeds, desc=target, leave=False):
            platform = SimPlatform(Phantom.random(seed), camera=camera, limits=env_cfg.limits)
            env = make_run_env(policy, PlatformTap(platform), target=target)
            traj = run_episode(env, policy, seed=args.episode_seed)
            env.close()
            if not traj.success:
                failed.append(seed)
        results[target] = (1.0 - len(failed) / args.phantoms, failed)
    for target, (sr, _) in results.items():
        print(f"sr_{target}: {sr:.2f}")
    for target, (_, failed) in results.items():
        print(f"failed_{target}: {' '.join(map(str, failed)) or '-'}")


if __name__ == "__main__":
    main()
