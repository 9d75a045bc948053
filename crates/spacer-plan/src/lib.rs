//! Angular-lattice A* over terrain costmaps and path metrics (Hausdorff distance, regrets).
//!
//! The planner of the paper's "Accuracy of Planned Paths": a costmap ([`CostGrid`]), an
//! N-heading lattice ([`Lattice`], 40 headings by default) whose edge costs are exact
//! integrals of the piecewise-constant costmap, A* ([`plan`], [`Planner`]) in position or
//! SE(2) mode, and the metrics ([`path_cost`], [`hausdorff`], [`regrets`],
//! [`compare_plans`]). See `docs/PLANNER.md`.
//!
//! # Examples
//!
//! A 20 x 20 map whose middle column is dear except for a gap near the bottom: the path goes
//! through the gap.
//!
//! ```
//! use spacer_plan::{plan, CostGrid, PlannerConfig};
//!
//! let (w, h) = (20, 20);
//! let costs: Vec<f32> = (0..w * h)
//!     .map(|i| if i % w == 10 && i / w < 16 { 1.0 } else { 0.01 })
//!     .collect();
//! let grid = CostGrid::new(w, h, costs, 1.0)?;
//! let outcome = plan(&grid, (2, 2), (17, 2), &PlannerConfig::default())?;
//! let path = outcome.path().expect("the goal is reachable");
//! assert_eq!(path.cells.first(), Some(&(2, 2)));
//! assert_eq!(path.cells.last(), Some(&(17, 2)));
//! assert!(path.cells.iter().any(|&(_, y)| y >= 16), "the path takes the gap");
//! # Ok::<(), spacer_plan::Error>(())
//! ```
#![deny(missing_docs)]

mod colour;
mod error;
mod fractal;
mod grid;
mod lattice;
mod metrics;
mod npy;
mod render;
mod search;

pub use colour::{cost_colour, UNKNOWN_COLOUR};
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
