//! `cargo xtask train`: train the paper's SPACER network on a synthetic set (`cargo xtask score`
//! scores a checkpoint).

use std::cell::RefCell;
use std::collections::hash_map::{Entry, HashMap};
use std::path::{Path, PathBuf};

use anyhow::Context;
use image::RgbImage;
use spacer_model::SpacerPrepared;

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Training dataset folder (written by `cargo xtask synth`).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Held-out validation dataset folder (made from the test textures).
    #[arg(long)]
    val: Option<PathBuf>,
    /// Folder of real labelled validation sets, on which every validation step's checkpoint is
    /// scored and the best kept in `<out>/best/` (default: ../shared/val where it exists).
    #[arg(long)]
    val_dir: Option<PathBuf>,
    /// Train without the real validation.
    #[arg(long, conflicts_with = "val_dir")]
    no_real_val: bool,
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
    /// Latent cache folder (default: `<out>/cache`).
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
    let real_val = real_val_dir(&args)?;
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
    let report = match &real_val {
        Some(dir) => {
            let started = std::time::Instant::now();
            let selection = spacer_eval::SelectionData::load(
                dir,
                &vae,
                &spacer_eval::SelectionConfig::default(),
            )
            .with_context(|| format!("loading the validation sets in {}", dir.display()))?;
            let bt = spacer_prefs::BradleyTerry::default();
            let reference = crate::train_anchor::nearest_patch_score(&selection, &vae, &bt)?;
            println!(
                "real validation: {} cases in {} ({:.0} s); nearest patch objective {:.4}",
                selection.cases(),
                dir.display(),
                started.elapsed().as_secs_f64(),
                reference.objective()
            );
            let mut select = |ck: &Path| -> spacer_train::Result<spacer_train::Validation> {
                real_validation(&selection, &reference, &weights, ck)
                    .map_err(|e| spacer_train::Error::Input(format!("real validation: {e:#}")))
            };
            spacer_train::train_on_datasets_selected(&job, &vae, Some(&mut select))
        }
        None => spacer_train::train_on_datasets(&job, &vae),
    }
    .context("training")?;
    println!(
        "trained {} steps, {} parameters, lambda {:.4}, {:.2} s/step",
        report.steps, report.n_params, report.lambda, report.secs_per_step
    );
    if let Some(dir) = report.final_checkpoint {
        println!("final checkpoint: {}", dir.display());
    }
    if let Some((step, score)) = report.best {
        println!(
            "best real validation: step {step}, objective {score:.4}, kept in {}",
            job.out.join(spacer_train::BEST_DIR).display()
        );
    }
    Ok(())
}

/// The real validation sets of a run: `--val-dir`, else ../shared/val where it exists (a
/// checkout without it trains without, with a warning), none with `--no-real-val`.
fn real_val_dir(args: &Args) -> anyhow::Result<Option<PathBuf>> {
    if args.no_real_val {
        return Ok(None);
    }
    if let Some(dir) = &args.val_dir {
        anyhow::ensure!(
            dir.is_dir(),
            "--val-dir {}: no such folder; pass a folder of labelled sets (see docs/EVAL.md) \
             or --no-real-val",
            dir.display()
        );
        return Ok(Some(dir.clone()));
    }
    let default = crate::project_root().join("../shared/val");
    if default.is_dir() {
        Ok(Some(default))
    } else {
        tracing::warn!(
            "no real validation sets at {}; training without (pass --val-dir DIR)",
            default.display()
        );
        Ok(None)
    }
}

/// The paper network's checkpoint in `dir` scored on the real validation cases: the
/// objective it is chosen by, and each set's figures.
fn real_validation(
    selection: &spacer_eval::SelectionData,
    reference: &spacer_eval::SelectionScore,
    weights: &spacer_nn::VaeWeights,
    dir: &Path,
) -> anyhow::Result<spacer_train::Validation> {
    let spacer = spacer_model::Spacer::load(dir, weights)
        .with_context(|| format!("loading the checkpoint {}", dir.display()))?;
    // Each image is encoded once for all its cases (its own orderings and the random ones):
    // a prepared image gives the bits of `Spacer::costmap`. The images live in `selection`,
    // so their addresses name them for the length of the scoring.
    let prepared = RefCell::new(HashMap::<*const RgbImage, SpacerPrepared>::new());
    let s = selection.score(&|image, _latents, context| {
        let mut prepared = prepared.borrow_mut();
        let entry = match prepared.entry(std::ptr::from_ref(image)) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(e) => e.insert(spacer.prepare(image)?),
        };
        spacer
            .costmap_prepared(image, entry, context)
            .map(|c| c.into_costs())
    })?;
    let metrics = crate::train_anchor::selection_metrics(&s, reference);
    println!(
        "real validation: objective {:.4} ({:.3}x nearest patch), pair accuracy {:.3}",
        s.objective(),
        s.objective() / reference.objective(),
        s.pair_accuracy()
    );
    Ok(spacer_train::Validation {
        score: s.objective(),
        metrics,
    })
}
