"""Training-speed figures: encoder ms per frame, env steps/s, SAC train steps/s (kvd variant)."""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from kvd.config import EnvConfig, RunConfig, SACConfig, TrainConfig

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--train-steps", type=int, default=2000)
    parser.add_argument("--env-steps", type=int, default=200)
    args = parser.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from kvd.agents.encoders import DEFAULT_ENCODER, FrozenEncoder
    from kvd.agents.train import train
    from kvd.envs import GuidewireNavEnv

    cfg = EnvConfig()  # kvd variant: explicit observation, PNR, oracle tip, 612x512 render
    obs_w, obs_h = cfg.observation.size_px
    enc = FrozenEncoder(DEFAULT_ENCODER)
    img = np.random.default_rng(0).integers(0, 256, (obs_h, obs_w, 3), np.uint8)
    for _ in range(3):
        enc.encode(img)
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        enc.encode(img)
        times.append(time.perf_counter() - t0)
    print(f"encoder: {DEFAULT_ENCODER} at {obs_w}x{obs_h}")
    print(f"encoder_ms: {1e3 * statistics.median(times):.1f}")

    env = GuidewireNavEnv(cfg)
    env.reset(seed=0)
    env.action_space.seed(0)
    step_t, resets = [], 0
    for _ in range(args.env_steps):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        step_t.append(time.perf_counter() - t0)
        if term or trunc:
            env.reset()
            resets += 1
    print(f"env_step_ms_median: {1e3 * statistics.median(step_t):.1f}")
    print(f"env_steps_per_s: {len(step_t) / sum(step_t):.1f}")
    print(f"env_episodes: {resets}")

    with tempfile.TemporaryDirectory() as out:
        tc = TrainConfig(
            env=cfg,
            sac=SACConfig(learning_starts=100),
            run=RunConfig(steps=args.train_steps, checkpoint_every=0, eval_every=0, progress=False),
        )
        t0 = time.perf_counter()
        train(tc, out)
        dt = time.perf_counter() - t0
    print(f"train_batch_size: {tc.sac.batch_size}")
    print(f"train_steps: {args.train_steps}")
    print(f"train_steps_per_s: {args.train_steps / dt:.2f}")


if __name__ == "__main__":
    main()
