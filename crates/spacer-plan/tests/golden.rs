//! 8-connected costs and paths against scikit-image's `route_through_array`.
//!
//! The data in `tests/data/skimage/` was made with scikit-image 0.26.0 and NumPy 2.4.6 in a
//! temporary virtual environment (`python3 -m venv /tmp/skimage-venv &&
//! /tmp/skimage-venv/bin/pip install scikit-image numpy`) by this snippet:
//!
//! ```python
//! import json, numpy as np
//! from skimage.graph import route_through_array
//! rng = np.random.default_rng(20261214)
//! cases = []
//! for i, (h, w) in enumerate([(9, 12), (16, 16), (24, 31), (40, 33), (17, 50), (48, 48)]):
//!     costs = rng.uniform(0.05, 1.0, size=(h, w)).astype(np.float32)
//!     costs[rng.random((h, w)) < 0.15] = np.inf
//!     free = np.argwhere(np.isfinite(costs))
//!     s, g = free[rng.choice(len(free), 2, replace=False)]
//!     np.save(f"map{i}.npy", costs)
//!     path, cost = route_through_array(costs.astype(np.float64), tuple(s), tuple(g),
//!                                      fully_connected=True, geometric=True)
//!     cases.append({"file": f"map{i}.npy", "start": [int(s[1]), int(s[0])],
//!                   "goal": [int(g[1]), int(g[0])], "cost": float(cost),
//!                   "path": [[int(c), int(r)] for r, c in path]})
//! json.dump({"generator": "scikit-image 0.26.0 route_through_array(fully_connected=True, geometric=True)",
//!            "cases": cases}, open("golden.json", "w"), indent=1)
//! ```
//!
//! Coordinates in the JSON are `[x, y]` = `[column, row]`; scikit-image's start cell costs 0
//! and each move costs `(c_a + c_b) / 2 * length`, which is this planner's 8-connected mode.

use std::path::PathBuf;

use serde::Deserialize;
use spacer_plan::{plan, CostGrid, Heuristic, PlanOutcome, PlannerConfig};

#[derive(Deserialize)]
struct Golden {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    file: String,
    start: (usize, usize),
    goal: (usize, usize),
    cost: f64,
    path: Vec<(usize, usize)>,
}

#[test]
fn eight_connected_matches_scikit_image() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/skimage");
    let text = std::fs::read_to_string(dir.join("golden.json")).expect("golden file");
    let golden: Golden = serde_json::from_str(&text).expect("golden json");
    assert_eq!(golden.cases.len(), 6);
    for case in golden.cases {
        let grid = CostGrid::load(&dir.join(&case.file)).expect("golden map");
        for heuristic in [Heuristic::Euclidean, Heuristic::Zero] {
            let cfg = PlannerConfig {
                heuristic,
                ..PlannerConfig::eight_connected()
            };
            let PlanOutcome::Found(p) = plan(&grid, case.start, case.goal, &cfg).expect("plan")
            else {
                panic!("{}: scikit-image found a path", case.file);
            };
            let rounded = |c: f64| (c * 1e9).round() / 1e9;
            assert_eq!(rounded(p.cost), rounded(case.cost), "{}", case.file);
            assert_eq!(p.cells, case.path, "{}", case.file);
        }
    }
}
