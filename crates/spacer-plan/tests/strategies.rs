//! Random costmaps and queries for the property tests.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spacer_plan::CostGrid;

/// A random map with a passable start and goal.
#[derive(Debug, Clone)]
pub(crate) struct Scenario {
    pub(crate) grid: CostGrid,
    pub(crate) start: (usize, usize),
    pub(crate) goal: (usize, usize),
}

/// A `width x height` map with costs uniform in `[0.05, 1]`, a `blocked` fraction of cells
/// impassable, and a random passable start and goal.
pub(crate) fn scenario(width: usize, height: usize, blocked: f64, seed: u64) -> Scenario {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut costs: Vec<f32> = (0..width * height)
        .map(|_| {
            if rng.gen::<f64>() < blocked {
                f32::INFINITY
            } else {
                rng.gen_range(0.05f32..1.0)
            }
        })
        .collect();
    let mut pick = |costs: &mut Vec<f32>| {
        let i = rng.gen_range(0..width * height);
        if !costs[i].is_finite() {
            costs[i] = 0.5;
        }
        (i % width, i / width)
    };
    let start = pick(&mut costs);
    let goal = pick(&mut costs);
    let cell_size_m = 0.25 + f64::from(u8::try_from(seed % 4).unwrap_or(0));
    let grid = CostGrid::new(width, height, costs, cell_size_m).expect("valid random grid");
    Scenario { grid, start, goal }
}

/// Scenarios of 6 to 30 cells a side with up to 30 % impassable cells.
pub(crate) fn scenarios() -> impl Strategy<Value = Scenario> {
    (6usize..30, 6usize..30, 0.0f64..0.3, any::<u64>())
        .prop_map(|(w, h, blocked, seed)| scenario(w, h, blocked, seed))
}

/// A deterministic proptest configuration (fixed seed, no failure files).
pub(crate) fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5BACE5),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}
