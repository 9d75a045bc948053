//! Lattice edge costs and planner behaviour on hand-made maps.

use spacer_plan::{
    path_cost, path_cost_with, plan, CostGrid, Error, Lattice, LatticeMode, PlanOutcome,
    PlannedPath, PlannerConfig,
};

use crate::strategies::scenario;

fn found(outcome: PlanOutcome) -> PlannedPath {
    match outcome {
        PlanOutcome::Found(p) => p,
        PlanOutcome::Unreachable(_) => panic!("expected a path"),
    }
}

#[test]
fn eight_connected_edges_are_the_geometric_rule() {
    let s = scenario(9, 7, 0.0, 3);
    let g = &s.grid;
    let lattice = Lattice::new(8, Some(1)).expect("8-connected lattice");
    for y in 1..6usize {
        for x in 1..8usize {
            for m in lattice.moves() {
                let (bx, by) = (
                    (x as i64 + i64::from(m.dx)) as usize,
                    (y as i64 + i64::from(m.dy)) as usize,
                );
                let ca = f64::from(g.cost(x, y).expect("inside"));
                let cb = f64::from(g.cost(bx, by).expect("inside"));
                let want = (ca + cb) / 2.0 * m.length_cells * g.cell_size_m();
                let got = path_cost(g, &[(x, y), (bx, by)]).expect("valid path");
                assert!(
                    (got - want).abs() <= 1e-12 * want.max(1.0),
                    "{got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn edge_integral_over_cells_is_exact() {
    // A (2, 1) move crosses four cells for a quarter of its length each.
    let costs = vec![1.0, 2.0, 0.0, 0.0, 3.0, 4.0];
    let g = CostGrid::new(3, 2, costs, 2.0).expect("grid");
    let got = path_cost(&g, &[(0, 0), (2, 1)]).expect("path");
    let want = 5f64.sqrt() / 4.0 * (1.0 + 2.0 + 3.0 + 4.0) * 2.0;
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
}

#[test]
fn uniform_map_gives_straight_line_costs() {
    let g = CostGrid::uniform(40, 30, 0.5, 0.2).expect("grid");
    for cfg in [PlannerConfig::eight_connected(), PlannerConfig::default()] {
        let p = found(plan(&g, (2, 3), (32, 3), &cfg).expect("plan"));
        assert!((p.cost - 30.0 * 0.5 * 0.2).abs() < 1e-9, "{}", p.cost);
        assert!((p.length_m - 30.0 * 0.2).abs() < 1e-9);
        assert!(p.cells.iter().all(|&(_, y)| y == 3));
    }
    // 40 headings find the exact straight line to a goal at a lattice angle (5, 2).
    let p = found(plan(&g, (0, 0), (25, 10), &PlannerConfig::default()).expect("plan"));
    let want = (25f64.powi(2) + 100.0).sqrt() * 0.5 * 0.2;
    assert!((p.cost - want).abs() < 1e-9, "{} vs {want}", p.cost);
}

#[test]
fn per_metre_term_adds_length() {
    let g = CostGrid::uniform(20, 20, 0.0, 0.5).expect("grid");
    let cfg = PlannerConfig {
        cost_per_m: 2.0,
        ..PlannerConfig::eight_connected()
    };
    let p = found(plan(&g, (0, 0), (10, 0), &cfg).expect("plan"));
    assert!((p.cost - 10.0 * 0.5 * 2.0).abs() < 1e-12);
    let again = path_cost_with(&g, &p.cells, 2.0).expect("cost");
    assert!((again - p.cost).abs() < 1e-12);
}

#[test]
fn planner_cost_matches_path_cost() {
    for seed in 0..6 {
        let s = scenario(25, 21, 0.1, seed);
        for n in [8, 16, 40] {
            let cfg = PlannerConfig {
                n_headings: n,
                cost_per_m: 0.1,
                ..PlannerConfig::default()
            };
            if let PlanOutcome::Found(p) = plan(&s.grid, s.start, s.goal, &cfg).expect("plan") {
                let c = path_cost_with(&s.grid, &p.cells, 0.1).expect("cost");
                assert!((c - p.cost).abs() <= 1e-9 * c.max(1.0), "{c} vs {}", p.cost);
                assert_eq!(p.cells.first(), Some(&s.start));
                assert_eq!(p.cells.last(), Some(&s.goal));
            }
        }
    }
}

#[test]
fn bad_queries_are_errors_and_walls_are_unreachable() {
    let mut costs = vec![1.0f32; 10 * 10];
    for y in 0..10 {
        costs[y * 10 + 5] = f32::INFINITY;
    }
    let g = CostGrid::new(10, 10, costs, 1.0).expect("grid");
    let cfg = PlannerConfig::default();
    let err = plan(&g, (10, 0), (0, 0), &cfg).expect_err("start outside");
    assert!(
        matches!(err, Error::OutOfBounds { what: "start", .. }),
        "{err}"
    );
    let err = plan(&g, (0, 0), (5, 5), &cfg).expect_err("goal on wall");
    assert!(
        matches!(err, Error::Impassable { what: "goal", .. }),
        "{err}"
    );
    for n in [8, 16, 40] {
        let cfg = PlannerConfig {
            n_headings: n,
            ..PlannerConfig::default()
        };
        let out = plan(&g, (0, 0), (9, 9), &cfg).expect("valid query");
        assert!(
            matches!(out, PlanOutcome::Unreachable(s) if s.expanded > 0),
            "{n} headings"
        );
    }
    let bad = PlannerConfig {
        n_headings: 40,
        step_cells: Some(1),
        ..PlannerConfig::default()
    };
    assert!(matches!(
        plan(&g, (0, 0), (1, 1), &bad),
        Err(Error::InvalidConfig { .. })
    ));
}

#[test]
fn start_equal_goal_costs_nothing() {
    let g = CostGrid::uniform(5, 5, 1.0, 1.0).expect("grid");
    let p = found(plan(&g, (2, 2), (2, 2), &PlannerConfig::default()).expect("plan"));
    assert_eq!(p.cells, vec![(2, 2)]);
    assert_eq!(p.cost, 0.0);
}

#[test]
fn planning_is_deterministic() {
    // A uniform map has many optimal paths: tie-breaking must pick the same one every time.
    let g = CostGrid::uniform(30, 30, 1.0, 1.0).expect("grid");
    let cfg = PlannerConfig::eight_connected();
    let a = found(plan(&g, (0, 0), (20, 9), &cfg).expect("plan"));
    let b = found(plan(&g, (0, 0), (20, 9), &cfg).expect("plan"));
    assert_eq!(a.cells, b.cells);
    assert_eq!(a.stats.expanded, b.stats.expanded);
}

#[test]
fn se2_respects_the_heading_change_limit() {
    let s = scenario(30, 30, 0.1, 11);
    let free = PlannerConfig {
        n_headings: 16,
        mode: LatticeMode::Se2 {
            max_heading_change: 8,
            start_heading: None,
        },
        ..PlannerConfig::default()
    };
    let pos = PlannerConfig {
        n_headings: 16,
        ..PlannerConfig::default()
    };
    let a = plan(&s.grid, s.start, s.goal, &free).expect("plan");
    let b = plan(&s.grid, s.start, s.goal, &pos).expect("plan");
    match (a, b) {
        (PlanOutcome::Found(a), PlanOutcome::Found(b)) => {
            assert!((a.cost - b.cost).abs() < 1e-9 * b.cost.max(1.0))
        }
        (PlanOutcome::Unreachable(_), PlanOutcome::Unreachable(_)) => {}
        _ => panic!("se2 with free turns and position mode disagree"),
    }
    let limited = PlannerConfig {
        n_headings: 16,
        mode: LatticeMode::Se2 {
            max_heading_change: 1,
            start_heading: Some(0),
        },
        ..PlannerConfig::default()
    };
    let g = CostGrid::uniform(40, 40, 1.0, 1.0).expect("grid");
    let p = found(plan(&g, (5, 20), (5, 30), &limited).expect("plan"));
    assert_eq!(p.headings[0], 0);
    for w in p
        .headings
        .windows(2)
        .take(p.headings.len().saturating_sub(2))
    {
        let d = (i64::from(w[1]) - i64::from(w[0])).rem_euclid(16);
        assert!(d <= 1 || d >= 15, "heading jump {w:?}");
    }
    // Curvature-limited paths are longer than the free ones.
    let free_p = found(plan(&g, (5, 20), (5, 30), &pos).expect("plan"));
    assert!(p.cost > free_p.cost + 1.0);
    // With no turning at all, a goal behind the start cannot be reached.
    let straight = PlannerConfig {
        n_headings: 16,
        mode: LatticeMode::Se2 {
            max_heading_change: 0,
            start_heading: Some(0),
        },
        ..PlannerConfig::default()
    };
    let out = plan(&g, (20, 20), (10, 20), &straight).expect("valid query");
    assert!(matches!(out, PlanOutcome::Unreachable(_)));
    let out = plan(&g, (20, 20), (30, 20), &straight).expect("valid query");
    assert!(matches!(out, PlanOutcome::Found(_)));
}

#[test]
fn start_equal_to_goal_is_a_path_of_length_zero() {
    let grid = CostGrid::new(5, 5, vec![0.5; 25], 0.1).expect("grid");
    let path = found(plan(&grid, (2, 3), (2, 3), &PlannerConfig::default()).expect("plans"));
    assert_eq!(path.cells, vec![(2, 3)]);
    // +0.0 exactly: `sum` of no moves gave -0.0, which JSON shows as `-0.0`.
    assert_eq!(
        path.length_m.to_bits(),
        0.0f64.to_bits(),
        "{}",
        path.length_m
    );
    assert_eq!(path.cost.to_bits(), 0.0f64.to_bits(), "{}", path.cost);
}
