//! The planner the tool uses: spacer-plan's angular-lattice A*, over a costmap raster.

use spacer_plan::{CostGrid, PlanOutcome, PlannerConfig};

use crate::engine::{PathPlanner, PlannedPath};
use crate::{Error, Result};
use spacer_model::Costmap;

/// spacer-plan's lattice A* (position mode by default), with a small cost per metre so that
/// among equally cheap paths the shorter one wins (see `docs/CLI.md`).
#[derive(Debug, Clone, Copy)]
pub struct LatticePlanner {
    /// The planner's settings.
    pub cfg: PlannerConfig,
}

/// Default extra cost per metre of path (costs are in [0, 1] per metre of terrain).
pub const DEFAULT_COST_PER_M: f64 = 0.02;

impl Default for LatticePlanner {
    fn default() -> Self {
        Self {
            cfg: PlannerConfig {
                cost_per_m: DEFAULT_COST_PER_M,
                ..PlannerConfig::default()
            },
        }
    }
}

impl LatticePlanner {
    /// Checks the settings (headings, step, cost per metre) without planning, so that a bad
    /// flag fails before any costmap is made.
    pub fn check(&self) -> Result<()> {
        spacer_plan::Planner::new(&self.cfg)
            .map(|_| ())
            .map_err(|source| Error::PlanSettings {
                field: "--headings / --cost-per-m",
                source,
            })
    }
}

/// The spacer-plan grid of a raster: unknown (non-finite) cells are impassable, negative costs
/// are clamped to 0.
pub(crate) fn cost_grid(raster: &Costmap, cell_size_m: f64) -> Result<CostGrid> {
    let costs = raster
        .costs()
        .iter()
        .map(|&c| {
            if c.is_finite() {
                c.max(0.0)
            } else {
                f32::INFINITY
            }
        })
        .collect();
    Ok(CostGrid::new(
        raster.width() as usize,
        raster.height() as usize,
        costs,
        cell_size_m,
    )?)
}

impl PathPlanner for LatticePlanner {
    fn name(&self) -> &'static str {
        "lattice-a*"
    }

    fn plan(
        &self,
        raster: &Costmap,
        cell_size_m: f64,
        start: (u32, u32),
        goal: (u32, u32),
    ) -> Result<PlannedPath> {
        let grid = cost_grid(raster, cell_size_m)?;
        let outcome = spacer_plan::plan(
            &grid,
            (start.0 as usize, start.1 as usize),
            (goal.0 as usize, goal.1 as usize),
            &self.cfg,
        )?;
        let path = match outcome {
            PlanOutcome::Found(path) => path,
            PlanOutcome::Unreachable(_) => {
                return Err(Error::Plan {
                    message: format!(
                        "no path from ({}, {}) to ({}, {}): the goal cannot be reached without crossing unknown cells",
                        start.0, start.1, goal.0, goal.1
                    ),
                })
            }
        };
        let waypoints_cells: Vec<(f32, f32)> = path
            .cells
            .iter()
            .map(|&(x, y)| (x as f32 + 0.5, y as f32 + 0.5))
            .collect();
        // Heading of the move arriving at each vertex (the start takes the first move's).
        let mut headings_rad: Vec<f32> = waypoints_cells
            .windows(2)
            .map(|w| (w[1].1 - w[0].1).atan2(w[1].0 - w[0].0))
            .collect();
        if let Some(&first) = headings_rad.first() {
            headings_rad.insert(0, first);
        } else {
            headings_rad.push(0.0);
        }
        Ok(PlannedPath {
            waypoints_cells,
            headings_rad,
            cost: path.cost,
            length_m: path.length_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall of high cost with a cheap gap: the path goes through the gap.
    #[test]
    fn plans_around_expensive_cells() {
        let (w, h) = (40u32, 40u32);
        let costs = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if x == 20 && y > 5 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let raster = Costmap::new(w, h, costs).expect("raster");
        let path = LatticePlanner::default()
            .plan(&raster, 0.1, (5, 35), (35, 35))
            .expect("path");
        assert!(
            path.waypoints_cells.iter().any(|&(_, y)| y < 7.0),
            "{:?}",
            path.waypoints_cells
        );
        assert_eq!(path.waypoints_cells.len(), path.headings_rad.len());
        let last = path.waypoints_cells[path.waypoints_cells.len() - 1];
        assert_eq!(last, (35.5, 35.5));
    }

    #[test]
    fn unknown_cells_are_impassable() {
        let raster = Costmap::new(3, 1, vec![0.0, f32::NAN, 0.0]).expect("raster");
        let err = LatticePlanner::default()
            .plan(&raster, 0.1, (0, 0), (2, 0))
            .expect_err("blocked");
        assert!(err.to_string().contains("no path"), "{err}");
    }
}
