//! The raw numbers of an evaluation run (`results.json`) and its timings (`runtimes.json`).

use serde::{Deserialize, Serialize};

use crate::methods::MethodId;
use crate::preferences::Environment;
use crate::question::Question;

/// Version of the `results.json` layout (2: random orderings, `questions`, the sets'
/// environments).
pub(crate) const RESULTS_VERSION: u32 = 2;

/// The random ordering behind a Q1 record of setting `R`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomOrdering {
    /// Which of the image's draws (0-based).
    pub draw: usize,
    /// The classes present in the image, cheapest first.
    pub classes: Vec<String>,
    /// The strength of each adjacent pair.
    pub strengths: Vec<f32>,
}

/// One Q1 measurement: one method on one image under one ordering.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Q1Record {
    /// Evaluation set.
    pub set: String,
    /// A fixed ordering of the set's `preferences.json` (`P1`, `P2`, `P3`), or `R` for a
    /// random ordering.
    pub setting: String,
    /// Image stem.
    pub image: String,
    /// Method.
    pub method: MethodId,
    /// Total MAE after min/max normalisation.
    pub total: f64,
    /// `(class_id, mae, pixels)`.
    pub per_class: Vec<(u8, f64, u64)>,
    /// Pairs in the operator's context.
    pub n_pairs: usize,
    /// The random ordering (setting `R` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random: Option<RandomOrdering>,
}

/// One Q2 measurement: one method in one deployment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Q2Record {
    /// The environment's name (`E1`), from the set's `preferences.json`.
    pub env: String,
    /// Image stem.
    pub image: String,
    /// The swept pair's strength.
    pub strength: f32,
    /// Index of the start/goal pair.
    pub pair: usize,
    /// Start cell of the planning grid.
    pub start: (usize, usize),
    /// Goal cell of the planning grid.
    pub goal: (usize, usize),
    /// Method.
    pub method: MethodId,
    /// Hausdorff distance in planning cells (`None` when the method found no path).
    pub hausdorff_cells: Option<f64>,
    /// `rho_star`.
    pub rho_star: Option<f64>,
    /// `rho_hat`.
    pub rho_hat: Option<f64>,
}

/// One context-length ablation measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Q3ContextRecord {
    /// Evaluation set.
    pub set: String,
    /// Image stem.
    pub image: String,
    /// Row label of the context length.
    pub length: String,
    /// Pairs actually given.
    pub n_pairs: usize,
    /// Method.
    pub method: MethodId,
    /// Total MAE (ordering P1).
    pub total: f64,
}

/// One checkpoint-ablation measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Q3CheckpointRecord {
    /// Checkpoint directory name.
    pub checkpoint: String,
    /// Loss of its training run (`both`, `l1_only`, `l2_only`).
    pub loss: String,
    /// Head (`decoder`, `light`).
    pub head: String,
    /// Evaluation set.
    pub set: String,
    /// Ordering.
    pub setting: String,
    /// Image stem.
    pub image: String,
    /// Total MAE.
    pub total: f64,
}

/// A class of a set with its share of the labelled pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassShare {
    /// Class id.
    pub id: u8,
    /// Class name.
    pub name: String,
    /// Fraction of the set's labelled pixels (at the working resolution).
    pub fraction: f64,
}

/// What was evaluated of one set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetSummary {
    /// Set name.
    pub name: String,
    /// Image stems evaluated.
    pub images: Vec<String>,
    /// Working resolution of each image.
    pub sizes: Vec<(u32, u32)>,
    /// Classes by pixel share, descending.
    pub classes: Vec<ClassShare>,
    /// The ground-truth class costs of each fixed Q1 ordering: `(ordering, [(class name,
    /// cost)])`.
    pub q1_costs: Vec<(String, Vec<(String, f32)>)>,
    /// The set's Q2 environments.
    pub environments: Vec<Environment>,
}

/// Every raw number of a run (deterministic for a seed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResults {
    /// The format version of `results.json`.
    pub version: u32,
    /// The seed.
    pub seed: u64,
    /// Whether this was a `--quick` run.
    pub quick: bool,
    /// The questions answered.
    pub questions: Vec<Question>,
    /// Random orderings per image in Q1.
    pub random_orderings: usize,
    /// Bradley-Terry scale used for contexts and ground truth.
    pub beta: f32,
    /// The paper network's checkpoint used (directory name), if any.
    pub checkpoint: Option<String>,
    /// The context-anchored checkpoint used (directory name), if any.
    #[serde(default)]
    pub anchor: Option<String>,
    /// Working resolution (longest side, pixels).
    pub max_side: u32,
    /// Planning grid (longest side, cells).
    pub plan_max_side: usize,
    /// Methods that could not run, with the reason.
    pub missing: Vec<(MethodId, String)>,
    /// Q3 ablations that could not run, with the reason.
    pub missing_ablations: Vec<String>,
    /// Per set.
    pub sets: Vec<SetSummary>,
    /// Q1.
    pub q1: Vec<Q1Record>,
    /// Q2.
    pub q2: Vec<Q2Record>,
    /// Q3, context length.
    pub q3_context: Vec<Q3ContextRecord>,
    /// Q3, loss and head checkpoints.
    pub q3_checkpoints: Vec<Q3CheckpointRecord>,
    /// Segmentation baseline: `(final training loss, training-cell accuracy, kinds)`.
    pub seg_baseline: Option<(f32, f32, Vec<String>)>,
    /// Figures written, relative to the output directory.
    pub figures: Vec<String>,
}

/// Mean wall time of one method per image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodRuntime {
    /// Method.
    pub method: MethodId,
    /// Mean seconds per image (for latent-based methods including one encoder pass).
    pub mean_s: f64,
    /// Queries timed.
    pub n: usize,
}

/// Timings of a run (not deterministic; kept out of `results.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Runtimes {
    /// Per method.
    pub methods: Vec<MethodRuntime>,
    /// Mean seconds of one frozen-encoder pass at the working resolution.
    pub encoder_mean_s: f64,
    /// Mean seconds of one 40-heading A* query on the planning grid.
    pub planner_mean_s: f64,
    /// A* queries timed.
    pub planner_n: usize,
    /// Seconds spent training the segmentation baseline (0 when loaded from the cache).
    pub seg_training_s: f64,
    /// Wall time of the whole run.
    pub total_s: f64,
    /// Threads candle and rayon used.
    pub threads: usize,
}
