//! `cargo xtask train`: train the paper's SPACER network on a synthetic set (`cargo xtask score`
//! scores a checkpoint).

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
