"""Time the full `kvd demo` (shipped models, all three targets): total and per-stage seconds.

Prints ``key: value`` lines: ``total_s`` (target: under 120 s on a 2-core CPU), the seconds
of each stage (see ``kvd.cli.demo.DemoResult``), steps and ``success_LSA``/``_LCA``/``_BCA``
(1 or 0). Run by hand: ``python -m benchmarks.demo [--policies state|kvd] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=None, help="keep the demo's files here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--phantom", default="arch-I")
    parser.add_argument("--policies", choices=("state", "kvd"), default="state")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from kvd.cli.demo import DemoConfig, run_demo

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "demo"
        res = run_demo(
            DemoConfig(
                out=out,
                seed=args.seed,
                phantom=args.phantom,
                policies=args.policies,
                verbose=False,
            )
        )
    print(f"total_s: {res.seconds['total']:.1f}")
    for stage in ("setup", "models", "knowledge", "perception", "policy", "physics", "outputs"):
        print(f"{stage}_s: {res.seconds[stage]:.2f}")
    for target, steps in res.steps.items():
        print(f"steps_{target}: {steps}")
    for target, ok in res.success.items():
        print(f"success_{target}: {int(ok)}")


if __name__ == "__main__":
    main()
