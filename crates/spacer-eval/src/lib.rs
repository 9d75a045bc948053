//! The paper's experiments on real labelled maps: baselines, tables and figures.
//!
//! [`run_eval`] loads every labelled set of a folder at a working resolution, with its
//! preference settings (the set's `preferences.json`), builds the fixed and the random
//! orderings and their ground-truth costs with spacer-prefs' context-level inverse, simulates
//! the operator's clicks, runs the methods ([`MethodId`]: SPACER, ordering-only SPACER,
//! nearest patch, nearest colour, the segmentation baseline, the oracle), and measures Q1 (MAE
//! after the paper's min/max normalisation, [`spacer_model::normalize_min_max`],
//! [`mae_by_class`]), Q2 (40-heading lattice A* of spacer-plan, Hausdorff distance and regrets)
//! and the Q3 ablations. It writes `results.json`, `runtimes.json`, `RESULTS.md` and the
//! figures ([`EvalOutcome`]). [`SelectionData`] scores any costmap method on real labelled sets
//! for model selection. See `docs/EVAL.md`.
#![deny(missing_docs)]

mod baselines;
mod clicks;
mod dataset;
mod error;
mod figures;
mod legend;
mod methods;
mod metrics;
mod planning;
mod preferences;
mod prefs_bridge;
mod question;
mod raster;
mod records;
mod report;
mod run;
mod segmentation;
mod selection;
mod settings;

pub use clicks::{ClassSites, ClickConfig, ClickSites};
pub use dataset::resolve_eval_dir;
pub use error::{Error, Result};
pub use methods::MethodId;
pub use metrics::{gt_costmap, mae_by_class, MaeResult};
pub use planning::PlanSetup;
pub use preferences::Environment;
pub use question::Question;
pub use raster::oracle_costmap;
pub use records::{
    ClassShare, EvalResults, MethodRuntime, Q1Record, Q2Record, Q3CheckpointRecord,
    Q3ContextRecord, RandomOrdering, Runtimes, SetSummary,
};
pub use report::q1_summary_lines;
pub use run::{default_out_dir, run_eval, EvalConfig, EvalOutcome};
pub use segmentation::SegConfig;
pub use selection::{SelectionConfig, SelectionData, SelectionMethod, SelectionScore, SetScore};
pub use settings::{RANDOM_SETTING, RANDOM_STRENGTHS};
