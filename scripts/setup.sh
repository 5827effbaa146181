#!/usr/bin/env bash
# One-command set-up: a virtual environment in .venv with kvd and everything it uses.
# torch/torchvision are pinned to releases pip finds on local disk where available.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e ".[all]"
# numba compiles its kernels at their first use (~40 s) and caches them: do it now, so the
# first `kvd demo` is as fast as the second.
.venv/bin/python -m kvd.warmup
echo "kvd installed in .venv: run '.venv/bin/kvd --help'"
