#!/usr/bin/env bash
# Runs scripts/bench_torch.py (the PyTorch side of `cargo xtask bench train-step`) in a
# temporary virtual environment with CPU PyTorch from PyPI.
#
# The venv lives in $SPACER_TORCH_VENV (default: ${TMPDIR:-/tmp}/spacer-bench-torch) and is reused
# when it already has torch; delete it to reclaim the space (the PyPI wheel pulls CUDA
# libraries, about 4 GB, although the benchmark runs on the CPU only).
# Usage: scripts/bench_torch.sh [bench_torch.py arguments...]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${SPACER_TORCH_VENV:-${TMPDIR:-/tmp}/spacer-bench-torch}"
python="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
    echo "bench_torch.sh: installing torch into $venv (large download)" >&2
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
    "$venv/bin/python" -m pip install --quiet torch numpy >&2
fi

exec "$venv/bin/python" "$here/bench_torch.py" "$@"
