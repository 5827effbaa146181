"""The anatomy pool: build rate, phantom switch at reset, env speed, memory of a long run.

Prints ``key: value`` lines:

- ``build_s``, ``build_s_per_phantom``: ``kvd phantoms build`` of seeds 0..N-1 into --pool
  (``--jobs`` workers; 0 s when they are there already).
- ``switch_random_s``, ``switch_pool_s``, ``reset_cached_s``: median wall time of an env reset
  that brings in a new phantom built in memory (``Phantom.random``), one read from the pool,
  and one on a phantom already loaded (the LRU cache).
- ``steps_per_s_single``, ``steps_per_s_pool``, ``steps_per_s_pool_repeat4``: env steps per
  second of the ``state`` variant (oracle tip, forward-biased random actions, resets included,
  no SAC updates) on arch-I, on the pool with a phantom drawn per episode, and with one drawn every 4
  episodes (``phantom_repeat``); ``--episode-steps`` steps per episode.
- ``peak_rss_mib``: peak resident memory of a separate process that trains the ``state``
  variant with ``--target any`` over the whole pool (``--train-steps`` SAC steps, episodes of
  ``--episode-steps`` steps so it visits many phantoms), and ``phantoms_visited``.

Run by hand: ``python -m benchmarks.phantom_pool [--phantoms 200] [--pool DIR]``. The machine
is shared: quote medians, compare within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

_TRAIN = """
import json, resource, sys
from kvd.agents.train import train
from kvd.config import TrainConfig, from_dict
cfg = from_dict(TrainConfig, {{"schema_version": 2, "env": {{"task": {{"target": "any", "max_episode_steps": {ep}}},
    "observation": {{"variant": "state"}}, "phantoms": {{"seeds": [0, {n}], "pool": {pool!r}}}}},
    "sac": {{"learning_starts": 200, "buffer_size": 50_000}},
    "run": {{"steps": {steps}, "checkpoint_every": 0, "eval_every": 0, "progress": False}}}})
import kvd.envs.nav_env as nav
seen = set()
reset = nav.GuidewireNavEnv.reset
def counting(self, *a, **k):
    out = reset(self, *a, **k)
    seen.add(self.phantom_seed)
    return out
nav.GuidewireNavEnv.reset = counting
train(cfg, {out!r})
print(json.dumps({{"peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "phantoms_visited": len(seen)}}))
"""


def _median_switch(env, n: int) -> float:
    """Median reset time over ``n`` resets that bring in another phantom than the last."""
    import numpy as np

    times, seed = [], 1000
    while len(times) < n:
        before = env.unwrapped.phantom_seed
        t0 = time.perf_counter()
        env.reset(seed=seed)
        dt = time.perf_counter() - t0
        if env.unwrapped.phantom_seed != before:
            times.append(dt)
        seed += 1
    return float(np.median(times))


def _median_reset(env, seeds) -> float:
    import numpy as np

    times = []
    for s in seeds:
        t0 = time.perf_counter()
        env.reset(seed=s)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _steps_per_s(env, steps: int, episode_steps: int) -> float:
    import numpy as np

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    done, seed = 0, 0
    while done < steps:
        env.reset(seed=0 if seed == 0 else None)  # seeded once, as in training
        seed += 1
        for _ in range(episode_steps):
            # Forward-biased random actions: episodes run their length, as a trained policy's
            # do (uniform ones leave the movement range within a few steps).
            action = np.array([rng.uniform(-0.25, 1.0), rng.uniform(-1.0, 1.0)], np.float32)
            _, _, term, trunc, _ = env.step(action)
            done += 1
            if term or trunc:
                break
    return done / (time.perf_counter() - t0)


def main() -> None:
    from kvd.phantom.pool import default_pool_dir

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--phantoms", type=int, default=200)
    parser.add_argument("--pool", type=Path, default=None, help="default: the user cache")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--switches", type=int, default=10, help="resets timed per kind")
    parser.add_argument("--steps", type=int, default=600, help="env steps per speed figure")
    parser.add_argument("--episode-steps", type=int, default=25)
    parser.add_argument("--train-steps", type=int, default=3000, help="0: no memory run")
    parser.add_argument("--out", type=Path, default=Path("kvd_out/phantom_pool_bench"))
    args = parser.parse_args()
    pool_dir = args.pool or default_pool_dir()

    from kvd.config import EnvConfig
    from kvd.envs import make
    from kvd.phantom.pool import PhantomPool

    pool = PhantomPool(pool_dir)
    report = pool.build(range(args.phantoms), jobs=args.jobs)
    n_built = max(len(report.built), 1)
    print(f"pool: {pool.folder} (generator {pool.fingerprint}), {len(pool.seeds())} phantoms")
    print(f"build_s: {report.wall_s:.0f}")
    print(f"build_s_per_phantom: {report.wall_s / n_built:.2f} (with {args.jobs} workers)")

    base = EnvConfig(task={"target": "any"}, observation={"variant": "kvd+state"})
    seeds = (0, args.phantoms)
    n = min(args.switches, args.phantoms - 1)
    # cache_size 1 and a new seed per reset: every reset brings in a new phantom.
    fresh = make(base.replace(phantoms={"seeds": seeds, "cache_size": 1}))
    fresh.reset(seed=0)  # compile / warm

    print(f"switch_random_s: {_median_switch(fresh, n):.3f}")
    pooled = make(
        base.replace(phantoms={"seeds": seeds, "pool": str(pool.folder), "cache_size": 1})
    )
    pooled.reset(seed=0)
    print(f"switch_pool_s: {_median_switch(pooled, n):.3f}")
    single = make(base)
    single.reset(seed=0)
    print(f"reset_cached_s: {_median_reset(single, range(1, n + 1)):.3f}")
    print(f"steps_per_s_single: {_steps_per_s(single, args.steps, args.episode_steps):.1f}")
    for repeat in (1, 4):
        drawn = make(
            base.replace(phantoms={"seeds": seeds, "pool": str(pool.folder), "repeat": repeat})
        )
        rate = _steps_per_s(drawn, args.steps, args.episode_steps)
        print(f"steps_per_s_pool{'' if repeat == 1 else f'_repeat{repeat}'}: {rate:.1f}")
    if args.train_steps:
        code = _TRAIN.format(
            steps=args.train_steps,
            n=args.phantoms,
            pool=str(pool.folder),
            ep=5,
            out=str(args.out / "train"),
        )
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(res.stderr[-2000:])
        figures = json.loads(res.stdout.strip().splitlines()[-1])
        print(f"peak_rss_mib: {figures['peak_rss_mib']:.0f}")
        print(f"phantoms_visited: {figures['phantoms_visited']} (episodes of 5 steps)")
        print(f"train_wall_s: {time.perf_counter() - t0:.0f} ({args.train_steps} SAC steps)")


if __name__ == "__main__":
    main()
