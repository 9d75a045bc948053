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
    /// Time only the default pipeline, in this many rounds that each run every side once (one
    /// fresh process a side, in turn), and report each round's spread of seconds per
    /// megapixel (its slowest side over its fastest): a drift of the machine's speed then
    /// reaches every side of a round alike. 0: the full table.
    #[arg(long, default_value_t = 0)]
    spread_rounds: usize,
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
    let cpu0 = cpu_secs();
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
    let cpu1 = cpu_secs();
    println!(
        "{{\"secs\": {secs}, \"peak_mib\": {}, \"user_secs\": {}, \"sys_secs\": {}{extra}}}",
        peak_rss_mib(),
        cpu1.0 - cpu0.0,
        cpu1.1 - cpu0.1
    );
    Ok(())
}

/// CPU seconds this process has spent so far, over all its threads: in user mode and in the
/// kernel (fields 14 and 15 of `/proc/self/stat`, in Linux's fixed user-visible tick of 1/100
/// s); NaN where the file cannot be read.
fn cpu_secs() -> (f64, f64) {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The command name (field 2) is in parentheses and may hold spaces: count from after it.
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map_or(Vec::new(), |(_, rest)| rest.split_whitespace().collect());
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|f| f.parse::<f64>().ok())
            .map_or(f64::NAN, |t| t / 100.0)
    };
    // After the name, field 3 (the state) comes first: utime is field 14, stime field 15.
    (ticks(14 - 3), ticks(15 - 3))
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
    measure_n(workload, side, a, a.reps.max(1))
}

/// Runs `workload` at `side` in `n` fresh processes: the parsed JSON lines.
fn measure_n(
    workload: Workload,
    side: usize,
    a: &InferArgs,
    n: usize,
) -> Result<Vec<serde_json::Value>> {
    let exe = std::env::current_exe().context("the xtask binary")?;
    let mut out = Vec::new();
    for _ in 0..n {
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
        spacer_nn::FrozenPrecision::Int8 => "int8",
    }
}

/// The middle value (the mean of the two middle ones for an even count); NaN when empty.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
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
    if a.spread_rounds > 0 {
        return spread(&a);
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

/// `--spread-rounds`: the default pipeline's seconds per megapixel at every side, round by
/// round, with each round's spread and the spread of the per-side medians and minima. Each
/// cell also gives the seconds the process spent in the kernel, and a last row the CPU
/// seconds in user mode per megapixel (both threads' together): the work itself, which the
/// kernel's first touches of fresh memory do not reach.
fn spread(a: &InferArgs) -> Result<()> {
    if a.sides.len() < 2 {
        bail!("--spread-rounds compares sides: give at least two in --sides");
    }
    // A first process after a pause runs slow (the kernel zeroing fresh pages); it is run
    // once and dropped, so that it falls on no side.
    measure_n(Workload::Default, a.sides[0], a, 1)?;
    let mut header = String::from("| round |");
    let mut rule = String::from("|---|");
    for side in &a.sides {
        header.push_str(&format!(" {side}: s/MP (kernel s) |"));
        rule.push_str("---|");
    }
    let head = format!("{header} spread |\n{rule}---|\n");
    let mut md = format!(
        "`cargo xtask bench infer --spread-rounds {}` ({} threads, frozen autoencoder in {}; \
         the default pipeline, one fresh process per side and round, the sides in turn; \
         s/MP = wall-clock seconds per megapixel; kernel s = the process's CPU seconds in the \
         kernel; spread = slowest over fastest)\n\n{head}",
        a.spread_rounds,
        threads(),
        precision_name(a.precision.resolve()),
    );
    print!("{head}");
    let mpx = |side: usize| (side * side) as f64 / 1e6;
    let mut per_side: Vec<Vec<f64>> = vec![Vec::new(); a.sides.len()];
    let mut user_per_side: Vec<Vec<f64>> = vec![Vec::new(); a.sides.len()];
    let mut spreads = Vec::new();
    for round in 1..=a.spread_rounds {
        let mut row = format!("| {round} |");
        let mut this = Vec::new();
        for (i, &side) in a.sides.iter().enumerate() {
            let r = measure_n(Workload::Default, side, a, 1)?;
            let per_mp = field(&r, "secs") / mpx(side);
            per_side[i].push(per_mp);
            user_per_side[i].push(field(&r, "user_secs") / mpx(side));
            this.push(per_mp);
            row.push_str(&format!(" {per_mp:.2} ({:.1}) |", field(&r, "sys_secs")));
        }
        let s = max_over_min(&this);
        spreads.push(s);
        row.push_str(&format!(" {s:.2} |\n"));
        print!("{row}");
        md.push_str(&row);
    }
    let medians = |v: &[Vec<f64>]| -> Vec<f64> { v.iter().map(|x| median(x.clone())).collect() };
    let minima: Vec<f64> = per_side
        .iter()
        .map(|v| v.iter().copied().fold(f64::INFINITY, f64::min))
        .collect();
    for (name, v) in [
        ("median s/MP", medians(&per_side)),
        ("fastest s/MP", minima),
        ("median user-mode CPU s/MP", medians(&user_per_side)),
    ] {
        let mut row = format!("| {name} |");
        for x in &v {
            row.push_str(&format!(" {x:.2} |"));
        }
        row.push_str(&format!(" {:.2} |\n", max_over_min(&v)));
        print!("{row}");
        md.push_str(&row);
    }
    let worst = spreads.iter().copied().fold(0.0, f64::max);
    let summary = format!(
        "\nSpread per round: median {:.2}, worst {worst:.2}, over {} rounds.\n",
        median(spreads.clone()),
        spreads.len()
    );
    print!("{summary}");
    md.push_str(&summary);
    if let Some(out) = &a.out {
        spacer_io::write_atomic(out, md.as_bytes())?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

/// The largest value over the smallest.
fn max_over_min(v: &[f64]) -> f64 {
    let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    max / min
}
