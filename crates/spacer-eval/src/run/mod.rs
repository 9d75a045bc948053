//! The evaluation run: loads the sets and the methods, runs Q1, Q2 and Q3, and writes
//! `results.json`, `runtimes.json`, `RESULTS.md` and the figures. One module per question
//! (`q1`, `q2`, `q3`, `runtimes`), the figures (`plots`) and the files (`outputs`); what they
//! share (seeds, prepared images, timings, one query of the methods) is in `shared`, the
//! models in `models` and the settings in `config`.

mod config;
mod models;
mod outputs;
mod plots;
mod q1;
mod q2;
mod q3;
mod runtimes;
mod shared;

use std::path::PathBuf;
use std::time::Instant;

pub use config::{default_out_dir, EvalConfig};
use spacer_model::AnchorNet;

use crate::error::Result;
use crate::methods::{MethodId, MethodSet};
use crate::question::Question;
use crate::records::{EvalResults, Runtimes, RESULTS_VERSION};
use models::load_models;
use outputs::write_outputs;
use plots::write_figures;
use q1::run_q1;
use q2::run_q2;
use q3::{checkpoint_ablations, run_q3_context};
use runtimes::{run_runtimes_alone, runtimes_of};
use shared::{load_sets, Inputs, Timer};

/// What a run produced.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The raw numbers.
    pub results: EvalResults,
    /// The timings.
    pub runtimes: Runtimes,
    /// The files written.
    pub files: Vec<PathBuf>,
}

/// Runs the whole evaluation and writes its outputs into `cfg.out_dir`.
pub fn run_eval(cfg: &EvalConfig) -> Result<EvalOutcome> {
    let t_run = Instant::now();
    let asks = |q: Question| cfg.questions.contains(&q);
    let requested: Vec<MethodId> = cfg
        .methods
        .clone()
        .unwrap_or_else(|| MethodId::ALL.to_vec());
    let models = load_models(cfg, &requested)?;
    let methods = MethodSet {
        vae: &models.vae,
        spacer: models.spacer.as_ref(),
        anchor: models.anchor.as_ref(),
        seg: models.seg.as_ref(),
        bt: models.bt,
        refine: cfg.refine,
    };
    let anchor_planning = models.anchor.as_ref().map(AnchorNet::for_planning);
    let planning = MethodSet {
        anchor: anchor_planning.as_ref(),
        ..methods
    };
    let available: Vec<MethodId> = methods
        .available()
        .into_iter()
        .filter(|m| requested.contains(m))
        .collect();
    let mut timer = Timer::default();
    let sets = load_sets(cfg, &models.vae, &mut timer)?;
    let inputs = Inputs {
        cfg,
        methods: &methods,
        planning: &planning,
        available: &available,
        sets: &sets,
        bt: models.bt,
    };

    let (q1, summaries) = run_q1(&inputs, &mut timer)?;
    let (q2, cases) = run_q2(&inputs, &mut timer)?;
    let q3_context = run_q3_context(&inputs, &mut timer)?;
    // Q3: loss and head checkpoints (when SPACER is asked for).
    let (q3_checkpoints, missing_ablations) =
        if asks(Question::Q3) && requested.contains(&MethodId::SpacerPaper) {
            checkpoint_ablations(cfg, &models.weights, &models.vae, &models.bt, &sets)?
        } else {
            (Vec::new(), Vec::new())
        };
    if asks(Question::Runtimes) && timer.method.is_empty() {
        run_runtimes_alone(&inputs, &mut timer)?;
    }
    let figure_files = write_figures(&inputs, &cases)?;

    let mut results = EvalResults {
        version: RESULTS_VERSION,
        seed: cfg.seed,
        quick: cfg.quick,
        questions: cfg.questions.clone(),
        random_orderings: cfg.random_orderings,
        beta: models.bt.beta,
        checkpoint: models.checkpoint_name.clone(),
        anchor: models.anchor.as_ref().and_then(|_| {
            cfg.anchor
                .as_ref()
                .and_then(|p| p.file_name())
                .map(|n| n.to_string_lossy().to_string())
        }),
        max_side: cfg.max_side,
        plan_max_side: cfg.plan.max_side,
        missing: models.missing.clone(),
        missing_ablations,
        sets: summaries,
        q1,
        q2,
        q3_context,
        q3_checkpoints,
        seg_baseline: models.seg.as_ref().map(|s| {
            let (l, a) = s.training_summary();
            (l, a, s.kinds().to_vec())
        }),
        figures: Vec::new(),
    };
    results.figures = figure_files
        .iter()
        .filter_map(|f| f.strip_prefix(&cfg.out_dir).ok())
        .map(|p| p.display().to_string())
        .collect();
    let runtimes = runtimes_of(&timer, models.seg_training_s, t_run);
    let files = write_outputs(cfg, &results, &runtimes, figure_files)?;
    Ok(EvalOutcome {
        results,
        runtimes,
        files,
    })
}
