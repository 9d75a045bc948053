//! The paper's experiments on real labelled maps: baselines, tables and figures.
//!
//! [`run_eval`] loads every labelled set of a folder ([`discover_sets`], [`load_set`]) at a
//! working resolution, with its preference settings ([`SetPreferences`]: the set's
//! `preferences.json`), builds the fixed and the random orderings ([`PreferenceSetting`],
//! [`random_settings`]) and their ground-truth costs with spacer-prefs' context-level inverse,
//! simulates the operator's clicks ([`simulate_operator`]), runs the methods ([`MethodSet`]:
//! SPACER, ordering-only SPACER, nearest patch, nearest colour, the segmentation baseline, the
//! oracle), and measures Q1 (MAE after the paper's min/max normalisation, `spacer_model::normalize_min_max`,
//! [`mae_by_class`]), Q2 (40-heading lattice A* of spacer-plan, Hausdorff distance and regrets) and the
//! Q3 ablations. It writes `results.json`, `runtimes.json`, `RESULTS.md` and the figures. See
//! `docs/EVAL.md`.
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

pub use baselines::nearest_colour_costmap;
pub use clicks::{
    simulate_operator, to_preference_context, ClassSites, Click, ClickConfig, ClickSites,
    ClickedPair, ContextLength, SimulatedContext,
};
pub use dataset::{
    discover_sets, group_of, load_set, resize_labels_nearest, resolve_eval_dir,
    to_working_resolution, working_size, EvalImage, EvalSet, LoadConfig,
};
pub use error::{Error, Result};
pub use figures::{
    cost_color, costmap_image, draw_disc, draw_endpoints, draw_path, draw_text, save_png_atomic,
    text_width, Grid,
};
pub use legend::{ClassInfo, Legend, IGNORE_LABEL};
pub use methods::{encode_for_methods, MethodId, MethodOutput, MethodSet, Query};
pub use metrics::{gt_costmap, mae_by_class, MaeResult};
pub use planning::{
    evaluate_method, plan_ground_truth, planning_grid, sample_endpoints, DeploymentMetrics,
    PlanSetup, TimedPath,
};
pub use preferences::{
    Environment, Orderings, SetPreferences, PREFERENCES_FILE, PREFERENCES_VERSION,
};
pub use prefs_bridge::{infer_terrain_costs, strength_from_gap};
pub use question::Question;
pub use raster::{downsample_mean, fill_nearest, oracle_costmap};
pub use records::{
    ClassShare, EvalResults, MethodRuntime, Q1Record, Q2Record, Q3CheckpointRecord,
    Q3ContextRecord, RandomOrdering, Runtimes, SetSummary, RESULTS_VERSION,
};
pub use report::{q1_summary_lines, render_markdown, spacer_losses, RunSettings};
pub use run::{default_out_dir, run_eval, EvalConfig, EvalOutcome};
pub use segmentation::{SegConfig, SegmentationBaseline};
pub use selection::{SelectionConfig, SelectionData, SelectionMethod, SelectionScore, SetScore};
pub use settings::{
    present_classes, random_settings, ClassCosts, Ordering, PreferenceSetting,
    FIGURE_SWEEP_STRENGTHS, Q1_STRENGTHS, Q2_SWEEP_STRENGTHS, RANDOM_MIN_SHARE, RANDOM_SETTING,
    RANDOM_STRENGTHS, SWEEP_BASE_STRENGTH,
};
