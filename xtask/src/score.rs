//! `cargo xtask score`: score a checkpoint of the paper's network on held-out synthetic scenes
//! (pair-ordering accuracy, Spearman, MAE after the paper's normalisation), with the references
//! the frozen decoder and the oracles set, and optionally the context refinement and test-time
//! views.

use std::path::PathBuf;

use anyhow::Context;
use spacer_model::EvalMetrics;
use spacer_train::CheckpointEval;

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Checkpoint folder (e.g. data/checkpoints/spacer-default).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Held-out dataset folder (written by `cargo xtask synth` from the test textures).
    #[arg(long)]
    val: PathBuf,
    /// Scenes of `--val` to score.
    #[arg(long, default_value_t = 500)]
    eval_scenes: usize,
    /// Also score the mean costmap of this many test-time views (2, 4 or 8 flips and rotations,
    /// `spacer_model::View`), read from the images; 1 skips it.
    #[arg(long, default_value_t = 1)]
    views: usize,
    /// `--refine`: also score the costmaps after the context refinement
    /// (`spacer_model::refine_costmap`), with the preset and settings of the other flags.
    #[command(flatten)]
    refine: spacer_cli::RefineFlags,
    /// Latent cache folder (default: `<checkpoint>/../eval-cache`).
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
    let cache = args.cache.clone().unwrap_or_else(|| {
        args.checkpoint
            .parent()
            .map(|p| p.join("eval-cache"))
            .unwrap_or_else(|| PathBuf::from("eval-cache"))
    });
    let started = std::time::Instant::now();
    let refine = args.refine.config();
    let ev = spacer_train::evaluate_checkpoint(
        &args.checkpoint,
        &args.val,
        args.eval_scenes,
        &cache,
        &vae,
        refine.as_ref(),
    )
    .with_context(|| format!("evaluating {}", args.checkpoint.display()))?;
    println!(
        "eval {} on {} ({} scenes, {} pairs, {:.1} s), after min/max normalisation:",
        args.checkpoint.display(),
        args.val.display(),
        ev.metrics.scenes,
        ev.metrics.pairs,
        started.elapsed().as_secs_f64()
    );
    print_metrics(&ev.metrics);
    print_references(&ev, refine.as_ref());
    println!("{}", serde_json::to_string(&ev)?);
    if args.views > 1 {
        score_views(&args, &weights)?;
    }
    Ok(())
}

/// The checkpoint's own figures.
fn print_metrics(m: &EvalMetrics) {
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
    println!(
        "  the targets (accuracy >= {TARGET_ACCURACY}, Spearman >= {TARGET_SPEARMAN}, MAE <= \
         {TARGET_MAE}): the network: {}",
        verdict(m.pair_accuracy, m.spearman, m.mae)
    );
}

/// The decoder's floor, the oracles, nearest patch and the refinement.
fn print_references(ev: &CheckpointEval, refine: Option<&spacer_model::RefineConfig>) {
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
    if let (Some(r), Some(cfg)) = (&ev.refined, refine) {
        println!(
            "  after the context refinement ({cfg:?}): accuracy {:.4}, Spearman {:.4}, \
             MAE {:.4}, raw Spearman {:.4}, region means normalised {:.4}",
            r.pair_accuracy, r.spearman, r.mae, r.spearman_raw, r.mae_region_normalised
        );
        println!(
            "  the targets after the context refinement: {}",
            verdict(r.pair_accuracy, r.spearman, r.mae)
        );
    }
}

/// The mean costmap of the first `--views` test-time views, read from the images.
fn score_views(args: &Args, weights: &spacer_nn::VaeWeights) -> anyhow::Result<()> {
    let views = spacer_model::View::first(args.views)?;
    let spacer = spacer_model::Spacer::load(&args.checkpoint, weights)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let dataset = spacer_synth::Dataset::open(&args.val)
        .with_context(|| format!("opening {}", args.val.display()))?;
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
    Ok(())
}

/// The shipped checkpoint's targets on the 500 held-out scenes.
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
