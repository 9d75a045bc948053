//! `cargo xtask synth`: generate a synthetic training set, or check one (`--check DIR`).

use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use spacer_synth::{
    check_dataset, procedural_bank, write_dataset, SynthConfig, TextureBank, WriteOptions,
};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Dataset folder to write (created; a rerun resumes an interrupted run).
    #[arg(long, required_unless_present = "check")]
    out: Option<PathBuf>,
    /// Number of scenes.
    #[arg(long, default_value_t = 1000)]
    count: usize,
    /// Scene side in pixels (overrides the config's `size_px`).
    #[arg(long)]
    size: Option<u32>,
    /// Folder of terrain photos named KIND_NN.jpg (e.g. $SPACER_TEXTURES/train); without it the
    /// built-in procedural bank is used.
    #[arg(long)]
    textures: Option<PathBuf>,
    /// Dataset seed: the same seed and arguments give the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A JSON synthesis config (fields of `SynthConfig`; missing fields take their defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Samples on the contact sheet (0: none).
    #[arg(long, default_value_t = 8)]
    contact_sheet: usize,
    /// Check an existing dataset instead of writing one.
    #[arg(long, conflicts_with_all = ["out", "textures", "config"])]
    check: Option<PathBuf>,
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    if let Some(dir) = &args.check {
        let report = check_dataset(dir)
            .with_context(|| format!("dataset {} fails the check", dir.display()))?;
        println!("{}", serde_json::to_string_pretty(&report)?);
        println!(
            "check passed: {} samples, {} pairs; masks partition every image, every strength matches the Bradley-Terry model of C_T (max error {:.2e}), every patch lies inside its region",
            report.samples, report.pairs, report.max_strength_error
        );
        return Ok(());
    }
    let Some(out) = args.out.clone() else {
        anyhow::bail!("give --out DIR (or --check DIR)");
    };
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read config {}", path.display()))?;
            serde_json::from_str::<SynthConfig>(&text).with_context(|| {
                format!("config {} is not a valid synthesis config", path.display())
            })?
        }
        None => SynthConfig::default(),
    };
    if let Some(size) = args.size {
        cfg.size_px = size;
    }
    cfg.validate()?;
    let (bank, source) = match &args.textures {
        Some(dir) => (
            TextureBank::from_dir(dir, cfg.texture_side())
                .with_context(|| format!("cannot load the texture bank {}", dir.display()))?,
            dir.display().to_string(),
        ),
        None => (
            procedural_bank(cfg.texture_side(), args.seed)?,
            "procedural".to_owned(),
        ),
    };
    tracing::info!(
        textures = bank.textures().len(),
        kinds = bank.kinds().len(),
        source = %source,
        "texture bank loaded"
    );
    let bar = ProgressBar::new(args.count as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} scenes, {per_sec}, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let opts = WriteOptions {
        out: out.clone(),
        count: args.count,
        seed: args.seed,
        texture_source: source,
        contact_sheet_samples: args.contact_sheet,
    };
    let start = std::time::Instant::now();
    let report = write_dataset(&bank, &cfg, &opts, &|| bar.inc(1))
        .with_context(|| format!("cannot write the dataset {}", out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} scenes ({} already there) to {} in {secs:.1} s ({:.0} scenes/s including PNG encoding)",
        report.written,
        report.skipped,
        out.display(),
        report.written as f64 / secs.max(1e-9)
    );
    if let Some(sheet) = report.contact_sheet {
        println!("contact sheet: {}", sheet.display());
    }
    Ok(())
}
