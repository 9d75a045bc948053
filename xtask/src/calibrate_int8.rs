//! `cargo xtask calibrate-int8 --textures DIR`: measure the input range of each of the taef2
//! encoder's convolutions on the training texture photos, for its int8 forward, and write the
//! table `TinyAutoencoder::load` builds in (`crates/spacer-nn/src/taef2_int8_ranges.json`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use image::RgbImage;
use spacer_nn::{sha256_file, Int8Ranges, TaesdVariant, TinyAutoencoder, VaeWeights};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Folder of texture photos (PNG or JPEG) to measure on: the training textures, never a
    /// validation or evaluation set.
    #[arg(long)]
    textures: PathBuf,
    /// Side of the two views taken of each photo: a centre crop at its own resolution (sharp
    /// detail) and the whole photo scaled to this longest side (its layout).
    #[arg(long, default_value_t = 512)]
    side: u32,
    /// Factor each measured range is widened by.
    #[arg(long, default_value_t = 1.0)]
    margin: f32,
    /// Directory holding the taef2 weights (else the usual search: `cargo xtask fetch-weights`).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// Where to write the table.
    #[arg(long, default_value = "crates/spacer-nn/src/taef2_int8_ranges.json")]
    out: PathBuf,
}

pub(crate) fn run(args: Args) -> Result<()> {
    if !(args.margin.is_finite() && args.margin >= 1.0) {
        bail!(
            "--margin must be a finite factor of at least 1, got {}",
            args.margin
        );
    }
    if args.side < 64 {
        bail!("--side must be at least 64 pixels, got {}", args.side);
    }
    spacer_nn::init_threads(None).context("thread pool")?;
    let weights =
        VaeWeights::resolve(args.vae.as_deref()).context("resolving the taef2 weights")?;
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &candle_core::Device::Cpu)?;
    let photos = photo_paths(&args.textures)?;
    let mut tensors = Vec::with_capacity(2 * photos.len());
    for path in &photos {
        let img = image::open(path)
            .with_context(|| format!("reading the texture photo {}", path.display()))?
            .to_rgb8();
        for view in views(&img, args.side) {
            tensors.push(spacer_model::image_to_tensor(
                &view,
                &candle_core::Device::Cpu,
            )?);
        }
    }
    tracing::info!(photos = photos.len(), views = tensors.len(), "measuring");
    let measured = vae.encoder_input_ranges(&tensors)?;
    let ranges = measured
        .iter()
        .map(|&(lo, hi)| (lo * args.margin, hi * args.margin))
        .collect();
    let table = Int8Ranges {
        version: 1,
        encoder_sha256: sha256_file(weights.encoder())?,
        measured_on: format!(
            "{} views of the {} photos in {} (each a {} px centre crop at its own resolution \
             and the whole photo at {} px), f32 encoder",
            tensors.len(),
            photos.len(),
            args.textures.file_name().map_or_else(
                || args.textures.display().to_string(),
                |n| n.to_string_lossy().into()
            ),
            args.side,
            args.side
        ),
        margin: args.margin,
        ranges,
    };
    let mut json = serde_json::to_string_pretty(&table)?;
    json.push('\n');
    spacer_io::write_atomic(&args.out, json.as_bytes())?;
    println!(
        "{} convolutions' input ranges from {} views -> {}",
        table.ranges.len(),
        tensors.len(),
        args.out.display()
    );
    Ok(())
}

/// The PNG and JPEG files of `dir`, sorted.
fn photo_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir)
        .with_context(|| format!("listing the texture folder {}", dir.display()))?;
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    out.sort();
    if out.is_empty() {
        bail!(
            "{} holds no PNG or JPEG photos; pass the training textures folder",
            dir.display()
        );
    }
    Ok(out)
}

/// The two views of `img`: its centre crop of `side` (or less, when it is smaller) at its own
/// resolution, and the whole of it scaled to a longest side of `side`; both cut to multiples of
/// 8 pixels.
fn views(img: &RgbImage, side: u32) -> Vec<RgbImage> {
    let whole8 = |v: u32| (v / 8 * 8).max(8);
    let (w, h) = img.dimensions();
    let (cw, ch) = (whole8(w.min(side)), whole8(h.min(side)));
    let crop =
        image::imageops::crop_imm(img, (w - cw.min(w)) / 2, (h - ch.min(h)) / 2, cw, ch).to_image();
    let s = side as f64 / w.max(h) as f64;
    let (sw, sh) = (
        whole8((w as f64 * s).round() as u32),
        whole8((h as f64 * s).round() as u32),
    );
    let scaled = image::imageops::resize(img, sw, sh, image::imageops::FilterType::Triangle);
    vec![crop, scaled]
}
