//! `cargo xtask bench infer`: whole-process inference times and peak memory per image side, for
//! the frozen encoder (whole and tiled), the default pipeline, a context change on an image
//! the default pipeline has prepared, and nearest patch, with the tiled encoder's deviation
//! from the whole-image one.
//!
//! Each measurement runs in a fresh child process (`--child`), so that its peak resident memory
//! (`VmHWM` of `/proc/self/status`) is its own and not the maximum of everything before it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use image::RgbImage;
use spacer_model::AnchorNet;
use spacer_nn::{EncodeTiles, TaesdVariant, TinyAutoencoder, VaeWeights};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};

/// The image every side is resized from: a CC0 Dubai tile committed as a fixture.
const SOURCE_IMAGE: &str = "data/fixtures/eval/aerial-dubai/images/Tile1_image_part_009.jpg";

/// Arguments of `bench infer`.
#[derive(clap::Args)]
pub(crate) struct InferArgs {
    /// Image sides in pixels (square images resized from a fixture tile).
    #[arg(long, value_delimiter = ',', default_values_t = [512usize, 1024, 2048, 4096])]
    sides: Vec<usize>,
    /// Runs per measurement (each in a fresh process); the table shows medians.
    #[arg(long, default_value_t = 1)]
    reps: usize,
    /// Largest side the whole-image (untiled) encoder runs at; above it that row is skipped.
    #[arg(long, default_value_t = 2048)]
    whole_max: usize,
    /// Directory with the taef2 weights (else SPACER_VAE_DIR, the repository's copy, ...).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// The anchored checkpoint of the default pipeline.
    #[arg(long, default_value = "data/checkpoints/spacer-anchored")]
    anchor: PathBuf,
    /// Write the table (markdown) here as well as printing it.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Precision of the frozen autoencoder (`auto`, the product's default, `f32` or `bf16`);
    /// every measurement runs at the precision it resolves to.
    #[command(flatten)]
    precision: spacer_cli::PrecisionFlag,
    /// Skip the PyTorch rows (scripts/bench_torch.sh, which installs torch into a temporary
    /// venv on first use).
    #[arg(long)]
    skip_torch: bool,
    /// Internal: run one measurement (`workload:side`) and print its JSON line.
    #[arg(long, hide = true)]
    child: Option<String>,
}

/// What a child measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Workload {
    /// `TinyAutoencoder::encode` on the whole image.
    EncoderWhole,
    /// `TinyAutoencoder::encode_tiled` with the default tiles.
    EncoderTiled,
    /// The default costmap (context-anchored, features at three scales).
    Default,
    /// What `spacer serve` makes after a change of strength, from the image's prepared work:
    /// the default costmap and the planner's (`AnchorNet::costmap_pair_prepared`; only that
    /// call is timed).
    ContextChange,
    /// The training-free nearest-patch costmap.
    NearestPatch,
    /// Latent and costmap deviation of tiled from whole-image encoding.
    Deviation,
}

impl Workload {
    const TIMED: [Self; 5] = [
        Self::EncoderWhole,
        Self::EncoderTiled,
        Self::Default,
        Self::ContextChange,
        Self::NearestPatch,
    ];

    fn name(self) -> &'static str {
        match self {
            Self::EncoderWhole => "encoder-whole",
            Self::EncoderTiled => "encoder-tiled",
            Self::Default => "default",
            Self::ContextChange => "context-change",
            Self::NearestPatch => "nearest-patch",
            Self::Deviation => "deviation",
        }
    }

    fn parse(s: &str) -> Result<Self> {
        Self::TIMED
            .into_iter()
            .chain([Self::Deviation])
            .find(|w| w.name() == s)
            .with_context(|| format!("unknown workload {s:?}"))
    }
}

/// The square test image of `side` pixels.
fn test_image(side: usize) -> Result<RgbImage> {
    let src = image::open(SOURCE_IMAGE)
        .with_context(|| format!("reading {SOURCE_IMAGE} (run from the repository root)"))?
        .to_rgb8();
    Ok(image::imageops::resize(
        &src,
        side as u32,
        side as u32,
        image::imageops::FilterType::Triangle,
    ))
}

/// Three pairs of 32-pixel patches at fixed fractions of the image.
fn test_context(side: usize) -> Result<PreferenceContext> {
    let at = |fx: f64, fy: f64| {
        let s = side as f64;
        Patch::rect((fx * s) as u32, (fy * s) as u32, 32, 32)
    };
    Ok(PreferenceContext::new(vec![
        ScaledPreference::new(at(0.1, 0.1), at(0.6, 0.6), 0.5),
        ScaledPreference::new(at(0.6, 0.6), at(0.1, 0.7), 0.3),
        ScaledPreference::new(at(0.7, 0.1), at(0.1, 0.7), 0.6),
    ])?)
}

/// The image as a padded `(1, h, w, 3)` tensor (sides are multiples of 8 here).
fn image_tensor(image: &RgbImage) -> Result<Tensor> {
    Ok(spacer_model::image_to_tensor(
        image,
        &candle_core::Device::Cpu,
    )?)
}

/// Peak resident memory of this process in MiB.
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Runs one measurement in this process and prints `{"secs", "peak_mib", ...}`.
fn child(spec: &str, a: &InferArgs) -> Result<()> {
    let (name, side) = spec
        .split_once(':')
        .context("--child takes workload:side")?;
    let (workload, side) = (Workload::parse(name)?, side.parse::<usize>()?);
    spacer_nn::init_threads(None).context("thread pool")?;
    a.precision.apply();
    let weights = VaeWeights::resolve(a.vae.as_deref())?;
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &candle_core::Device::Cpu)?;
    let image = test_image(side)?;
    let context = test_context(side)?;
    let bt = BradleyTerry::default();
    let t0 = Instant::now();
    let extra = match workload {
        Workload::EncoderWhole => {
            vae.encode(&image_tensor(&image)?)?;
            String::new()
        }
        Workload::EncoderTiled => {
            vae.encode_tiled(&image_tensor(&image)?, EncodeTiles::default())?;
            String::new()
        }
        Workload::Default => {
            AnchorNet::load(&a.anchor)?.costmap(&vae, &image, &context, &bt)?;
            String::new()
        }
        Workload::NearestPatch => {
            spacer_model::nearest_patch_costmap(&vae, &image, &context, &bt)?;
            String::new()
        }
        Workload::Deviation => deviation(&vae, &image, &context, &a.anchor)?,
        Workload::ContextChange => return context_change(&vae, &image, &context, &a.anchor),
    };
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{{\"secs\": {secs}, \"peak_mib\": {}{extra}}}",
        peak_rss_mib()
    );
    Ok(())
}

/// Prepares the image for the default costmap (untimed), then times the costmap and the
/// planner's costmap under the context with its first strength changed, as `spacer serve`
/// makes them, and checks both against the one-shot costmaps bit for bit, so that the row can
/// never be fast by being wrong. Prints `{"secs", "peak_mib",
/// "kept_mib"}`: the peak counts from the end of the preparation (the kernel's peak is reset
/// then), `kept_mib` is what the preparation keeps.
fn context_change(
    vae: &TinyAutoencoder,
    image: &RgbImage,
    context: &PreferenceContext,
    anchor: &Path,
) -> Result<()> {
    let net = AnchorNet::load(anchor)?;
    let bt = BradleyTerry::default();
    let prepared = net.prepare(vae, image)?;
    // From here on VmHWM is the peak of the context change, the prepared work included.
    std::fs::write("/proc/self/clear_refs", "5")
        .context("resetting the peak resident memory (/proc/self/clear_refs)")?;
    let mut changed = context.clone();
    if let Some(pair) = changed.pairs.first_mut() {
        pair.strength = 0.9;
    }
    let t0 = Instant::now();
    let (costmap, planning) = net.costmap_pair_prepared(vae, &prepared, &changed, &bt)?;
    let secs = t0.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let same_bits = |a: &spacer_model::Costmap, b: &spacer_model::Costmap| {
        a.costs().len() == b.costs().len()
            && a.costs()
                .iter()
                .zip(b.costs())
                .all(|(p, q)| p.to_bits() == q.to_bits())
    };
    if !same_bits(&costmap, &net.costmap(vae, image, &changed, &bt)?) {
        bail!("the costmap from the prepared image differs from the one-shot costmap");
    }
    let once = net.for_planning().costmap(vae, image, &changed, &bt)?;
    if !same_bits(&planning, &once) {
        bail!("the planner's costmap from the prepared image differs from the one-shot one");
    }
    println!(
        "{{\"secs\": {secs}, \"peak_mib\": {peak}, \"kept_mib\": {}}}",
        prepared.bytes() as f64 / (1024.0 * 1024.0)
    );
    Ok(())
}

/// How far tiled encoding moves the latents and the default costmap from whole-image encoding:
/// `, "latent_max": .., "latent_mean": .., "costmap_max": .., "costmap_mae": ..`.
fn deviation(
    vae: &TinyAutoencoder,
    image: &RgbImage,
    context: &PreferenceContext,
    anchor: &Path,
) -> Result<String> {
    let x = image_tensor(image)?;
    let whole = vae.encode(&x)?;
    let tiled = vae.encode_tiled(&x, EncodeTiles::default())?;
    let diff = (&whole - &tiled)?.abs()?;
    let latent_max = diff.max_all()?.to_scalar::<f32>()?;
    let latent_mean = diff.mean_all()?.to_scalar::<f32>()?;
    let net = AnchorNet::load(anchor)?;
    let bt = BradleyTerry::default();
    let a = net.costmap_from_latents(vae, image, &whole, context, &bt)?;
    let b = net.costmap_from_latents(vae, image, &tiled, context, &bt)?;
    let (mut max, mut sum) = (0f32, 0f64);
    for (p, q) in a.costs().iter().zip(b.costs()) {
        max = max.max((p - q).abs());
        sum += f64::from((p - q).abs());
    }
    Ok(format!(
        ", \"latent_max\": {latent_max}, \"latent_mean\": {latent_mean}, \"costmap_max\": {max}, \"costmap_mae\": {}",
        sum / a.costs().len().max(1) as f64
    ))
}

/// Runs `workload` at `side` in `reps` fresh processes: the parsed JSON lines.
fn measure(workload: Workload, side: usize, a: &InferArgs) -> Result<Vec<serde_json::Value>> {
    let exe = std::env::current_exe().context("the xtask binary")?;
    let mut out = Vec::new();
    for _ in 0..a.reps.max(1) {
        let mut cmd = Command::new(&exe);
        cmd.args(["bench", "infer", "--child"])
            .arg(format!("{}:{side}", workload.name()))
            .arg("--anchor")
            .arg(&a.anchor)
            .args(["--precision", precision_name(a.precision.resolve())]);
        if let Some(v) = &a.vae {
            cmd.arg("--vae").arg(v);
        }
        let o = cmd.output().context("running a measurement")?;
        if !o.status.success() {
            bail!(
                "{} at {side}: {}",
                workload.name(),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        let text = String::from_utf8_lossy(&o.stdout);
        let line = text.lines().last().context("no measurement printed")?;
        out.push(serde_json::from_str(line).context("measurement JSON")?);
    }
    Ok(out)
}

/// The folder of the taef2 weights, for PyTorch to load the same encoder.
fn torch_vae_dir(a: &InferArgs) -> Result<PathBuf> {
    let weights = VaeWeights::resolve(a.vae.as_deref())?;
    let dir = weights
        .encoder()
        .parent()
        .context("the encoder's weights have no directory")?;
    Ok(dir.to_path_buf())
}

/// PyTorch's taef2 encoder (weights from `vae_dir`) on the whole image at `side` in `dtype`
/// (`float32` or `bf16`), in `reps` fresh processes of scripts/bench_torch.sh: the parsed JSON
/// lines.
fn measure_torch(
    side: usize,
    dtype: &str,
    vae_dir: &Path,
    a: &InferArgs,
) -> Result<Vec<serde_json::Value>> {
    let script = crate::project_root().join("scripts").join("bench_torch.sh");
    let mut out = Vec::new();
    for _ in 0..a.reps.max(1) {
        let o = Command::new("bash")
            .arg(&script)
            .arg("--vae-dir")
            .arg(vae_dir)
            .args(["--threads", &threads().to_string()])
            .args(["--encoder-side", &side.to_string(), "--dtype", dtype])
            .output()
            .with_context(|| format!("cannot run {}", script.display()))?;
        if !o.status.success() {
            bail!(
                "{} failed ({}): {}",
                script.display(),
                o.status,
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
        }
        let text = String::from_utf8_lossy(&o.stdout);
        let line = text
            .lines()
            .last()
            .context("bench_torch.py printed nothing")?;
        out.push(serde_json::from_str(line).context("bench_torch.py JSON")?);
    }
    Ok(out)
}

/// The threads every measurement runs on: `RAYON_NUM_THREADS`, else the machine's.
fn threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The `--precision` value that selects `p` whatever the machine.
fn precision_name(p: spacer_nn::FrozenPrecision) -> &'static str {
    match p {
        spacer_nn::FrozenPrecision::F32 => "f32",
        spacer_nn::FrozenPrecision::Bf16 => "bf16",
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn field(runs: &[serde_json::Value], key: &str) -> f64 {
    median(runs.iter().filter_map(|r| r[key].as_f64()).collect())
}

/// The time and peak-memory cells of one workload at one side (or "-" when skipped).
fn cells(runs: &Option<Vec<serde_json::Value>>, side: usize) -> (String, String, String) {
    match runs {
        Some(r) => {
            let secs = field(r, "secs");
            let mpx = (side * side) as f64 / 1e6;
            (
                format!("{secs:.2}"),
                format!("{:.2}", secs / mpx),
                format!("{:.0}", field(r, "peak_mib")),
            )
        }
        None => ("-".into(), "-".into(), "-".into()),
    }
}

pub(crate) fn run(a: InferArgs) -> Result<()> {
    if let Some(spec) = &a.child {
        return child(spec, &a);
    }
    if a.sides.iter().any(|&s| s < 64 || s % 8 != 0) {
        bail!("--sides must be multiples of 8, at least 64");
    }
    let threads = threads();
    let precision = precision_name(a.precision.resolve());
    let mut md = format!(
        "`cargo xtask bench infer` ({threads} threads, frozen autoencoder in {precision}, \
         medians of {} fresh processes; seconds include loading the model; s/MP = seconds per megapixel; peak = peak resident \
         memory of the process in MiB)\n\n\
         | side | workload | seconds | s/MP | peak MiB |\n|---|---|---|---|---|\n",
        a.reps.max(1)
    );
    let mut kept = String::from("\n| side | kept MiB |\n|---|---|\n");
    let mut dev = String::from(
        "\n| side | latent max abs | latent mean abs | default costmap max abs | default costmap MAE |\n|---|---|---|---|---|\n",
    );
    // PyTorch f32 encoder seconds and the default pipeline's, per side, for the ratio lines.
    let (mut torch_f32, mut default_secs) = (Vec::new(), Vec::new());
    // Resolved once; `None` once PyTorch is skipped or has failed.
    let mut torch_vae = if a.skip_torch {
        None
    } else {
        match torch_vae_dir(&a) {
            Ok(d) => Some(d),
            Err(e) => {
                eprintln!("  no PyTorch rows: {e:#}");
                None
            }
        }
    };
    for &side in &a.sides {
        for w in Workload::TIMED {
            let runs = if w == Workload::EncoderWhole && side > a.whole_max {
                None
            } else {
                Some(measure(w, side, &a)?)
            };
            let (secs, per_mp, peak) = cells(&runs, side);
            let row = format!("| {side} | {} | {secs} | {per_mp} | {peak} |\n", w.name());
            print!("{row}");
            md.push_str(&row);
            if let (Workload::Default, Some(r)) = (w, &runs) {
                default_secs.push((side, field(r, "secs")));
            }
            if let (Workload::ContextChange, Some(r)) = (w, &runs) {
                kept.push_str(&format!("| {side} | {:.1} |\n", field(r, "kept_mib")));
            }
        }
        if let (Some(vae_dir), true) = (torch_vae.clone(), side <= a.whole_max) {
            for (dtype, name) in [
                ("float32", "pytorch-encoder-f32"),
                ("bf16", "pytorch-encoder-bf16"),
            ] {
                match measure_torch(side, dtype, &vae_dir, &a) {
                    Ok(r) => {
                        let (secs, per_mp, peak) = cells(&Some(r.clone()), side);
                        let row = format!("| {side} | {name} | {secs} | {per_mp} | {peak} |\n");
                        print!("{row}");
                        md.push_str(&row);
                        if dtype == "float32" {
                            torch_f32.push((side, field(&r, "secs")));
                        }
                    }
                    Err(e) => {
                        eprintln!("  no PyTorch rows: {e:#}");
                        torch_vae = None;
                        break;
                    }
                }
            }
        }
        if side <= a.whole_max && side > EncodeTiles::default().whole_cells * 8 {
            let r = measure(Workload::Deviation, side, &a)?;
            let row = format!(
                "| {side} | {:.4} | {:.5} | {:.4} | {:.5} |\n",
                field(&r, "latent_max"),
                field(&r, "latent_mean"),
                field(&r, "costmap_max"),
                field(&r, "costmap_mae")
            );
            print!("{row}");
            dev.push_str(&row);
        }
    }
    md.push_str(
        "\ncontext-change: seconds of the costmap and the planner's costmap (one pass, as \
         `spacer serve` makes them), after the image was prepared; peak from the end of the \
         preparation. What the preparation keeps per image:\n",
    );
    md.push_str(&kept);
    if !torch_f32.is_empty() {
        md.push_str(
            "\nPyTorch's f32 encoder alone (whole image, the same taef2 weights) against the \
             default pipeline, as seconds of PyTorch per second of the default:\n\n\
             | side | PyTorch f32 encoder s | default s | ratio |\n|---|---|---|---|\n",
        );
        for &(side, t) in &torch_f32 {
            if let Some(&(_, d)) = default_secs.iter().find(|(s, _)| *s == side) {
                md.push_str(&format!("| {side} | {t:.2} | {d:.2} | {:.2} |\n", t / d));
            }
        }
    }
    md.push_str("\nTiled against whole-image encoding (sides above one tile):\n");
    md.push_str(&dev);
    if let Some(out) = &a.out {
        spacer_io::write_atomic(out, md.as_bytes())?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
