//! Frozen-encoder latents of a synthetic dataset (scene images and context patches), computed once and cached on disk in safetensors, keyed by the dataset's checksum.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use sha2::{Digest, Sha256};
use spacer_prefs::PreferenceContext;
use spacer_synth::Dataset;

use spacer_model::{encode_images, patch_image, save_safetensors_atomic};
use spacer_nn::TinyAutoencoder;

use crate::loss::LossPair;
use crate::{Error, Result};

/// Version of the cache layout; part of the key.
const CACHE_VERSION: u32 = 1;
/// Images encoded per encoder call.
const IMAGE_CHUNK: usize = 8;
/// Patches encoded per encoder call.
const PATCH_CHUNK: usize = 64;

/// One cached pair: indices of its two patches in [`LatentSet::patch_latents`] and the supervision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CachedPair {
    /// Index of the preferred patch's latents.
    pub preferred_patch: usize,
    /// Index of the other patch's latents.
    pub other_patch: usize,
    /// Labels and strength for the loss.
    pub target: LossPair,
}

/// Supervision of one scene.
#[derive(Debug, Clone)]
pub struct SceneRecord {
    /// Dataset index.
    pub index: usize,
    /// `(width, height)` in pixels.
    pub size: (u32, u32),
    /// Target costmap, row-major.
    pub costmap: Vec<f32>,
    /// Label map, row-major.
    pub labels: Vec<u32>,
    /// The context's pairs.
    pub pairs: Vec<CachedPair>,
    /// The context itself, with its patches (for what needs their places in the image, such as
    /// the context refinement).
    pub context: PreferenceContext,
}

impl SceneRecord {
    /// `(preferred label, other label, strength)` of each pair, as
    /// [`spacer_model::MetricAccumulator::add_scene`] takes them.
    pub fn metric_pairs(&self) -> Vec<(u32, u32, f32)> {
        self.pairs
            .iter()
            .map(|p| {
                (
                    p.target.preferred_label,
                    p.target.other_label,
                    p.target.strength,
                )
            })
            .collect()
    }
}

/// Latents and supervision of a set of scenes, all in memory.
#[derive(Debug, Clone)]
pub struct LatentSet {
    /// `(n_scenes, h, w, c)` image latents.
    pub image_latents: Tensor,
    /// `(n_patches, p, p, c)` patch latents.
    pub patch_latents: Tensor,
    /// One record per scene, in the order of `image_latents`.
    pub scenes: Vec<SceneRecord>,
    /// Bradley-Terry scale of the dataset.
    pub beta: f32,
    /// `(n_scenes, h, w, c)` encoder latents of the target costmaps drawn as grey images, for
    /// the auxiliary latent term (`None` until [`attach_target_latents`] fills them).
    pub target_latents: Option<Tensor>,
    /// The cache key of the dataset ([`dataset_key`]).
    pub key: String,
}

/// The cache key of a dataset: sha256 of its manifest, the scene limit, the patch side and the
/// cache layout version.
pub fn dataset_key(dataset: &Dataset, max_scenes: usize, patch_px: u32) -> Result<String> {
    let manifest = dataset.dir().join("manifest.json");
    let bytes = std::fs::read(&manifest).map_err(|e| Error::io("read", &manifest, e))?;
    let mut h = Sha256::new();
    h.update(&bytes);
    h.update(format!("|v{CACHE_VERSION}|n{max_scenes}|p{patch_px}").as_bytes());
    let digest = h.finalize();
    Ok(digest.iter().take(12).map(|b| format!("{b:02x}")).collect())
}

/// The supervision of one sample; its pairs' patches are numbered from `first_patch`.
pub(crate) fn scene_record(
    index: usize,
    sample: &spacer_synth::Sample,
    first_patch: usize,
) -> SceneRecord {
    let pairs = sample
        .context
        .pairs
        .iter()
        .enumerate()
        .map(|(j, p)| CachedPair {
            preferred_patch: first_patch + 2 * j,
            other_patch: first_patch + 2 * j + 1,
            target: LossPair {
                preferred_label: p.preferred_terrain.unwrap_or(u32::MAX),
                other_label: p.other_terrain.unwrap_or(u32::MAX),
                strength: p.strength,
            },
        })
        .collect();
    SceneRecord {
        index,
        size: sample.size,
        costmap: sample.costmap.clone(),
        labels: sample.labels.iter().map(|&l| u32::from(l)).collect(),
        pairs,
        context: sample.context.clone(),
    }
}

fn check_context(index: usize, ctx: &PreferenceContext) -> Result<()> {
    for (j, p) in ctx.pairs.iter().enumerate() {
        if p.preferred_terrain.is_none() || p.other_terrain.is_none() {
            return Err(Error::UnusableDataset(format!(
                "sample {index} pair {j} has no terrain ids; training needs them for the loss"
            )));
        }
    }
    Ok(())
}

/// Loads the latents of the first `max_scenes` scenes of `dataset` from `cache_dir`, or computes
/// and caches them (atomically) when they are not there.
pub fn load_or_build(
    dataset: &Dataset,
    max_scenes: Option<usize>,
    patch_px: u32,
    vae: &TinyAutoencoder,
    cache_dir: &Path,
    device: &Device,
) -> Result<LatentSet> {
    let n = max_scenes.map_or(dataset.len(), |m| m.min(dataset.len()));
    if n == 0 {
        return Err(Error::UnusableDataset(format!(
            "dataset {} has no samples",
            dataset.dir().display()
        )));
    }
    let key = dataset_key(dataset, n, patch_px)?;
    let path = cache_dir.join(format!("latents-{key}.safetensors"));
    let beta = dataset.manifest().config.beta;

    // The supervision is read back from the dataset every time (cheap); latents are cached.
    let mut samples = Vec::with_capacity(n);
    for i in 0..n {
        let s = dataset.get(i)?;
        check_context(i, &s.context)?;
        samples.push(s);
    }
    let mut scenes = Vec::with_capacity(n);
    let mut next_patch = 0;
    for (i, s) in samples.iter().enumerate() {
        scenes.push(scene_record(i, s, next_patch));
        next_patch += 2 * s.context.pairs.len();
    }
    let n_patches = next_patch;

    if path.is_file() {
        let t = candle_core::safetensors::load(&path, device)?;
        if let (Some(img), Some(pat)) = (t.get("image_latents"), t.get("patch_latents")) {
            if img.dim(0)? == n && pat.dim(0)? == n_patches {
                tracing::info!(path = %path.display(), "latent cache hit");
                return Ok(LatentSet {
                    image_latents: img.to_dtype(DType::F32)?,
                    patch_latents: pat.to_dtype(DType::F32)?,
                    scenes,
                    beta,
                    target_latents: None,
                    key,
                });
            }
        }
        tracing::warn!(path = %path.display(), "latent cache does not fit the dataset; rebuilding");
    }

    tracing::info!(
        scenes = n,
        patches = n_patches,
        "encoding dataset latents once"
    );
    let bar = indicatif::ProgressBar::new((n + n_patches) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "encode {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}]",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut image_parts = Vec::new();
    for chunk in samples.chunks(IMAGE_CHUNK) {
        let imgs: Vec<RgbImage> = chunk.iter().map(|s| s.image.clone()).collect();
        image_parts.push(encode_images(vae, &imgs, IMAGE_CHUNK, device)?);
        bar.inc(chunk.len() as u64);
    }
    let image_latents = Tensor::cat(&image_parts, 0)?;
    let mut patches = Vec::with_capacity(n_patches);
    for s in &samples {
        for p in &s.context.pairs {
            patches.push(patch_image(&p.preferred, &s.image, patch_px)?);
            patches.push(patch_image(&p.other, &s.image, patch_px)?);
        }
    }
    let mut patch_parts = Vec::new();
    for chunk in patches.chunks(PATCH_CHUNK) {
        patch_parts.push(encode_images(vae, chunk, PATCH_CHUNK, device)?);
        bar.inc(chunk.len() as u64);
    }
    let patch_latents = Tensor::cat(&patch_parts, 0)?;
    bar.finish_and_clear();

    std::fs::create_dir_all(cache_dir).map_err(|e| Error::io("create", cache_dir, e))?;
    let mut map = HashMap::new();
    map.insert("image_latents".to_string(), image_latents.clone());
    map.insert("patch_latents".to_string(), patch_latents.clone());
    save_safetensors_atomic(&map, &path)?;
    Ok(LatentSet {
        image_latents,
        patch_latents,
        scenes,
        beta,
        target_latents: None,
        key,
    })
}

/// A costmap (row-major, costs in [0, 1]) as the grey RGB image whose mean of channels it is.
pub fn costmap_as_grey(costmap: &[f32], (width, height): (u32, u32)) -> RgbImage {
    let raw = costmap
        .iter()
        .flat_map(|&c| {
            let v = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
            [v, v, v]
        })
        .collect();
    RgbImage::from_raw(width, height, raw).unwrap_or_else(|| RgbImage::new(width, height))
}

/// The frozen encoder's latents of each scene's target costmap drawn as a grey image
/// ([`costmap_as_grey`]): `(scenes.len(), h / 8, w / 8, c)`.
pub(crate) fn encode_target_costmaps(
    scenes: &[SceneRecord],
    vae: &TinyAutoencoder,
    device: &Device,
) -> Result<Tensor> {
    let mut parts = Vec::new();
    for chunk in scenes.chunks(IMAGE_CHUNK) {
        let imgs: Vec<RgbImage> = chunk
            .iter()
            .map(|r| costmap_as_grey(&r.costmap, r.size))
            .collect();
        parts.push(encode_images(vae, &imgs, IMAGE_CHUNK, device)?);
    }
    Ok(Tensor::cat(&parts, 0)?)
}

/// Fills `set.target_latents`: the frozen encoder's latents of every scene's target costmap drawn
/// as a grey image. With `cache_dir`, they are read from (or written atomically to)
/// `target-latents-<key>.safetensors` there.
pub fn attach_target_latents(
    set: &mut LatentSet,
    vae: &TinyAutoencoder,
    cache_dir: Option<&Path>,
) -> Result<()> {
    let device = set.image_latents.device().clone();
    let n = set.scenes.len();
    let path = cache_dir.map(|d| d.join(format!("target-latents-{}.safetensors", set.key)));
    if let Some(path) = path.as_ref().filter(|p| p.is_file()) {
        let t = candle_core::safetensors::load(path, &device)?;
        if let Some(z) = t.get("target_latents") {
            if z.dims() == set.image_latents.dims() {
                tracing::info!(path = %path.display(), "target latent cache hit");
                set.target_latents = Some(z.to_dtype(DType::F32)?);
                return Ok(());
            }
        }
        tracing::warn!(path = %path.display(), "target latent cache does not fit; rebuilding");
    }
    tracing::info!(scenes = n, "encoding the target costmaps once");
    let z = encode_target_costmaps(&set.scenes, vae, &device)?;
    if z.dims() != set.image_latents.dims() {
        return Err(Error::UnusableDataset(format!(
            "target latents {:?} do not match the image latents {:?}: scenes differ in size",
            z.dims(),
            set.image_latents.dims()
        )));
    }
    if let (Some(path), Some(dir)) = (path.as_ref(), cache_dir) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io("create", dir, e))?;
        let mut map = HashMap::new();
        map.insert("target_latents".to_string(), z.clone());
        save_safetensors_atomic(&map, path)?;
    }
    set.target_latents = Some(z);
    Ok(())
}
