"""scikit-image side of scripts/bench_skimage.sh.

`bench_skimage.py time RUST_JSONL SIZE REPEATS` times route_through_array(fully_connected=True,
geometric=True) on the map that bench_maps wrote for SIZE and prints one JSON line;
`bench_skimage.py table RUST_JSONL SKIMAGE_JSONL REPEATS` prints the side-by-side table and
fails when an 8-connected cost differs from scikit-image's."""
import json
import sys
import time


def load(path):
    return [json.loads(line) for line in open(path) if line.strip()]


def time_size(rust_jsonl, size, repeats):
    import numpy as np
    import skimage
    from skimage.graph import route_through_array

    r8 = next(r for r in load(rust_jsonl) if r["size"] == size and r["headings"] == 8)
    costs = np.load(r8["file"]).astype(np.float64)
    start = (r8["start"][1], r8["start"][0])
    goal = (r8["goal"][1], r8["goal"][0])
    best, cost = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, cost = route_through_array(costs, start, goal, fully_connected=True, geometric=True)
        best = min(best, time.perf_counter() - t0)
    print(json.dumps({"size": size, "seconds": best, "cost": float(cost),
                      "version": f"scikit-image {skimage.__version__}, numpy {np.__version__}"}))


def table(rust_jsonl, skimage_jsonl, repeats):
    rust, sk = load(rust_jsonl), load(skimage_jsonl)
    print(f"{sk[0]['version']}; best of {repeats} per cell")
    print("| map | skimage 8-conn (ms) | spacer-plan 8 headings (ms) | speed-up | "
          "spacer-plan 40 headings (ms) | 8-conn cost skimage / rust | 40-heading cost |")
    print("|---|---|---|---|---|---|---|")
    ok = True
    for s in sk:
        size = s["size"]
        r8 = next(r for r in rust if r["size"] == size and r["headings"] == 8)
        r40 = next(r for r in rust if r["size"] == size and r["headings"] == 40)
        match = abs(s["cost"] - r8["cost"]) <= 1e-6 * s["cost"]
        ok &= match
        print(f"| {size}x{size} | {s['seconds'] * 1e3:.1f} | {r8['seconds'] * 1e3:.1f} | "
              f"{s['seconds'] / r8['seconds']:.1f}x | {r40['seconds'] * 1e3:.1f} | "
              f"{s['cost']:.6f} / {r8['cost']:.6f}{'' if match else ' MISMATCH'} | "
              f"{r40['cost']:.6f} |")
    if not ok:
        sys.exit("8-connected costs differ from scikit-image")


if __name__ == "__main__":
    if sys.argv[1] == "time":
        time_size(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    else:
        table(sys.argv[2], sys.argv[3], int(sys.argv[4]))
