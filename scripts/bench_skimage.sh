#!/usr/bin/env bash
# Side-by-side planner benchmark: scikit-image's route_through_array (8-connected, geometric)
# against spacer-plan (8 and 40 headings) on the same deterministic fractal costmaps, timed in
# the same run. Installs scikit-image into a temporary virtual environment from PyPI
# (reuse one with SKIMAGE_VENV=/path/to/venv).
#
#   scripts/bench_skimage.sh                 # sizes 256,512,1024, best of 5
#   SIZES=512 REPEATS=3 scripts/bench_skimage.sh
#
# On a shared machine run it as `nice -n 5 scripts/bench_skimage.sh` and say so with the
# figures. Both sides run single-threaded.
set -euo pipefail
cd "$(dirname "$0")/.."

SIZES="${SIZES:-256,512,1024}"
REPEATS="${REPEATS:-5}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
VENV="${SKIMAGE_VENV:-$WORK/venv}"

if [ ! -x "$VENV/bin/python" ]; then
    echo "installing scikit-image into $VENV" >&2
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q scikit-image numpy
fi

cargo build --release -q -p spacer-plan --example bench_maps
BIN="${CARGO_TARGET_DIR:-target}/release/examples/bench_maps"
# Interleave the two sides size by size so that a change in machine load hits both alike.
for size in ${SIZES//,/ }; do
    "$BIN" "$WORK/maps" "$size" "$REPEATS" >> "$WORK/rust.jsonl"
    OMP_NUM_THREADS=1 "$VENV/bin/python" scripts/bench_skimage.py time "$WORK/rust.jsonl" "$size" \
        "$REPEATS" >> "$WORK/skimage.jsonl"
done
"$VENV/bin/python" scripts/bench_skimage.py table "$WORK/rust.jsonl" "$WORK/skimage.jsonl" "$REPEATS"
