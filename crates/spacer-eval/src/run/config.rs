//! The run's settings: the full run's, the quick run's, and where each writes by default.

use std::path::{Path, PathBuf};

use crate::clicks::ClickConfig;
use crate::dataset::resolve_eval_dir;
use crate::methods::MethodId;
use crate::planning::PlanSetup;
use crate::question::Question;
use crate::segmentation::SegConfig;
use crate::settings::Q2_SWEEP_STRENGTHS;

/// Where a run writes when no output directory is given: the committed `docs/results` only for
/// the full run (every question and method on the default sets, not `--quick`);
/// `target/eval-quick` for a quick run; `target/eval-partial` for any other run (some questions
/// or methods, or one's own sets), so that no smoke or selection run overwrites tracked files.
pub fn default_out_dir(workspace_root: &Path, cfg: &EvalConfig) -> PathBuf {
    if cfg.quick {
        return workspace_root.join("target/eval-quick");
    }
    let same_dir = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    let full = cfg.questions == Question::ALL
        && cfg.methods.is_none()
        && same_dir(&cfg.eval_dir, &resolve_eval_dir(None, workspace_root));
    if full {
        workspace_root.join("docs/results")
    } else {
        workspace_root.join("target/eval-partial")
    }
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Directory holding the evaluation sets.
    pub eval_dir: PathBuf,
    /// The paper network's checkpoint directory (`None` or absent: its rows are reported
    /// missing).
    pub checkpoint: Option<PathBuf>,
    /// The context-anchored checkpoint directory (`None` or absent: SPACER's rows are reported
    /// missing).
    pub anchor: Option<PathBuf>,
    /// Directory searched for the Q3 loss/head ablation checkpoints (every subdirectory with a
    /// `config.json`).
    pub checkpoints_root: Option<PathBuf>,
    /// Frozen autoencoder weights (flag; then `SPACER_VAE_DIR`, cache, download).
    pub vae: Option<PathBuf>,
    /// The synthetic training set the segmentation baseline learns from.
    pub synth_data: PathBuf,
    /// Where the trained segmentation baseline is cached.
    pub cache_dir: PathBuf,
    /// Output directory ([`default_out_dir`] unless one is given).
    pub out_dir: PathBuf,
    /// The questions to answer (default: all).
    pub questions: Vec<Question>,
    /// The methods to run (`None`: every available one). The segmentation baseline is trained
    /// only when one of its variants is asked for.
    pub methods: Option<Vec<MethodId>>,
    /// Random orderings per image in Q1 (0: none).
    pub random_orderings: usize,
    /// Seed of every random choice.
    pub seed: u64,
    /// A handful of images, small resolution: a smoke test in under two minutes.
    pub quick: bool,
    /// Working resolution (longest side, pixels).
    pub max_side: u32,
    /// Images per set (`None`: all).
    pub images_per_set: Option<usize>,
    /// Images per set for the Q3 ablations.
    pub q3_images_per_set: usize,
    /// The simulated operator.
    pub click: ClickConfig,
    /// Q2 deployments.
    pub plan: PlanSetup,
    /// The Q2 strengths of the swept pair.
    pub q2_strengths: Vec<f32>,
    /// The segmentation baseline's training.
    pub seg: SegConfig,
    /// Settings of the "SPACER + context refinement" method.
    pub refine: spacer_model::RefineConfig,
    /// Command-line flags beyond `--seed`/`--quick` that reproduce this run (as the user typed
    /// them, e.g. `["--checkpoints-root", "data/runs/ablations"]`); printed in the report.
    pub extra_flags: Vec<String>,
}

impl EvalConfig {
    /// The full run's settings (see `docs/EVAL.md`).
    pub fn full(workspace_root: &Path, eval_dir: PathBuf, seed: u64) -> Self {
        EvalConfig {
            eval_dir,
            checkpoint: Some(workspace_root.join("data/checkpoints/spacer-default")),
            anchor: Some(workspace_root.join("data/checkpoints/spacer-anchored")),
            checkpoints_root: Some(workspace_root.join("data/checkpoints")),
            vae: None,
            synth_data: workspace_root.join("data/runs/synth-train"),
            cache_dir: workspace_root.join("target/spacer-eval-cache"),
            out_dir: workspace_root.join("docs/results"),
            questions: Question::ALL.to_vec(),
            methods: None,
            random_orderings: 2,
            seed,
            quick: false,
            max_side: 192,
            images_per_set: None,
            q3_images_per_set: 4,
            click: ClickConfig::default(),
            plan: PlanSetup::default(),
            q2_strengths: Q2_SWEEP_STRENGTHS.to_vec(),
            seg: SegConfig {
                seed,
                ..SegConfig::default()
            },
            refine: spacer_model::RefineConfig::default(),
            extra_flags: Vec::new(),
        }
    }

    /// The `--quick` settings: one image per environment of a set (one for a set without
    /// environments), 128 px, one deployment per image and two strengths; written under
    /// `target/eval-quick`.
    pub fn quick(workspace_root: &Path, eval_dir: PathBuf, seed: u64) -> Self {
        let mut cfg = Self::full(workspace_root, eval_dir, seed);
        cfg.quick = true;
        cfg.out_dir = default_out_dir(workspace_root, &cfg);
        cfg.max_side = 128;
        cfg.images_per_set = Some(4);
        cfg.q3_images_per_set = 1;
        cfg.plan.max_side = 64;
        cfg.plan.pairs_per_image = 1;
        cfg.q2_strengths = vec![Q2_SWEEP_STRENGTHS[0], Q2_SWEEP_STRENGTHS[2]];
        cfg.click.patch_px = 24;
        cfg.seg = SegConfig::quick(seed);
        cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_full_run_writes_the_committed_results_by_default() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let committed = root.join("docs/results");
        let sets = resolve_eval_dir(None, &root);
        // A quick run, as the integration test and `cargo xtask eval --quick` build it.
        let quick = EvalConfig::quick(&root, sets.clone(), 0);
        assert_eq!(quick.out_dir, root.join("target/eval-quick"));
        assert_eq!(default_out_dir(&root, &quick), quick.out_dir);
        assert!(!quick.out_dir.starts_with(&committed));
        // The full run writes docs/results; a selection or one's own sets do not.
        let full = EvalConfig::full(&root, sets.clone(), 0);
        assert_eq!(default_out_dir(&root, &full), committed);
        let mut q1_only = full.clone();
        q1_only.questions = vec![Question::Q1];
        let mut some_methods = full.clone();
        some_methods.methods = Some(vec![MethodId::NearestPatch]);
        let own = EvalConfig::full(&root, root.join("../shared/val"), 0);
        for cfg in [q1_only, some_methods, own] {
            let out = default_out_dir(&root, &cfg);
            assert_eq!(out, root.join("target/eval-partial"));
            assert!(!out.starts_with(&committed));
        }
    }
}
