//! Hausdorff distance, path cost and regrets on hand-made cases.

use spacer_plan::{
    compare_plans, hausdorff, path_cost, regrets, ComparisonOutcome, CostGrid, Error, PlannerConfig,
};

use crate::strategies::scenario;

#[test]
fn regrets_vanish_for_equal_costmaps() {
    for seed in 0..4 {
        let s = scenario(32, 24, 0.1, seed);
        for cfg in [PlannerConfig::eight_connected(), PlannerConfig::default()] {
            match compare_plans(&s.grid, &s.grid, s.start, s.goal, &cfg).expect("compare") {
                ComparisonOutcome::Compared(c) => {
                    assert_eq!(c.regrets.rho_star, 0.0);
                    assert_eq!(c.regrets.rho_hat, 0.0);
                    assert_eq!(c.hausdorff_cells.symmetric, 0.0);
                }
                ComparisonOutcome::GroundTruthUnreachable => {}
                ComparisonOutcome::PredictedUnreachable => panic!("same map, different outcome"),
            }
        }
    }
}

#[test]
fn regrets_on_a_two_corridor_map() {
    // Ground truth: the top corridor (row 0) is cheap, the bottom (row 2) dear; the
    // prediction has them swapped. Row 1 is a wall except at the ends.
    let w = 12;
    let mut gt = vec![0.0f32; w * 3];
    let mut pred = vec![0.0f32; w * 3];
    for x in 0..w {
        gt[x] = 0.1;
        gt[2 * w + x] = 1.0;
        pred[x] = 1.0;
        pred[2 * w + x] = 0.1;
        let wall = if x == 0 || x == w - 1 {
            0.5
        } else {
            f32::INFINITY
        };
        gt[w + x] = wall;
        pred[w + x] = wall;
    }
    let gt = CostGrid::new(w, 3, gt, 1.0).expect("gt");
    let pred = CostGrid::new(w, 3, pred, 1.0).expect("pred");
    let cfg = PlannerConfig::eight_connected();
    let ComparisonOutcome::Compared(c) =
        compare_plans(&gt, &pred, (0, 1), (w - 1, 1), &cfg).expect("compare")
    else {
        panic!("both maps have paths");
    };
    assert!(c.gamma_bar.cells.iter().any(|&(_, y)| y == 0));
    assert!(c.gamma.cells.iter().any(|&(_, y)| y == 2));
    assert!(c.regrets.rho_star > 1.0, "{:?}", c.regrets);
    assert!(c.regrets.rho_hat > 1.0, "{:?}", c.regrets);
    assert_eq!(c.hausdorff_cells.symmetric, 2.0);
    let direct = regrets(&gt, &pred, &c.gamma_bar.cells, &c.gamma.cells, 0.0).expect("regrets");
    assert_eq!(direct, c.regrets);
}

#[test]
fn metric_inputs_are_checked() {
    let g = CostGrid::uniform(4, 4, 1.0, 1.0).expect("grid");
    let other = CostGrid::uniform(5, 4, 1.0, 1.0).expect("grid");
    assert!(matches!(path_cost(&g, &[]), Err(Error::EmptyPath { .. })));
    assert!(matches!(
        path_cost(&g, &[(0, 0), (4, 0)]),
        Err(Error::OutOfBounds { .. })
    ));
    assert_eq!(path_cost(&g, &[(1, 1)]).expect("one cell"), 0.0);
    assert!(matches!(
        regrets(&g, &other, &[(0, 0)], &[(0, 0)], 0.0),
        Err(Error::ShapeMismatch { .. })
    ));
    assert!(hausdorff(&[(0, 0)], &[]).is_err());
}
