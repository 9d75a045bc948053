"""Times scikit-image's route_through_array on the maps bench_maps wrote and prints a table
beside the Rust timings (called by scripts/bench_skimage.sh)."""
import json
import sys
import time

import numpy as np
import skimage
from skimage.graph import route_through_array


def main():
    rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    sizes = sorted({r["size"] for r in rows})
    print(f"scikit-image {skimage.__version__}, numpy {np.__version__}; best of {repeats}")
    print("| map | skimage 8-conn (ms) | spacer-plan 8 headings (ms) | speed-up | "
          "spacer-plan 40 headings (ms) | 8-conn cost skimage / rust | 40-heading cost |")
    print("|---|---|---|---|---|---|---|")
    ok = True
    for size in sizes:
        r8 = next(r for r in rows if r["size"] == size and r["headings"] == 8)
        r40 = next(r for r in rows if r["size"] == size and r["headings"] == 40)
        costs = np.load(r8["file"]).astype(np.float64)
        start = (r8["start"][1], r8["start"][0])
        goal = (r8["goal"][1], r8["goal"][0])
        best = float("inf")
        cost = None
        for _ in range(repeats):
            t0 = time.perf_counter()
            _, cost = route_through_array(costs, start, goal, fully_connected=True, geometric=True)
            best = min(best, time.perf_counter() - t0)
        match = abs(cost - r8["cost"]) <= 1e-6 * cost
        ok &= match
        print(f"| {size}x{size} | {best * 1e3:.1f} | {r8['seconds'] * 1e3:.1f} | "
              f"{best / r8['seconds']:.1f}x | {r40['seconds'] * 1e3:.1f} | "
              f"{cost:.6f} / {r8['cost']:.6f}{'' if match else ' MISMATCH'} | {r40['cost']:.6f} |")
    if not ok:
        sys.exit("8-connected costs differ from scikit-image")


if __name__ == "__main__":
    main()
