//! Angular-lattice A* over terrain costmaps and path metrics (Hausdorff distance, regrets).
//!
//! The planner of the paper's "Accuracy of Planned Paths": a costmap ([`CostGrid`]), an
//! N-heading lattice ([`Lattice`], 40 headings by default) whose edge costs are exact
//! integrals of the piecewise-constant costmap, A* ([`plan`], [`Planner`]) in position or
//! SE(2) mode, and the metrics ([`path_cost`], [`hausdorff`], [`regrets`],
//! [`compare_plans`]). See `docs/PLANNER.md`.
#![deny(missing_docs)]

mod error;
mod fractal;
mod grid;
mod lattice;
mod metrics;
mod npy;
mod render;
mod search;

pub use error::{Error, Result};
pub use fractal::fractal_costmap;
pub use grid::{CostGrid, GridEncoding, GridHeader};
pub use lattice::{walk_segment, Lattice, LatticeMove, MAX_STEP_CELLS};
pub use metrics::{
    compare_plans, directed_hausdorff, hausdorff, path_cost, path_cost_with, path_length_cells,
    rasterize_path, regrets, ComparisonOutcome, Hausdorff, PlanComparison, Regrets,
};
pub use render::{render_costmap, render_overlay, save_overlay, save_png_atomic};
pub use search::{
    plan, Heuristic, LatticeMode, PlanOutcome, PlannedPath, Planner, PlannerConfig, SearchStats,
};
