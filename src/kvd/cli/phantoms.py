"""``kvd phantoms``: build and inspect pools of pre-built random phantoms (kvd.phantom.pool)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``build`` and ``info`` to the ``kvd phantoms`` group."""
    b = subparsers.add_parser(
        "build",
        help="build, check and save Phantom.random(seed) for a seed range into a pool folder",
        description="Build Phantom.random(seed) for seeds LOW..HIGH-1 in parallel, check each "
        "and save it into the pool folder (one .npz per seed, named by seed and generator "
        "fingerprint; manifest.json). Resumable: phantoms already there are kept, phantoms "
        "of another generator version are removed and rebuilt. `kvd train --phantoms "
        "pool:DIR` (or random:LOW-HIGH) trains on them.",
    )
    b.add_argument("--seeds", type=int, nargs=2, metavar=("LOW", "HIGH"), required=True)
    b.add_argument("--out", type=Path, default=None, help="pool folder (default: the user cache)")
    b.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_build)
    i = subparsers.add_parser("info", help="what a pool holds: seeds, arch types, stale files")
    i.add_argument("pool", type=Path, nargs="?", default=None, help="default: the user cache")
    i.set_defaults(func=_info)


def _folder(path: Path | None) -> Path:
    from kvd.phantom.pool import default_pool_dir

    return default_pool_dir() if path is None else path


def _build(args: argparse.Namespace) -> int:
    from kvd.phantom.pool import PhantomPool
    from kvd.seeds import RESERVED_PHANTOM_SEEDS as RESERVED_SEEDS
    from kvd.seeds import reserved

    lo, hi = args.seeds
    if not 0 <= lo < hi:
        print(f"kvd phantoms build: --seeds needs 0 <= LOW < HIGH, got {lo} {hi}", file=sys.stderr)
        return 2
    if not 1 <= args.jobs <= 64:
        print(f"kvd phantoms build: --jobs must be in [1, 64], got {args.jobs}", file=sys.stderr)
        return 2
    if reserved(range(lo, hi)):
        r0, r1 = RESERVED_SEEDS
        print(
            f"note: seeds {r0}-{r1 - 1} are reserved for independent checks; `kvd train` "
            "refuses them",
            file=sys.stderr,
        )
    pool = PhantomPool(_folder(args.out))
    print(f"phantom pool {pool.folder}: seeds {lo}-{hi - 1}, generator {pool.fingerprint}")
    report = pool.build(range(lo, hi), jobs=args.jobs, progress=not args.no_progress)
    for seed, problems in sorted(report.failed.items()):
        print(f"kvd phantoms build: seed {seed} failed its checks: {problems}", file=sys.stderr)
    if report.interrupted:
        print("interrupted: run the same command again to finish", file=sys.stderr)
        return 130
    return 1 if report.failed else 0


def _info(args: argparse.Namespace) -> int:
    from collections import Counter

    from kvd.phantom.pool import PhantomPool

    pool = PhantomPool(_folder(args.pool))
    seeds = pool.seeds()
    stale = pool.stale_seeds()
    print(f"phantom pool {pool.folder} (generator {pool.fingerprint})")
    if seeds:
        types = Counter(pool.arch_types().values())
        print(f"{len(seeds)} phantoms, seeds {seeds[0]}-{seeds[-1]}")
        print("arch types: " + ", ".join(f"{t} {types[t]}" for t in sorted(types)))
    else:
        print("no phantoms of this generator")
    if stale:
        print(
            f"{len(stale)} stale phantoms (another generator): `kvd phantoms build` rebuilds them"
        )
    return 0
