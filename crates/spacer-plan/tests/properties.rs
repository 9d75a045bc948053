//! Laws checked on random maps with a deterministic proptest runner, and the file readers
//! fed arbitrary bytes.

use proptest::prelude::*;
use spacer_plan::{
    compare_plans, hausdorff, plan, rasterize_path, ComparisonOutcome, CostGrid, Heuristic,
    LatticeMode, PlanOutcome, PlannerConfig,
};

use crate::strategies::{config, grid_header_like_text, npy_like_bytes, scenario, scenarios};

fn cost_of(outcome: &PlanOutcome) -> Option<f64> {
    outcome.path().map(|p| p.cost)
}

proptest! {
    #![proptest_config(config(48))]

    #[test]
    fn astar_equals_dijkstra(s in scenarios(), n_idx in 0usize..3, cost_per_m in 0.0f64..0.5) {
        let n_headings = [8, 16, 40][n_idx];
        let astar = PlannerConfig { n_headings, cost_per_m, ..PlannerConfig::default() };
        let dijkstra = PlannerConfig { heuristic: Heuristic::Zero, ..astar };
        let a = plan(&s.grid, s.start, s.goal, &astar).expect("plan");
        let d = plan(&s.grid, s.start, s.goal, &dijkstra).expect("plan");
        match (cost_of(&a), cost_of(&d)) {
            (Some(ca), Some(cd)) => {
                prop_assert!((ca - cd).abs() <= 1e-9 * cd.max(1.0), "{} vs {}", ca, cd);
                prop_assert!(a.stats().expanded <= d.stats().expanded);
            }
            (None, None) => {}
            _ => prop_assert!(false, "A* and Dijkstra disagree on reachability"),
        }
    }

    #[test]
    fn se2_astar_equals_dijkstra(s in scenarios(), turn in 0u32..4) {
        let astar = PlannerConfig {
            n_headings: 16,
            mode: LatticeMode::Se2 { max_heading_change: turn, start_heading: None },
            ..PlannerConfig::default()
        };
        let dijkstra = PlannerConfig { heuristic: Heuristic::Zero, ..astar };
        let a = plan(&s.grid, s.start, s.goal, &astar).expect("plan");
        let d = plan(&s.grid, s.start, s.goal, &dijkstra).expect("plan");
        match (cost_of(&a), cost_of(&d)) {
            (Some(ca), Some(cd)) => prop_assert!((ca - cd).abs() <= 1e-9 * cd.max(1.0)),
            (None, None) => {}
            _ => prop_assert!(false, "A* and Dijkstra disagree on reachability"),
        }
    }

    #[test]
    fn regrets_are_non_negative(seed in any::<u64>(), w in 8usize..28, h in 8usize..28) {
        // Two independent random costmaps on the same shape (the impassable cells differ, so
        // only deployments where both paths stay finite are compared).
        let gt = scenario(w, h, 0.0, seed);
        let pred = scenario(w, h, 0.0, seed ^ 0xABCDEF);
        let pred_grid = pred.grid.with_cell_size_m(gt.grid.cell_size_m()).expect("cell size");
        for cfg in [PlannerConfig::eight_connected(), PlannerConfig::default()] {
            if let ComparisonOutcome::Compared(c) =
                compare_plans(&gt.grid, &pred_grid, gt.start, gt.goal, &cfg).expect("compare")
            {
                let tol = 1e-9 * c.gamma_bar.cost.max(1.0);
                prop_assert!(c.regrets.rho_star >= -tol, "rho_star {}", c.regrets.rho_star);
                prop_assert!(c.regrets.rho_hat >= -tol, "rho_hat {}", c.regrets.rho_hat);
            }
        }
    }

    #[test]
    fn hausdorff_is_symmetric_and_zero_on_itself(s in scenarios()) {
        let cfg = PlannerConfig::default();
        let other_goal = (s.grid.width() - 1 - s.goal.0, s.grid.height() - 1 - s.goal.1);
        if s.grid.is_impassable(other_goal.0, other_goal.1) {
            return Ok(());
        }
        let a = plan(&s.grid, s.start, s.goal, &cfg).expect("plan");
        let b = plan(&s.grid, s.start, other_goal, &cfg).expect("plan");
        if let (Some(a), Some(b)) = (a.path(), b.path()) {
            let (ra, rb) = (rasterize_path(&a.cells), rasterize_path(&b.cells));
            let ab = hausdorff(&ra, &rb).expect("non-empty");
            let ba = hausdorff(&rb, &ra).expect("non-empty");
            prop_assert_eq!(ab.symmetric, ba.symmetric);
            prop_assert_eq!(ab.directed_ab, ba.directed_ba);
            prop_assert_eq!(hausdorff(&ra, &ra).expect("non-empty").symmetric, 0.0);
        }
    }
}

proptest! {
    #![proptest_config(config(256))]

    /// Every file reader returns a result, never a panic, whatever the bytes: `.npy` (with
    /// hostile shapes that overflow), a JSON header and a 16-bit PNG.
    #[test]
    fn readers_never_panic_on_any_bytes(
        npy in npy_like_bytes(),
        header in grid_header_like_text(),
        png in prop::collection::vec(any::<u8>(), 0..128),
    ) {
        let dir = tempfile::tempdir().expect("tempdir");
        let npy_path = dir.path().join("grid.npy");
        std::fs::write(&npy_path, &npy).expect("write");
        let loaded = std::panic::catch_unwind(|| CostGrid::load_npy(&npy_path).is_ok());
        prop_assert!(loaded.is_ok(), "load_npy panicked");
        let json_path = dir.path().join("grid.json");
        std::fs::write(&json_path, &header).expect("write");
        let loaded = std::panic::catch_unwind(|| CostGrid::load(&json_path).is_ok());
        prop_assert!(loaded.is_ok(), "load (json) panicked on {}", header);
        let png_path = dir.path().join("grid.png");
        let mut signed = b"\x89PNG\r\n\x1a\n".to_vec();
        signed.extend_from_slice(&png);
        std::fs::write(&png_path, &signed).expect("write");
        let loaded = std::panic::catch_unwind(|| CostGrid::load(&png_path).is_ok());
        prop_assert!(loaded.is_ok(), "load (png) panicked");
    }
}
