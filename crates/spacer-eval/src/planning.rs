//! Q2 deployments: planning grids from costmaps, seeded start/goal pairs, and the 40-heading
//! lattice A* of spacer-plan on the ground truth and on each method's costmap.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use spacer_plan::{
    hausdorff, rasterize_path, regrets, CostGrid, PlanOutcome, Planner, PlannerConfig,
};

use crate::error::Result;
use crate::raster::downsample_mean;

/// How deployments are set up.
#[derive(Debug, Clone, Copy)]
pub struct PlanSetup {
    /// Longest side of the planning grid in cells (costmaps are area-averaged down to it).
    pub max_side: usize,
    /// Lattice headings (40 in the paper).
    pub n_headings: usize,
    /// Cost per cell of length added to the costmap integral, so that paths over zero-cost
    /// terrain still prefer to be short.
    pub cost_per_cell: f64,
    /// Start/goal pairs per image and setting.
    pub pairs_per_image: usize,
    /// Start and goal are at least this fraction of the grid diagonal apart.
    pub min_dist_frac: f64,
}

impl Default for PlanSetup {
    fn default() -> Self {
        PlanSetup {
            max_side: 128,
            n_headings: 40,
            cost_per_cell: 0.1,
            pairs_per_image: 3,
            min_dist_frac: 0.5,
        }
    }
}

impl PlanSetup {
    /// The planner's configuration.
    pub(crate) fn planner_config(&self) -> PlannerConfig {
        PlannerConfig {
            n_headings: self.n_headings,
            cost_per_m: self.cost_per_cell,
            ..PlannerConfig::default()
        }
    }

    /// The planning grid size for an image of `(w, h)` pixels.
    pub(crate) fn grid_size(&self, w: usize, h: usize) -> (usize, usize) {
        let long = w.max(h);
        if long <= self.max_side {
            return (w, h);
        }
        let s = self.max_side as f64 / long as f64;
        (
            ((w as f64 * s).round() as usize).max(1),
            ((h as f64 * s).round() as usize).max(1),
        )
    }
}

/// A costmap (finite everywhere) area-averaged to the planning grid, as a [`CostGrid`] with
/// 1-unit cells.
pub(crate) fn planning_grid(
    costs: &[f32],
    w: usize,
    h: usize,
    pw: usize,
    ph: usize,
) -> Result<CostGrid> {
    let small = downsample_mean(costs, w, h, pw, ph);
    let small: Vec<f32> = small.into_iter().map(|c| c.max(0.0)).collect();
    Ok(CostGrid::new(pw, ph, small, 1.0)?)
}

/// Seeded start/goal pairs among `valid` planning cells, at least `min_dist` cells apart. Fewer
/// pairs come back when the valid cells do not allow them (after a bounded number of draws).
pub(crate) fn sample_endpoints(
    valid: &[bool],
    pw: usize,
    ph: usize,
    n: usize,
    min_dist: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<((usize, usize), (usize, usize))> {
    let cells: Vec<usize> = (0..pw * ph).filter(|&i| valid[i]).collect();
    let mut out = Vec::with_capacity(n);
    if cells.len() < 2 {
        return out;
    }
    let mut tries = 0;
    while out.len() < n && tries < 1000 {
        tries += 1;
        let a = cells[rng.gen_range(0..cells.len())];
        let b = cells[rng.gen_range(0..cells.len())];
        let (ax, ay, bx, by) = (a % pw, a / pw, b % pw, b / pw);
        let d = ((ax as f64 - bx as f64).powi(2) + (ay as f64 - by as f64).powi(2)).sqrt();
        if d >= min_dist {
            out.push(((ax, ay), (bx, by)));
        }
    }
    out
}

/// The metrics of one method in one deployment.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DeploymentMetrics {
    /// Symmetric Hausdorff distance between the rasterised paths, in planning cells.
    pub hausdorff_cells: f64,
    /// `Cbar(Gamma) - Cbar(Gammabar)`.
    pub rho_star: f64,
    /// `C(Gammabar) - C(Gamma)`.
    pub rho_hat: f64,
    /// The method's path (planning cells).
    pub path: Vec<(usize, usize)>,
    /// Planner wall time in seconds.
    pub plan_seconds: f64,
}

/// A path in planning cells and the seconds its search took.
pub(crate) type TimedPath = (Vec<(usize, usize)>, f64);

/// Plans on the ground truth; `None` when the goal is unreachable.
pub(crate) fn plan_ground_truth(
    planner: &mut Planner,
    gt: &CostGrid,
    start: (usize, usize),
    goal: (usize, usize),
) -> Result<Option<TimedPath>> {
    let t0 = std::time::Instant::now();
    let outcome = planner.plan(gt, start, goal)?;
    Ok(match outcome {
        PlanOutcome::Found(p) => Some((p.cells, t0.elapsed().as_secs_f64())),
        PlanOutcome::Unreachable(_) => None,
    })
}

/// Plans on a method's grid and measures it against the ground-truth path.
pub(crate) fn evaluate_method(
    planner: &mut Planner,
    gt: &CostGrid,
    gt_path: &[(usize, usize)],
    predicted: &CostGrid,
    start: (usize, usize),
    goal: (usize, usize),
    cost_per_cell: f64,
) -> Result<Option<DeploymentMetrics>> {
    let t0 = std::time::Instant::now();
    let outcome = planner.plan(predicted, start, goal)?;
    let plan_seconds = t0.elapsed().as_secs_f64();
    let PlanOutcome::Found(path) = outcome else {
        return Ok(None);
    };
    let h = hausdorff(&rasterize_path(&path.cells), &rasterize_path(gt_path))?;
    let r = regrets(gt, predicted, gt_path, &path.cells, cost_per_cell)?;
    Ok(Some(DeploymentMetrics {
        hausdorff_cells: h.symmetric,
        rho_star: r.rho_star,
        rho_hat: r.rho_hat,
        path: path.cells,
        plan_seconds,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn grid_size_bounds_long_side() {
        let s = PlanSetup::default();
        assert_eq!(s.grid_size(256, 160), (128, 80));
        assert_eq!(s.grid_size(100, 60), (100, 60));
    }

    #[test]
    fn endpoints_are_valid_far_and_seeded() {
        let (pw, ph) = (20, 10);
        let valid: Vec<bool> = (0..pw * ph).map(|i| i % pw != 0).collect();
        let mut r1 = ChaCha8Rng::seed_from_u64(3);
        let mut r2 = ChaCha8Rng::seed_from_u64(3);
        let a = sample_endpoints(&valid, pw, ph, 4, 10.0, &mut r1);
        let b = sample_endpoints(&valid, pw, ph, 4, 10.0, &mut r2);
        assert_eq!(a, b);
        assert_eq!(a.len(), 4);
        for ((sx, sy), (gx, gy)) in a {
            assert!(valid[sy * pw + sx] && valid[gy * pw + gx]);
            let d = ((sx as f64 - gx as f64).powi(2) + (sy as f64 - gy as f64).powi(2)).sqrt();
            assert!(d >= 10.0);
        }
    }

    #[test]
    fn identical_maps_have_zero_regret() {
        let costs: Vec<f32> = (0..400).map(|i| ((i * 7919) % 13) as f32 / 13.0).collect();
        let grid = planning_grid(&costs, 20, 20, 20, 20).expect("grid");
        let setup = PlanSetup::default();
        let mut planner = Planner::new(&setup.planner_config()).expect("planner");
        let (path, _) = plan_ground_truth(&mut planner, &grid, (1, 1), (18, 17))
            .expect("plan")
            .expect("reachable");
        let m = evaluate_method(&mut planner, &grid, &path, &grid, (1, 1), (18, 17), 0.1)
            .expect("plan")
            .expect("reachable");
        assert!(m.hausdorff_cells.abs() < 1e-9);
        assert!(m.rho_star.abs() < 1e-9 && m.rho_hat.abs() < 1e-9);
    }
}
