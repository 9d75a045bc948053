//! Path metrics: exact path cost under any costmap, directed and symmetric Hausdorff distance,
//! and the paper's two regrets (`rho_star` on the ground truth, `rho_hat` on the prediction).

use crate::lattice::walk_segment;
use crate::{CostGrid, Error, PlanOutcome, PlannedPath, Planner, PlannerConfig, Result};

fn check_path(grid: &CostGrid, path: &[(usize, usize)], what: &'static str) -> Result<()> {
    if path.is_empty() {
        return Err(Error::EmptyPath { what });
    }
    if let Some(&(x, y)) = path.iter().find(|&&(x, y)| !grid.contains(x, y)) {
        return Err(Error::OutOfBounds {
            what: "path cell",
            x,
            y,
            width: grid.width(),
            height: grid.height(),
        });
    }
    Ok(())
}

/// The integral of `grid`'s costs along the polyline through the centres of `path`'s cells
/// (cost per metre times metres, exact for piecewise-constant cells), without any per-metre
/// term. `+inf` when the path passes through an impassable cell. A one-cell path costs 0.
pub fn path_cost(grid: &CostGrid, path: &[(usize, usize)]) -> Result<f64> {
    check_path(grid, path, "path")?;
    let w = grid.width();
    let costs = grid.costs();
    let mut integral = 0.0f64;
    for p in path.windows(2) {
        walk_segment(
            p[0].0 as i64,
            p[0].1 as i64,
            p[1].0 as i64,
            p[1].1 as i64,
            |cx, cy, len| integral += f64::from(costs[cy as usize * w + cx as usize]) * len,
        );
    }
    Ok(integral * grid.cell_size_m())
}

/// [`path_cost`] plus `cost_per_m` times the path's length: the planner's objective.
pub fn path_cost_with(grid: &CostGrid, path: &[(usize, usize)], cost_per_m: f64) -> Result<f64> {
    let integral = path_cost(grid, path)?;
    Ok(integral + cost_per_m * path_length_cells(path) * grid.cell_size_m())
}

/// Length of the polyline through `path`'s cell centres, in cells.
pub fn path_length_cells(path: &[(usize, usize)]) -> f64 {
    path.windows(2)
        .map(|p| (p[1].0 as f64 - p[0].0 as f64).hypot(p[1].1 as f64 - p[0].1 as f64))
        .sum()
}

/// Every cell the polyline through `path`'s cell centres passes through with positive length,
/// in order, without consecutive repeats. A lattice path with steps of several cells becomes a
/// dense cell chain, so Hausdorff distances do not depend on the step length.
pub fn rasterize_path(path: &[(usize, usize)]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    if let Some(&first) = path.first() {
        out.push(first);
    }
    for p in path.windows(2) {
        walk_segment(
            p[0].0 as i64,
            p[0].1 as i64,
            p[1].0 as i64,
            p[1].1 as i64,
            |cx, cy, _| {
                let c = (cx as usize, cy as usize);
                if out.last() != Some(&c) {
                    out.push(c);
                }
            },
        );
    }
    out
}

/// Hausdorff distances between two point sets, in one unit (cells or metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hausdorff {
    /// `max_{a in A} min_{b in B} |a - b|`.
    pub directed_ab: f64,
    /// `max_{b in B} min_{a in A} |a - b|`.
    pub directed_ba: f64,
    /// `max(directed_ab, directed_ba)`.
    pub symmetric: f64,
}

impl Hausdorff {
    /// All three distances multiplied by `cell_size_m` (cells to metres).
    pub fn scaled(self, cell_size_m: f64) -> Self {
        Self {
            directed_ab: self.directed_ab * cell_size_m,
            directed_ba: self.directed_ba * cell_size_m,
            symmetric: self.symmetric * cell_size_m,
        }
    }
}

/// Directed Hausdorff distance from `a` to `b` in cells (between cell centres). Errors when
/// either is empty.
pub fn directed_hausdorff(a: &[(usize, usize)], b: &[(usize, usize)]) -> Result<f64> {
    if a.is_empty() {
        return Err(Error::EmptyPath { what: "first path" });
    }
    if b.is_empty() {
        return Err(Error::EmptyPath {
            what: "second path",
        });
    }
    // Early break (Taha & Hanbury 2015): stop scanning b once a point closer than the current
    // maximum is found, since that a cannot raise the maximum.
    let mut max_d2 = 0i64;
    for &(ax, ay) in a {
        let mut min_d2 = i64::MAX;
        for &(bx, by) in b {
            let dx = ax as i64 - bx as i64;
            let dy = ay as i64 - by as i64;
            let d2 = dx * dx + dy * dy;
            if d2 < min_d2 {
                min_d2 = d2;
                if min_d2 <= max_d2 {
                    break;
                }
            }
        }
        max_d2 = max_d2.max(min_d2);
    }
    Ok((max_d2 as f64).sqrt())
}

/// Directed (both ways) and symmetric Hausdorff distance between two paths, in cells, over
/// the given points. Use [`rasterize_path`] first to compare the cells the paths traverse and
/// [`Hausdorff::scaled`] for metres.
pub fn hausdorff(a: &[(usize, usize)], b: &[(usize, usize)]) -> Result<Hausdorff> {
    let directed_ab = directed_hausdorff(a, b)?;
    let directed_ba = directed_hausdorff(b, a)?;
    Ok(Hausdorff {
        directed_ab,
        directed_ba,
        symmetric: directed_ab.max(directed_ba),
    })
}

/// The paper's two regrets for one deployment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regrets {
    /// `rho_star = Cbar(Gamma) - Cbar(Gammabar)`: extra ground-truth cost of the path planned
    /// on the prediction. `>= 0` (up to rounding) when Gammabar is optimal on the ground truth.
    pub rho_star: f64,
    /// `rho_hat = C(Gammabar) - C(Gamma)`: how much worse the prediction judges the
    /// ground-truth path than its own. `>= 0` when Gamma is optimal on the prediction.
    pub rho_hat: f64,
}

/// Regrets of `gamma` (planned on `predicted`) against `gamma_bar` (planned on
/// `ground_truth`), both costs measured with [`path_cost_with`] and `cost_per_m`. Either is
/// `+inf` when a path crosses a cell impassable in the other map.
pub fn regrets(
    ground_truth: &CostGrid,
    predicted: &CostGrid,
    gamma_bar: &[(usize, usize)],
    gamma: &[(usize, usize)],
    cost_per_m: f64,
) -> Result<Regrets> {
    check_same_shape(ground_truth, predicted)?;
    check_path(ground_truth, gamma_bar, "ground-truth path")?;
    check_path(ground_truth, gamma, "predicted path")?;
    let cbar_gamma = path_cost_with(ground_truth, gamma, cost_per_m)?;
    let cbar_gamma_bar = path_cost_with(ground_truth, gamma_bar, cost_per_m)?;
    let c_gamma_bar = path_cost_with(predicted, gamma_bar, cost_per_m)?;
    let c_gamma = path_cost_with(predicted, gamma, cost_per_m)?;
    Ok(Regrets {
        rho_star: cbar_gamma - cbar_gamma_bar,
        rho_hat: c_gamma_bar - c_gamma,
    })
}

fn check_same_shape(a: &CostGrid, b: &CostGrid) -> Result<()> {
    if (a.width(), a.height()) != (b.width(), b.height()) {
        return Err(Error::ShapeMismatch {
            a_width: a.width(),
            a_height: a.height(),
            b_width: b.width(),
            b_height: b.height(),
        });
    }
    Ok(())
}

/// Everything the paper measures for one deployment.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanComparison {
    /// Gammabar, planned on the ground truth.
    pub gamma_bar: PlannedPath,
    /// Gamma, planned on the prediction.
    pub gamma: PlannedPath,
    /// Hausdorff distance between the rasterised paths, in cells (`directed_ab` is from
    /// Gamma to Gammabar).
    pub hausdorff_cells: Hausdorff,
    /// The same in metres (ground-truth cell size).
    pub hausdorff_m: Hausdorff,
    /// `rho_star` and `rho_hat`.
    pub regrets: Regrets,
}

/// The result of [`compare_plans`].
#[derive(Debug, Clone, PartialEq)]
pub enum ComparisonOutcome {
    /// Both maps had a path.
    Compared(Box<PlanComparison>),
    /// No path on the ground truth (the deployment is ill-posed).
    GroundTruthUnreachable,
    /// No path on the prediction (a failure of the prediction).
    PredictedUnreachable,
}

/// Plans on both costmaps with the same planner and measures Hausdorff distance and regrets.
pub fn compare_plans(
    ground_truth: &CostGrid,
    predicted: &CostGrid,
    start: (usize, usize),
    goal: (usize, usize),
    cfg: &PlannerConfig,
) -> Result<ComparisonOutcome> {
    check_same_shape(ground_truth, predicted)?;
    let mut planner = Planner::new(cfg)?;
    let PlanOutcome::Found(gamma_bar) = planner.plan(ground_truth, start, goal)? else {
        return Ok(ComparisonOutcome::GroundTruthUnreachable);
    };
    let PlanOutcome::Found(gamma) = planner.plan(predicted, start, goal)? else {
        return Ok(ComparisonOutcome::PredictedUnreachable);
    };
    let hausdorff_cells = hausdorff(
        &rasterize_path(&gamma.cells),
        &rasterize_path(&gamma_bar.cells),
    )?;
    let regrets = regrets(
        ground_truth,
        predicted,
        &gamma_bar.cells,
        &gamma.cells,
        cfg.cost_per_m,
    )?;
    Ok(ComparisonOutcome::Compared(Box::new(PlanComparison {
        hausdorff_m: hausdorff_cells.scaled(ground_truth.cell_size_m()),
        hausdorff_cells,
        regrets,
        gamma_bar,
        gamma,
    })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hausdorff_of_shifted_lines() {
        let a: Vec<_> = (0..10).map(|x| (x, 0)).collect();
        let b: Vec<_> = (0..10).map(|x| (x, 3)).collect();
        let h = hausdorff(&a, &b).expect("non-empty");
        assert_eq!((h.directed_ab, h.directed_ba, h.symmetric), (3.0, 3.0, 3.0));
        let short: Vec<_> = (0..5).map(|x| (x, 0)).collect();
        let h = hausdorff(&short, &a).expect("non-empty");
        assert_eq!(h.directed_ab, 0.0);
        assert_eq!(h.directed_ba, 5.0);
        assert_eq!(h.scaled(0.5).symmetric, 2.5);
        assert!(hausdorff(&[], &a).is_err());
    }

    #[test]
    fn rasterize_dense() {
        assert_eq!(
            rasterize_path(&[(0, 0), (2, 1)]),
            vec![(0, 0), (1, 0), (1, 1), (2, 1)]
        );
        assert_eq!(rasterize_path(&[(3, 3)]), vec![(3, 3)]);
    }
}
