"""Ray backend overhead: the same tiny `kvd reproduce` (4 runs on the sim, 2 at once) on the local
process pool and on a local Ray instance, side by side, against the length of a 0.1-scale run.

Prints ``local_makespan_s`` and ``ray_makespan_s`` (each from the call to the table, Ray's
start-up and write check included; Ray's first start on the machine is timed apart as
``ray_first_init_s``), ``ray_overhead_s_per_task`` (the makespan difference per run:
``(ray - local) * slots / runs``), ``work_s_per_task_median`` (training and test inside a Ray
task), and the overhead as a percentage of a 0.1-scale LSA ``kvd`` run timed by the speed probe
(``run_0.1_scale_s``). The machine may be shared: rerun and compare medians.

    python -m benchmarks.reproduce_scale [--steps 100] [--probe-steps 200]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _timed(cfg, out):
    """Seconds of one reproduce call; its own report goes to ``out/log.txt``."""
    from kvd.evaluation.reproduce import reproduce

    os.makedirs(out, exist_ok=True)
    with open(f"{out}/log.txt", "w") as log, contextlib.redirect_stdout(log):
        t0 = time.perf_counter()
        res = reproduce(cfg, out)
        return time.perf_counter() - t0, res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=100, help="env steps of each tiny run")
    parser.add_argument("--probe-steps", type=int, default=200, help="0.1-scale run probe")
    parser.add_argument("--slots", type=int, default=2, help="runs at once (both backends)")
    parser.add_argument(
        "--ray-first", action="store_true", help="time Ray before the local pool (load drift)"
    )
    args = parser.parse_args()

    import ray

    from kvd.evaluation.reproduce import ReproduceConfig, probe_speed
    from kvd.evaluation.reproduce.estimate import fmt_s

    small = {
        "batch_size": 32,
        "learning_starts": 50,
        "buffer_size": 1000,
        "checkpoint_every": 50,
        "eval_every": 0,
        "env": {"max_episode_steps": 10},
    }
    base = dict(
        targets=("LSA",),
        variants=("kvd", "pc"),
        seeds=(0, 1),
        steps=args.steps,
        episodes=2,
        train_overrides=small,
        probe_steps=0,
        progress=False,
        poll_s=600.0,
    )
    runs = 4
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=args.slots, include_dashboard=False, log_to_driver=False)
        first_init_s = time.perf_counter() - t0
        ray.shutdown()
        if not args.ray_first:
            local_s, _ = _timed(ReproduceConfig(**base, jobs=args.slots), f"{tmp}/local")
        ray_s, res = _timed(ReproduceConfig(**base, backend="ray"), f"{tmp}/ray")
        if args.ray_first:
            local_s, _ = _timed(ReproduceConfig(**base, jobs=args.slots), f"{tmp}/local")
    assert not res.failed, res.failed
    work = [o.train_s + o.test_s for o in res.outcomes.values()]
    per_task = (ray_s - local_s) * args.slots / runs
    print(f"runs: {runs} ({args.steps} steps each: kvd and pc on LSA, seeds 0 and 1)")
    print(f"slots: {args.slots}; order: {'ray, local' if args.ray_first else 'local, ray'}")
    print(f"local_makespan_s: {local_s:.1f}")
    print(f"ray_makespan_s: {ray_s:.1f}")
    print(f"ray_first_init_s: {first_init_s:.1f}")
    print(f"ray_overhead_s_per_task: {per_task:.1f}")
    print(f"work_s_per_task_median: {statistics.median(work):.1f}")

    full = ReproduceConfig(targets=("LSA",), variants=("kvd",), steps_scale=0.1)
    cfg = full.train_config("LSA", "kvd")
    p = probe_speed(cfg, args.probe_steps)
    run_s = p.estimate_s(0, cfg.total_steps, cfg.learning_starts)
    print(f"run_0.1_scale_steps: {cfg.total_steps}")
    print(f"run_0.1_scale_s: {run_s:.0f} ({fmt_s(run_s)}, kvd on LSA, speed probe)")
    print(f"ray_overhead_pct_of_0.1_run: {100 * per_task / run_s:.2f}")


if __name__ == "__main__":
    main()
