//! `cargo xtask train`: train SPACER on a synthetic set, or evaluate a checkpoint (`--eval-only`).

use std::path::PathBuf;

use anyhow::Context;

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Training dataset folder (written by `cargo xtask synth`).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Held-out validation dataset folder (made from the test textures).
    #[arg(long)]
    val: Option<PathBuf>,
    /// Training config (JSON, `spacer_model::TrainConfig`); defaults apply to missing fields.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder: checkpoints, log.jsonl, loss_curve.png, final/.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the newest checkpoint in `--out`.
    #[arg(long)]
    resume: bool,
    /// Stop after this many steps in total (as if interrupted; `--resume` continues).
    #[arg(long)]
    stop_at: Option<u64>,
    /// Only evaluate `--checkpoint` on `--val` (pair-ordering accuracy, Spearman, MAE).
    #[arg(long)]
    eval_only: bool,
    /// Checkpoint folder for `--eval-only`.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Scenes of `--val` to evaluate with `--eval-only`.
    #[arg(long, default_value_t = 500)]
    eval_scenes: usize,
    /// With `--eval-only`: also score the mean costmap of this many test-time views (2, 4 or 8
    /// flips and rotations, `spacer_model::View`), read from the images; 1 skips it.
    #[arg(long, default_value_t = 1)]
    views: usize,
    /// With `--eval-only`: also score the costmaps after the context refinement
    /// (`spacer_model::refine_costmap`).
    #[arg(long)]
    refine: bool,
    #[command(flatten)]
    refine_settings: crate::refine_args::RefineArgs,
    /// Latent cache folder (default: `<out>/cache`, or `<checkpoint>/../cache` for `--eval-only`).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Folder with the taef2 weights (else `SPACER_VAE_DIR`, the repository's copy, the cache, a download).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// Worker threads (default: rayon's choice, `RAYON_NUM_THREADS`).
    #[arg(long)]
    threads: Option<usize>,
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    spacer_nn::init_threads(args.threads).context("setting up the worker threads")?;
    let weights = spacer_nn::VaeWeights::resolve(args.vae.as_deref())
        .context("resolving the taef2 autoencoder weights")?;
    let vae = spacer_model::load_taef2(&weights).context("loading the taef2 autoencoder")?;

    if args.eval_only {
        let checkpoint = args
            .checkpoint
            .context("--eval-only needs --checkpoint DIR")?;
        let val = args
            .val
            .context("--eval-only needs --val DIR (held-out scenes)")?;
        let cache = args.cache.unwrap_or_else(|| {
            checkpoint
                .parent()
                .map(|p| p.join("eval-cache"))
                .unwrap_or_else(|| PathBuf::from("eval-cache"))
        });
        let started = std::time::Instant::now();
        let refine = args.refine.then(|| args.refine_settings.config());
        let ev = spacer_train::evaluate_checkpoint(
            &checkpoint,
            &val,
            args.eval_scenes,
            &cache,
            &vae,
            refine.as_ref(),
        )
        .with_context(|| format!("evaluating {}", checkpoint.display()))?;
        let m = ev.metrics;
        println!(
            "eval {} on {} ({} scenes, {} pairs, {:.1} s), after min/max normalisation:",
            checkpoint.display(),
            val.display(),
            m.scenes,
            m.pairs,
            started.elapsed().as_secs_f64()
        );
        println!("  pair-ordering accuracy   {:.4}", m.pair_accuracy);
        println!("  Spearman(strength, gap)  {:.4}", m.spearman);
        println!("  costmap MAE              {:.4}", m.mae);
        println!(
            "  MAE with region means    {:.4}  (diagnostic: region levels only)",
            m.mae_region_means
        );
        println!(
            "  MAE, region means normalised {:.4}  (diagnostic: stray pixels removed)",
            m.mae_region_normalised
        );
        println!("  MAE of a flat costmap    {:.4}  (reference)", m.mae_flat);
        println!(
            "  Spearman of raw gaps     {:.4}  (diagnostic: before normalisation)",
            m.spearman_raw
        );
        if let Some(f) = &ev.decoder_floor {
            println!(
                "  the frozen decoder's floor (true costmap encoded and decoded): \
                 accuracy {:.4}, Spearman {:.4}, MAE {:.4}",
                f.pair_accuracy, f.spearman, f.mae
            );
        }
        for (name, o) in [
            (
                "the context-only oracle (levels the context implies)",
                &ev.context_oracle,
            ),
            (
                "the same oracle through the frozen decoder",
                &ev.context_oracle_decoded,
            ),
            ("the nearest-patch baseline (no network)", &ev.nearest_patch),
        ] {
            if let Some(o) = o {
                println!(
                    "  {name}: accuracy {:.4}, Spearman {:.4}, MAE {:.4}",
                    o.pair_accuracy, o.spearman, o.mae
                );
            }
        }
        if let (Some(r), Some(cfg)) = (&ev.refined, &refine) {
            println!(
                "  after the context refinement ({cfg:?}): accuracy {:.4}, Spearman {:.4}, \
                 MAE {:.4}, raw Spearman {:.4}, region means normalised {:.4}",
                r.pair_accuracy, r.spearman, r.mae, r.spearman_raw, r.mae_region_normalised
            );
        }
        println!(
            "  the targets (accuracy >= {TARGET_ACCURACY}, Spearman >= {TARGET_SPEARMAN}, MAE <= \
             {TARGET_MAE}): the network: {}",
            verdict(m.pair_accuracy, m.spearman, m.mae)
        );
        if let Some(r) = &ev.refined {
            println!(
                "  the targets after the context refinement: {}",
                verdict(r.pair_accuracy, r.spearman, r.mae)
            );
        }
        println!("{}", serde_json::to_string(&ev)?);
        if args.views > 1 {
            let views = spacer_model::View::first(args.views)?;
            let spacer = spacer_model::Spacer::load(&checkpoint, &weights)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            let dataset = spacer_synth::Dataset::open(&val)
                .with_context(|| format!("opening {}", val.display()))?;
            let started = std::time::Instant::now();
            let m = spacer_train::evaluate_views(&spacer, &dataset, args.eval_scenes, views)
                .context("evaluating the test-time views")?;
            println!(
                "mean of {} test-time views ({:.1} s): accuracy {:.4}, Spearman {:.4}, MAE {:.4}, \
                 region means normalised {:.4}",
                views.len(),
                started.elapsed().as_secs_f64(),
                m.pair_accuracy,
                m.spearman,
                m.mae,
                m.mae_region_normalised
            );
            println!(
                "{}",
                serde_json::json!({ "views": views.len(), "metrics": m })
            );
        }
        return Ok(());
    }

    let data = args.data.context("training needs --data DIR")?;
    let out = args.out.context("training needs --out DIR")?;
    let config = match &args.config {
        Some(p) => spacer_model::TrainConfig::load(p)
            .with_context(|| format!("reading the training config {}", p.display()))?,
        None => spacer_model::TrainConfig::default(),
    };
    let job = spacer_train::TrainJob {
        data,
        val: args.val,
        config,
        out,
        cache: args.cache,
        resume: args.resume,
        stop_at: args.stop_at,
        progress: true,
    };
    let report = spacer_train::train_on_datasets(&job, &vae).context("training")?;
    println!(
        "trained {} steps, {} parameters, lambda {:.4}, {:.2} s/step",
        report.steps, report.n_params, report.lambda, report.secs_per_step
    );
    if let Some(dir) = report.final_checkpoint {
        println!("final checkpoint: {}", dir.display());
    }
    Ok(())
}

/// The shipped checkpoint's targets on the 500 held-out scenes (issue 5).
const TARGET_ACCURACY: f64 = 0.90;
const TARGET_SPEARMAN: f64 = 0.80;
const TARGET_MAE: f64 = 0.12;

/// Which of the three targets a set of figures meets, in words.
fn verdict(accuracy: f64, spearman: f64, mae: f64) -> String {
    let word = |met: bool| if met { "met" } else { "missed" };
    format!(
        "accuracy {}, Spearman {}, MAE {}",
        word(accuracy >= TARGET_ACCURACY),
        word(spearman >= TARGET_SPEARMAN),
        word(mae <= TARGET_MAE)
    )
}

#[cfg(test)]
mod tests {
    use super::verdict;

    #[test]
    fn the_verdict_names_each_target() {
        assert_eq!(
            verdict(0.952, 0.775, 0.157),
            "accuracy met, Spearman missed, MAE missed"
        );
        assert_eq!(
            verdict(0.90, 0.80, 0.12),
            "accuracy met, Spearman met, MAE met"
        );
        assert_eq!(
            verdict(0.89, 0.81, 0.1201),
            "accuracy missed, Spearman met, MAE missed"
        );
    }
}
