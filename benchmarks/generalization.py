"""Success of navigation policies on anatomies they were not trained on (random phantoms).

One deterministic test episode per phantom and target on ``Phantom.random(seed)``, seeds
FIRST.. (the first N of the chosen arch types), through the same code as ``kvd eval
--phantoms`` (:func:`kvd.evaluation.generalization.evaluate_on_phantoms`; it refuses a
policy's training phantoms). Prints ``key: value`` lines: ``sr_T`` per target, ``sr_low_T``
and ``sr_high_T`` (95% Wilson interval), ``sr_type_A`` per arch type, ``movement_mm_T``,
``path_length_mm_T`` (BDA-star), ``movement_ratio_T``, ``retraction_mm_T`` (means over the
episodes), ``failed_T`` (the seeds missed), ``failed_T_by`` (how those episodes ended:
pushed_out / pulled_out of the movement range, timed_out) and ``wall_s``; the report, trajectories and a
picture of every failure go to --out.

Default: the shipped `kvd demo` policy (`any/nav_any.pt`, trained on seeds 0-599), oracle tip
and segmentation, 20 phantoms from seed 5000.
Run by hand: ``python -m benchmarks.generalization --policy P --first-seed S --phantoms 100
[--arch-types I II III] [--tip detector --segmenter frunet]``. Keep your own evaluations
below seed 10000 (10000-99999 are reserved for independent checks).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--policy", type=Path, default=None, help="default: the demo's policies")
    parser.add_argument("--policy-dir", type=Path, default=None, help="(old name of --policy)")
    parser.add_argument("--phantoms", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=5000)
    parser.add_argument("--episode-seed", type=int, default=0)
    parser.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    parser.add_argument("--arch-types", nargs="+", default=None, help="I II III bovine")
    parser.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    parser.add_argument("--segmenter", choices=("oracle", "frunet"), default="oracle")
    parser.add_argument("--pool", type=Path, default=None, help="load the phantoms from a pool")
    parser.add_argument(
        "--success-region",
        choices=("point", "section"),
        default=None,
        help="what ends an episode (default: section, the count away from the training "
        "phantom); point measures both exactly",
    )
    parser.add_argument("--out", type=Path, default=Path("kvd_out/generalization"))
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from kvd.cli.demo import POLICY_SETS
    from kvd.evaluation.generalization import evaluate_on_phantoms, policy_paths, select_seeds
    from kvd.phantom.pool import PhantomPool

    source = args.policy or args.policy_dir or POLICY_SETS["any"]
    paths = policy_paths(source, args.targets)
    pool = None if args.pool is None else PhantomPool(args.pool)
    seeds = select_seeds(args.first_seed, args.phantoms, args.arch_types, pool=pool)
    if len(seeds) < args.phantoms:
        print(f"note: only {len(seeds)} phantoms of types {args.arch_types} found")
    t0 = time.perf_counter()
    report = evaluate_on_phantoms(
        paths,
        seeds,
        args.out,
        tip=args.tip,
        segmenter=args.segmenter,
        episode_seed=args.episode_seed,
        pool_dir=args.pool,
        success_region=args.success_region or "section",
    )
    print(f"policy: {', '.join(dict.fromkeys(str(p) for p in paths.values()))}")
    print(
        f"phantoms: {len(seeds)} (seeds {seeds[0]}-{seeds[-1]}, types {args.arch_types or 'all'})"
    )
    for line in report.lines():
        print(line)
    print(f"wall_s: {time.perf_counter() - t0:.0f}")
    print(f"report: {args.out / 'report.md'}")


if __name__ == "__main__":
    main()
