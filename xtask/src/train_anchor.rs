//! `cargo xtask train-anchor`: train SPACER's context-anchored metric on synthetic scenes,
//! choosing the checkpoint on real labelled validation images (`../shared/val`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use spacer_eval::{SelectionConfig, SelectionData, SelectionScore};
use spacer_model::AnchorNet;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::BradleyTerry;
use spacer_train::AnchorTrainConfig;

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Output folder: train_config.json, log.jsonl, best/ and last/ (resumes from last/).
    #[arg(long, default_value = "data/runs/anchor")]
    out: PathBuf,
    /// Training config (JSON, `spacer_train::AnchorTrainConfig`); the flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Folder of training texture photos (default: $SPACER_TEXTURES/train, then
    /// ../shared/textures/train).
    #[arg(long)]
    textures: Option<PathBuf>,
    /// Folder of real labelled validation sets (default: ../shared/val).
    #[arg(long)]
    val_dir: Option<PathBuf>,
    /// Folder with the taef2 weights (else `SPACER_VAE_DIR`, the cache, a download).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// Synthetic scenes drawn.
    #[arg(long)]
    scenes: Option<usize>,
    /// Optimiser steps (0: only score the initial metric).
    #[arg(long)]
    steps: Option<u64>,
    /// Validate every this many steps.
    #[arg(long)]
    val_every: Option<u64>,
    /// Learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Seed of the scenes and batches.
    #[arg(long)]
    seed: Option<u64>,
    /// Initial metric scales of the latent, colour and spread blocks, e.g. `7,10,5`.
    #[arg(long, value_delimiter = ',')]
    init_scales: Option<Vec<f32>>,
    /// Half-width of the final costmap smoothing box.
    #[arg(long)]
    smooth: Option<u32>,
    /// Half-width of the colour box.
    #[arg(long)]
    colour_radius: Option<u32>,
    /// Half-width of the spread box.
    #[arg(long)]
    spread_radius: Option<u32>,
    /// Extra scales the image is encoded at (each one more latent block), e.g. `0.5`.
    #[arg(long, value_delimiter = ',')]
    extra_scales: Option<Vec<f32>>,
    /// Add the chromaticity block, at this initial scale.
    #[arg(long)]
    chroma: Option<f32>,
    /// Weight of the expected-cost error in the loss.
    #[arg(long)]
    cost_weight: Option<f64>,
    /// Weigh the loss's distances by per-patch kernel widths of this power, as inference does
    /// with `spread_power` (0: none).
    #[arg(long)]
    loss_spread_power: Option<f32>,
    /// Start a fresh run from this anchored checkpoint's metric (e.g.
    /// data/checkpoints/spacer-anchored) instead of the diagonal one.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Also score the kept network on the first `--synth-scenes` scenes of this synthetic
    /// folder (held-out scenes from the test textures): pair accuracy, Spearman, MAE.
    #[arg(long)]
    synth_val: Option<PathBuf>,
    /// Scenes of `--synth-val` scored at the end of the run.
    #[arg(long, default_value_t = 500)]
    synth_scenes: usize,
    /// Scenes of `--synth-val` scored at every validation, logged beside the real figures
    /// (0: only at the end).
    #[arg(long, default_value_t = 100)]
    synth_every: usize,
    /// Only score this anchored checkpoint (on `--val-dir` and `--synth-val`); trains nothing.
    #[arg(long)]
    score_only: Option<PathBuf>,
    /// With `--score-only`: the precision of the frozen encoder while scoring, as `spacer
    /// --precision` takes it (without it: f32, or bf16 with `SPACER_FROZEN_BF16=1`, as in
    /// training).
    #[arg(long, value_enum, requires = "score_only")]
    precision: Option<spacer_cli::PrecisionChoice>,
    /// What the checkpoint is chosen by: `mean` (the mean MAE over the sets, which chose the
    /// shipped checkpoint) or `worst-ratio` (the largest ratio to nearest patch over the sets and
    /// both kinds of ordering).
    #[arg(long, default_value = "mean")]
    select_by: SelectBy,
    /// Write the best checkpoint to this folder as well (e.g. data/checkpoints/spacer-anchored).
    #[arg(long)]
    ship: Option<PathBuf>,
}

/// The validation objective a checkpoint is chosen by.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum SelectBy {
    /// The largest ratio to nearest patch over the sets and both kinds of ordering.
    WorstRatio,
    /// The mean over the sets of the mean of the own-ordering and random-ordering MAE.
    Mean,
}

fn shared_or(flag: Option<PathBuf>, env: &str, sub: &str, tail: &str) -> PathBuf {
    flag.or_else(|| std::env::var_os(env).map(|p| PathBuf::from(p).join(tail)))
        .unwrap_or_else(|| crate::project_root().join("../shared").join(sub).join(tail))
}

fn config_of(args: &Args) -> anyhow::Result<AnchorTrainConfig> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => AnchorTrainConfig::default(),
    };
    if let Some(v) = args.scenes {
        cfg.scenes = v;
    }
    if let Some(v) = args.steps {
        cfg.steps = v;
    }
    if let Some(v) = args.loss_spread_power {
        cfg.loss_spread_power = v;
    }
    if let Some(v) = args.val_every {
        cfg.val_every = v;
    }
    if let Some(v) = args.lr {
        cfg.lr = v;
    }
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = &args.init_scales {
        let [a, b, c] = v[..] else {
            anyhow::bail!("--init-scales takes three numbers (latent, colour, spread), got {v:?}");
        };
        cfg.anchor.init_scales = [a, b, c];
    }
    if let Some(v) = args.smooth {
        cfg.anchor.smooth_radius_px = v;
    }
    if let Some(v) = args.colour_radius {
        cfg.anchor.features.colour_radius_px = v;
    }
    if let Some(v) = args.spread_radius {
        cfg.anchor.features.spread_radius_px = v;
    }
    if let Some(v) = &args.extra_scales {
        cfg.anchor.features.extra_latent_scales = v.clone();
    }
    if let Some(v) = args.chroma {
        cfg.anchor.features.chroma = true;
        cfg.anchor.init_chroma_scale = v;
    }
    if let Some(v) = args.cost_weight {
        cfg.cost_weight = v;
    }
    if let Some(v) = &args.init_from {
        cfg.init_from = Some(v.clone());
    }
    cfg.validate().context("the training config")?;
    Ok(cfg)
}

/// Scores a network on the selection cases.
fn score(
    data: &SelectionData,
    vae: &TinyAutoencoder,
    net: &AnchorNet,
    bt: &BradleyTerry,
) -> anyhow::Result<SelectionScore> {
    Ok(data.score(&|image, latents, context| {
        net.costmap_from_latents(vae, image, latents, context, bt)
            .map(|c| c.into_costs())
    })?)
}

/// Nearest patch's score on the selection cases, the reference of the ratios.
pub(crate) fn nearest_patch_score(
    data: &SelectionData,
    vae: &TinyAutoencoder,
    bt: &BradleyTerry,
) -> anyhow::Result<SelectionScore> {
    Ok(data.score(&|image, latents, context| {
        spacer_model::nearest_patch_costmap_from_latents(
            vae,
            latents,
            image.dimensions(),
            context,
            bt,
        )
        .map(|c| c.into_costs())
    })?)
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    let root = crate::project_root();
    let cfg = config_of(&args)?;
    let abs = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            root.join(p)
        }
    };
    let out = abs(&args.out);
    let textures = shared_or(
        args.textures.clone(),
        "SPACER_TEXTURES",
        "textures",
        "train",
    );
    let val_dir = args
        .val_dir
        .clone()
        .unwrap_or_else(|| root.join("../shared/val"));
    let weights = spacer_nn::VaeWeights::resolve(args.vae.as_deref())
        .context("resolving the taef2 autoencoder weights")?;
    let vae = spacer_model::load_taef2(&weights).context("loading the taef2 autoencoder")?;
    let bt = BradleyTerry::default();
    if let Some(precision) = args.precision {
        let p = spacer_cli::PrecisionFlag { precision }.apply();
        tracing::info!(?p, "frozen layers' precision");
    }

    let started = std::time::Instant::now();
    let selection = SelectionData::load(&val_dir, &vae, &SelectionConfig::default())
        .with_context(|| format!("loading the validation sets in {}", val_dir.display()))?;
    let reference = nearest_patch_score(&selection, &vae, &bt)?;
    println!(
        "validation: {} cases in {} ({:.0} s); nearest patch objective {:.4}",
        selection.cases(),
        val_dir.display(),
        started.elapsed().as_secs_f64(),
        reference.objective()
    );
    print!("{}", reference.table(None));

    if let Some(dir) = &args.score_only {
        let net = AnchorNet::load(&abs(dir))?;
        let s = score(&selection, &vae, &net, &bt)?;
        println!(
            "{}: objective {:.4} ({:.3}x nearest patch), worst ratio {:.3}",
            dir.display(),
            s.objective(),
            s.objective() / reference.objective(),
            s.worst_ratio(&reference)
        );
        print!("{}", s.table(Some(&reference)));
        return synth_report(&args, &net, &vae);
    }
    let samples = training_samples(&cfg, &textures, &vae)?;
    let mut validate = |net: &AnchorNet| -> spacer_train::Result<spacer_train::Validation> {
        validation(&args, &selection, &reference, &vae, net, &bt)
    };
    let report = fit(&cfg, &samples, &out, &mut validate)?;
    let best = score(&selection, &vae, &report.best, &bt)?;
    println!(
        "best: step {}, objective {:.4} ({:.3}x nearest patch), worst ratio {:.3}",
        report.best_step,
        best.objective(),
        best.objective() / reference.objective(),
        best.worst_ratio(&reference)
    );
    print!("{}", best.table(Some(&reference)));
    if let Some(ship) = &args.ship {
        report.best.save(&abs(ship))?;
        println!("shipped to {}", abs(ship).display());
    }
    synth_report(&args, &report.best, &vae)
}

/// The training scenes of `cfg`, reduced to samples (none for a zero-step run).
fn training_samples(
    cfg: &AnchorTrainConfig,
    textures: &Path,
    vae: &TinyAutoencoder,
) -> anyhow::Result<Vec<spacer_model::AnchorSample>> {
    if cfg.steps == 0 {
        return Ok(Vec::new());
    }
    let bank = spacer_synth::TextureBank::from_dir(textures, cfg.synth.texture_side())
        .with_context(|| format!("loading the training textures in {}", textures.display()))?;
    let started = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new(cfg.scenes as u64);
    let samples = spacer_train::build_anchor_samples(vae, &bank, cfg, |_| bar.inc(1))
        .context("building the training scenes")?;
    bar.finish_and_clear();
    println!(
        "training scenes: {} usable of {} ({:.0} s)",
        samples.len(),
        cfg.scenes,
        started.elapsed().as_secs_f64()
    );
    Ok(samples)
}

/// One validation of a network: the score it is chosen by (`--select-by`) and the figures
/// logged beside it (the real sets' MAE, worst ratio and pair accuracy; the held-out synthetic
/// scenes' figures with `--synth-val`).
fn validation(
    args: &Args,
    selection: &SelectionData,
    reference: &SelectionScore,
    vae: &TinyAutoencoder,
    net: &AnchorNet,
    bt: &BradleyTerry,
) -> spacer_train::Result<spacer_train::Validation> {
    let s = score(selection, vae, net, bt)
        .map_err(|e| spacer_train::Error::Input(format!("validation: {e:#}")))?;
    let mut metrics = selection_metrics(&s, reference);
    if let (Some(dir), n) = (&args.synth_val, args.synth_every) {
        if n > 0 {
            let m = spacer_train::evaluate_anchor(net, vae, dir, n)?;
            metrics.insert("synth_pair_accuracy".to_string(), m.pair_accuracy);
            metrics.insert("synth_spearman".to_string(), m.spearman);
            metrics.insert("synth_mae".to_string(), m.mae);
        }
    }
    let score = match args.select_by {
        SelectBy::WorstRatio => s.worst_ratio(reference),
        SelectBy::Mean => s.objective(),
    };
    Ok(spacer_train::Validation { score, metrics })
}

/// Trains (or, for zero steps, scores the initial metric) and returns the report.
fn fit(
    cfg: &AnchorTrainConfig,
    samples: &[spacer_model::AnchorSample],
    out: &Path,
    validate: &mut dyn FnMut(&AnchorNet) -> spacer_train::Result<spacer_train::Validation>,
) -> anyhow::Result<spacer_train::AnchorTrainReport> {
    if cfg.steps == 0 {
        let net = AnchorNet::init(cfg.anchor.clone())?;
        let v = validate(&net)?.score;
        std::fs::create_dir_all(out)?;
        net.save(&out.join(spacer_train::ANCHOR_BEST_DIR))?;
        return Ok(spacer_train::AnchorTrainReport {
            best: net,
            best_val: Some(v),
            best_step: 0,
            log: Vec::new(),
        });
    }
    let started = std::time::Instant::now();
    let r = spacer_train::train_anchor(samples, cfg, out, validate)
        .context("training the anchored metric")?;
    println!(
        "training: {} steps in {:.0} s",
        cfg.steps,
        started.elapsed().as_secs_f64()
    );
    Ok(r)
}

/// The `--synth-val` figures of a network, printed.
fn synth_report(args: &Args, net: &AnchorNet, vae: &TinyAutoencoder) -> anyhow::Result<()> {
    let Some(dir) = &args.synth_val else {
        return Ok(());
    };
    let started = std::time::Instant::now();
    let m = spacer_train::evaluate_anchor(net, vae, dir, args.synth_scenes)
        .with_context(|| format!("scoring on the synthetic scenes in {}", dir.display()))?;
    println!(
        "synthetic ({} scenes of {}, {:.0} s): pair accuracy {:.3}, Spearman {:.3}, MAE {:.4}, \
         raw Spearman {:.3}",
        m.scenes,
        dir.display(),
        started.elapsed().as_secs_f64(),
        m.pair_accuracy,
        m.spearman,
        m.mae,
        m.spearman_raw
    );
    Ok(())
}

/// The figures a real validation logs: the objective (`val_mae`), the worst ratio to
/// `reference`, the pair accuracy and each set's own- and random-ordering MAE.
pub(crate) fn selection_metrics(
    s: &SelectionScore,
    reference: &SelectionScore,
) -> std::collections::BTreeMap<String, f64> {
    let mut metrics = std::collections::BTreeMap::new();
    metrics.insert("val_mae".to_string(), s.objective());
    metrics.insert("val_worst_ratio".to_string(), s.worst_ratio(reference));
    metrics.insert("val_pair_accuracy".to_string(), s.pair_accuracy());
    for set in &s.sets {
        metrics.insert(format!("val_{}_own", set.name), set.fixed_mae);
        metrics.insert(format!("val_{}_random", set.name), set.random_mae);
    }
    metrics
}
