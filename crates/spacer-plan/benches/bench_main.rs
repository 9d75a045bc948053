//! Planner benchmarks on deterministic fractal costmaps (256, 512, 1024 cells a side) with 8
//! and 40 headings. Each case first checks that the optimal cost it finds equals the known
//! value, so the benchmark cannot get fast by being wrong.
//!
//! Run with `nice -n 5 cargo bench -p spacer-plan`; `scripts/bench_skimage.sh` times
//! scikit-image on the same maps.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use spacer_plan::{fractal_costmap, PlanOutcome, Planner, PlannerConfig};

/// The seed of the benchmark maps (shared with `examples/bench_maps.rs`).
const SEED: u64 = 2026;

/// `(size, headings, optimal cost)` from `(2, 2)` to `(size - 3, size - 3)`. The 8-heading
/// costs equal scikit-image's `route_through_array(fully_connected=True, geometric=True)` on
/// the same maps (see `scripts/bench_skimage.sh`).
const CASES: &[(usize, usize, f64)] = &[
    (256, 8, 108.230405091384),
    (256, 40, 107.602355935166),
    (512, 8, 161.580688422528),
    (512, 40, 159.830422625449),
    (1024, 8, 272.001390390093),
    (1024, 40, 267.027104239452),
];

fn plan_cost(planner: &mut Planner, grid: &spacer_plan::CostGrid, size: usize) -> f64 {
    match planner.plan(grid, (2, 2), (size - 3, size - 3)) {
        Ok(PlanOutcome::Found(p)) => p.cost,
        Ok(PlanOutcome::Unreachable(_)) => panic!("benchmark map {size} has no path"),
        Err(e) => panic!("benchmark query failed: {e}"),
    }
}

fn fractal_planning(c: &mut Criterion) {
    let mut group = c.benchmark_group("plan_fractal");
    group.sample_size(10);
    for &size in &[256, 512, 1024] {
        let grid = match fractal_costmap(size, size, SEED) {
            Ok(g) => g,
            Err(e) => panic!("fractal map: {e}"),
        };
        for &(_, n_headings, expected) in CASES.iter().filter(|case| case.0 == size) {
            let cfg = PlannerConfig {
                n_headings,
                ..PlannerConfig::default()
            };
            let mut planner = match Planner::new(&cfg) {
                Ok(p) => p,
                Err(e) => panic!("planner: {e}"),
            };
            let cost = plan_cost(&mut planner, &grid, size);
            assert!(
                (cost - expected).abs() <= 1e-6 * expected,
                "{size}x{size}, {n_headings} headings: cost {cost:.9}, expected {expected:.9}"
            );
            group.bench_with_input(
                BenchmarkId::new(format!("{n_headings}_headings"), format!("{size}x{size}")),
                &size,
                |b, &size| b.iter(|| plan_cost(&mut planner, &grid, size)),
            );
        }
    }
    group.finish();
}

criterion_group!(benches, fractal_planning);
criterion_main!(benches);
