//! The dataset on disk: a versioned manifest, per-sample PNGs and context JSON, a resumable
//! parallel writer and a validating reader.
//!
//! Layout of a dataset folder:
//! - `manifest.json`: [`Manifest`] (format, version, config, seed, count, textures with SHA-256).
//! - `config.json`: the [`SynthConfig`] alone, for a person to read or reuse with `--config`.
//! - `samples/NNNNNN_image.png` (RGB 8-bit), `NNNNNN_costmap.png` (grey 16-bit,
//!   `round(cost * 65535)`), `NNNNNN_labels.png` (grey 8-bit, label id per pixel),
//!   `NNNNNN_context.json` (spacer-prefs format, terrains = label ids) and `NNNNNN_meta.json`
//!   ([`SampleMeta`], written last: a sample is finished when its meta file exists).
//! - `contact_sheet.png`: the first samples for a person to look at.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use spacer_prefs::{Patch, PreferenceContext};

use crate::io::{
    decode_cost, encode_cost, read_image, write_atomic, write_gray16_png, write_gray8_png,
    write_rgb_png,
};
use crate::scene::{generate_scene, Scene, SynthConfig};
use crate::texture::TextureBank;
use crate::{Error, Result};

/// The `format` field of a manifest.
pub const DATASET_FORMAT: &str = "spacer-synth-dataset";
/// The manifest version this build writes and reads.
pub const DATASET_VERSION: u32 = 1;

/// A texture of the bank a dataset was made from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TextureRecord {
    /// Texture name (`grass_01`).
    pub name: String,
    /// Terrain kind (`grass`).
    pub kind: String,
    /// Source file path, `null` for procedural textures.
    pub file: Option<PathBuf>,
    /// Hex SHA-256 of the source file (of the pixels for procedural textures).
    pub sha256: String,
    /// Source width in pixels.
    pub width: u32,
    /// Source height in pixels.
    pub height: u32,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`DATASET_FORMAT`].
    pub format: String,
    /// Always [`DATASET_VERSION`].
    pub version: u32,
    /// The crate and version that wrote it.
    pub generator: String,
    /// The dataset seed.
    pub seed: u64,
    /// Number of samples.
    pub count: usize,
    /// Whether every sample has been written.
    pub complete: bool,
    /// The texture folder, or `procedural`.
    pub texture_source: String,
    /// The synthesis config.
    pub config: SynthConfig,
    /// The terrain kinds of the bank, sorted.
    pub kinds: Vec<String>,
    /// The bank's textures, sorted by name.
    pub textures: Vec<TextureRecord>,
}

/// `NNNNNN_meta.json`: what the scene was made of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleMeta {
    /// Sample index.
    pub index: usize,
    /// Number of regions.
    pub k: usize,
    /// Diamond-square roughness of its masks.
    pub roughness: f32,
    /// Cost of each region (label id order), from the config's cost set.
    pub costs_by_label: Vec<f32>,
    /// Terrain kind of each region.
    pub kinds_by_label: Vec<String>,
    /// Texture name of each region.
    pub textures_by_label: Vec<String>,
}

/// The file of one part of sample `index` inside a dataset folder.
pub fn sample_path(dir: &Path, index: usize, part: &str) -> PathBuf {
    dir.join("samples").join(format!("{index:06}_{part}"))
}

fn manifest_path(dir: &Path) -> PathBuf {
    dir.join("manifest.json")
}

fn to_json<T: Serialize>(value: &T, path: &Path) -> Result<Vec<u8>> {
    let mut text = serde_json::to_vec_pretty(value).map_err(|source| Error::Json {
        path: path.to_owned(),
        source,
    })?;
    text.push(b'\n');
    Ok(text)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        action: "cannot read",
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| Error::Json {
        path: path.to_owned(),
        source,
    })
}

/// Reads and checks `manifest.json` of a dataset folder.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = manifest_path(dir);
    if !path.is_file() {
        return Err(Error::Io {
            action: "no dataset manifest at",
            path,
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "run `cargo xtask synth --out DIR` to make a dataset",
            ),
        });
    }
    let value: serde_json::Value = read_json(&path)?;
    let format = value.get("format").and_then(|v| v.as_str()).unwrap_or("");
    let version = value.get("version").and_then(|v| v.as_u64());
    if format != DATASET_FORMAT || version != Some(u64::from(DATASET_VERSION)) {
        return Err(Error::UnsupportedManifest {
            path,
            found: format!("format {format:?}, version {version:?}"),
            supported: DATASET_VERSION,
        });
    }
    serde_json::from_value(value).map_err(|source| Error::Json { path, source })
}

/// How to write a dataset.
#[derive(Debug, Clone)]
pub struct WriteOptions {
    /// The dataset folder (created if missing).
    pub out: PathBuf,
    /// Number of samples.
    pub count: usize,
    /// Dataset seed.
    pub seed: u64,
    /// The texture folder, or `procedural`, recorded in the manifest.
    pub texture_source: String,
    /// Samples shown in `contact_sheet.png` (0: no sheet).
    pub contact_sheet_samples: usize,
}

/// What a write did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteReport {
    /// Samples generated in this run.
    pub written: usize,
    /// Samples already on disk from an earlier run, skipped.
    pub skipped: usize,
    /// The contact sheet, when one was made.
    pub contact_sheet: Option<PathBuf>,
}

fn texture_records(bank: &TextureBank) -> Vec<TextureRecord> {
    bank.textures()
        .iter()
        .map(|t| TextureRecord {
            name: t.name.clone(),
            kind: t.kind.clone(),
            file: t.file.clone(),
            sha256: t.sha256.clone(),
            width: t.source_size.0,
            height: t.source_size.1,
        })
        .collect()
}

/// Whether sample `index` is finished on disk (its meta file, written last, exists).
pub fn sample_finished(dir: &Path, index: usize) -> bool {
    sample_path(dir, index, "meta.json").is_file()
}

/// Writes one generated scene as sample `index` (meta file last).
pub fn write_sample(dir: &Path, index: usize, scene: &Scene, bank: &TextureBank) -> Result<()> {
    let (w, h) = (scene.labels.width(), scene.labels.height());
    for (pair, (pref, other)) in scene.patch_images.iter().enumerate() {
        let names = [
            crate::scene::patch_file_name(index as u64, pair, true),
            crate::scene::patch_file_name(index as u64, pair, false),
        ];
        write_rgb_png(&dir.join("samples").join(&names[0]), pref)?;
        write_rgb_png(&dir.join("samples").join(&names[1]), other)?;
    }
    write_rgb_png(&sample_path(dir, index, "image.png"), &scene.image)?;
    write_gray16_png(
        &sample_path(dir, index, "costmap.png"),
        w,
        h,
        scene.costmap.iter().map(|&c| encode_cost(c)).collect(),
    )?;
    write_gray8_png(
        &sample_path(dir, index, "labels.png"),
        w,
        h,
        scene.labels.labels().to_vec(),
    )?;
    let context_path = sample_path(dir, index, "context.json");
    let text = scene
        .context
        .to_json_string()
        .map_err(|source| Error::Context {
            path: context_path.clone(),
            source,
        })?;
    write_atomic(&context_path, text.as_bytes())?;
    let meta = SampleMeta {
        index,
        k: scene.costs_by_label.len(),
        roughness: scene.roughness,
        costs_by_label: scene.costs_by_label.clone(),
        kinds_by_label: scene
            .textures_by_label
            .iter()
            .map(|&t| bank.texture(t).kind.clone())
            .collect(),
        textures_by_label: scene
            .textures_by_label
            .iter()
            .map(|&t| bank.texture(t).name.clone())
            .collect(),
    };
    let meta_path = sample_path(dir, index, "meta.json");
    write_atomic(&meta_path, &to_json(&meta, &meta_path)?)
}

/// Generates and writes a dataset, in parallel (rayon), resuming a partial one: samples already
/// finished are skipped, so a rerun with the same arguments completes an interrupted run and
/// gives the same bytes. `on_sample` is called once per sample done (written or skipped), from
/// any thread, for a progress bar.
///
/// Errors when `opts.out` holds a dataset made with another config, seed or texture bank.
pub fn write_dataset(
    bank: &TextureBank,
    cfg: &SynthConfig,
    opts: &WriteOptions,
    on_sample: &(dyn Fn() + Sync),
) -> Result<WriteReport> {
    cfg.validate()?;
    if bank.kinds().len() < cfg.k_min {
        return Err(Error::TooFewKinds {
            available: bank.kinds().len(),
            needed: cfg.k_min,
        });
    }
    let dir = &opts.out;
    let samples_dir = dir.join("samples");
    std::fs::create_dir_all(&samples_dir).map_err(|source| Error::Io {
        action: "cannot create dataset folder",
        path: samples_dir.clone(),
        source,
    })?;
    let mut manifest = Manifest {
        format: DATASET_FORMAT.to_owned(),
        version: DATASET_VERSION,
        generator: format!("spacer-synth {}", env!("CARGO_PKG_VERSION")),
        seed: opts.seed,
        count: opts.count,
        complete: false,
        texture_source: opts.texture_source.clone(),
        config: cfg.clone(),
        kinds: bank.kinds().to_vec(),
        textures: texture_records(bank),
    };
    let mpath = manifest_path(dir);
    if mpath.exists() {
        let old = read_manifest(dir)?;
        let mismatch = |what: &str| Error::ManifestMismatch {
            path: dir.clone(),
            what: what.to_owned(),
        };
        if old.seed != manifest.seed {
            return Err(mismatch(&format!(
                "seed ({} there, {} now)",
                old.seed, opts.seed
            )));
        }
        if old.config != manifest.config {
            return Err(mismatch("config"));
        }
        let sums = |m: &Manifest| {
            m.textures
                .iter()
                .map(|t| (t.name.clone(), t.sha256.clone()))
                .collect::<Vec<_>>()
        };
        if sums(&old) != sums(&manifest) {
            return Err(mismatch("texture bank (names or SHA-256 differ)"));
        }
    }
    write_atomic(&mpath, &to_json(&manifest, &mpath)?)?;
    let cpath = dir.join("config.json");
    write_atomic(&cpath, &to_json(cfg, &cpath)?)?;

    let pending: Vec<usize> = (0..opts.count)
        .filter(|&i| {
            let done = sample_finished(dir, i);
            if done {
                on_sample();
            }
            !done
        })
        .collect();
    let skipped = opts.count - pending.len();
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<Error>> = Mutex::new(None);
    pending.par_iter().for_each(|&i| {
        if failed.load(Ordering::Relaxed) {
            return;
        }
        let result = generate_scene(bank, cfg, opts.seed, i as u64)
            .and_then(|scene| write_sample(dir, i, &scene, bank));
        match result {
            Ok(()) => on_sample(),
            Err(e) => {
                failed.store(true, Ordering::Relaxed);
                if let Ok(mut slot) = first_error.lock() {
                    slot.get_or_insert(e);
                }
            }
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    manifest.complete = true;
    write_atomic(&mpath, &to_json(&manifest, &mpath)?)?;
    let contact_sheet = if opts.contact_sheet_samples > 0 && opts.count > 0 {
        let dataset = Dataset::open(dir)?;
        let sheet = crate::contact::contact_sheet(&dataset, opts.contact_sheet_samples)?;
        let path = dir.join("contact_sheet.png");
        write_rgb_png(&path, &sheet)?;
        Some(path)
    } else {
        None
    };
    Ok(WriteReport {
        written: pending.len(),
        skipped,
        contact_sheet,
    })
}

/// One sample read back from disk.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Sample index.
    pub index: usize,
    /// The scene image.
    pub image: RgbImage,
    /// The target costmap, row-major, `width * height` costs in [0, 1].
    pub costmap: Vec<f32>,
    /// Label id per pixel, row-major, `width * height`.
    pub labels: Vec<u8>,
    /// The scaled preference context; terrains are label ids, patches are rectangles of
    /// `image` (or absolute file paths for the `other_crop` patch source).
    pub context: PreferenceContext,
    /// `(width, height)` in pixels.
    pub size: (u32, u32),
    /// Cost of each label id.
    pub costs_by_label: Vec<f32>,
    /// Terrain kind of each label id.
    pub kinds_by_label: Vec<String>,
}

/// A dataset folder opened for reading.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
}

impl Dataset {
    /// Opens a dataset folder: reads the manifest and checks that every sample is there. The
    /// error names the first missing sample (see [`Error::Incomplete`]).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_owned();
        let manifest = read_manifest(&dir)?;
        let missing: Vec<usize> = (0..manifest.count)
            .filter(|&i| !sample_finished(&dir, i))
            .collect();
        if let Some(&first_missing) = missing.first() {
            return Err(Error::Incomplete {
                path: dir,
                missing: missing.len(),
                count: manifest.count,
                first_missing,
            });
        }
        Ok(Self { dir, manifest })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.manifest.count
    }

    /// Whether the dataset has no samples.
    pub fn is_empty(&self) -> bool {
        self.manifest.count == 0
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The dataset folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Reads and validates sample `index`: every file decodes, sizes agree, labels are in range,
    /// the costmap equals the region costs, and the context is valid with its terrains in range.
    /// The error names the sample and the file.
    pub fn get(&self, index: usize) -> Result<Sample> {
        if index >= self.len() {
            return Err(Error::OutOfRange {
                index,
                len: self.len(),
            });
        }
        let corrupt = |part: &str, reason: String| Error::CorruptSample {
            index,
            path: sample_path(&self.dir, index, part),
            reason,
        };
        let size = self.manifest.config.size_px;
        let meta_path = sample_path(&self.dir, index, "meta.json");
        let meta: SampleMeta =
            read_json(&meta_path).map_err(|e| corrupt("meta.json", e.to_string()))?;
        let k = meta.costs_by_label.len();
        if meta.index != index || k == 0 || meta.kinds_by_label.len() != k {
            return Err(corrupt(
                "meta.json",
                format!(
                    "index {} and {} costs / {} kinds do not fit",
                    meta.index,
                    k,
                    meta.kinds_by_label.len()
                ),
            ));
        }
        let image = read_image(&sample_path(&self.dir, index, "image.png"))
            .map_err(|r| corrupt("image.png", r))?
            .to_rgb8();
        if image.dimensions() != (size, size) {
            return Err(corrupt(
                "image.png",
                format!(
                    "is {:?}, the manifest says {size} x {size}",
                    image.dimensions()
                ),
            ));
        }
        let labels_img = read_image(&sample_path(&self.dir, index, "labels.png"))
            .map_err(|r| corrupt("labels.png", r))?;
        let image::DynamicImage::ImageLuma8(labels_img) = labels_img else {
            return Err(corrupt("labels.png", "is not an 8-bit grey PNG".to_owned()));
        };
        if labels_img.dimensions() != (size, size) {
            return Err(corrupt(
                "labels.png",
                format!("is {:?}, not {size} x {size}", labels_img.dimensions()),
            ));
        }
        let labels = labels_img.into_raw();
        if let Some(bad) = labels.iter().find(|&&l| usize::from(l) >= k) {
            return Err(corrupt(
                "labels.png",
                format!("holds label {bad} but the sample has {k} regions"),
            ));
        }
        let cost_img = read_image(&sample_path(&self.dir, index, "costmap.png"))
            .map_err(|r| corrupt("costmap.png", r))?;
        let image::DynamicImage::ImageLuma16(cost_img) = cost_img else {
            return Err(corrupt(
                "costmap.png",
                "is not a 16-bit grey PNG".to_owned(),
            ));
        };
        if cost_img.dimensions() != (size, size) {
            return Err(corrupt(
                "costmap.png",
                format!("is {:?}, not {size} x {size}", cost_img.dimensions()),
            ));
        }
        let costmap: Vec<f32> = cost_img.into_raw().into_iter().map(decode_cost).collect();
        for (i, (&c, &l)) in costmap.iter().zip(&labels).enumerate() {
            let expected = meta.costs_by_label[usize::from(l)];
            if (c - expected).abs() > 1.0 / 65535.0 + 1e-6 {
                return Err(corrupt(
                    "costmap.png",
                    format!("pixel {i} has cost {c} but its region {l} costs {expected}"),
                ));
            }
        }
        let context_path = sample_path(&self.dir, index, "context.json");
        let text = std::fs::read_to_string(&context_path)
            .map_err(|e| corrupt("context.json", format!("cannot read: {e}")))?;
        let mut context = PreferenceContext::from_json_str(&text, Some((size, size)))
            .map_err(|e| corrupt("context.json", e.to_string()))?;
        for (p, pair) in context.pairs.iter_mut().enumerate() {
            for terrain in [pair.preferred_terrain, pair.other_terrain] {
                match terrain {
                    Some(t) if (t as usize) < k => {}
                    _ => {
                        return Err(corrupt(
                            "context.json",
                            format!("pair {p} has terrain {terrain:?}, not a label id below {k}"),
                        ))
                    }
                }
            }
            for patch in [&mut pair.preferred, &mut pair.other] {
                if let Some(path) = patch.resolved_path(&self.dir.join("samples")) {
                    if !path.is_file() {
                        return Err(corrupt(
                            "context.json",
                            format!(
                                "pair {p} names patch file {} which is missing",
                                path.display()
                            ),
                        ));
                    }
                    *patch = Patch::File { path };
                }
            }
        }
        Ok(Sample {
            index,
            image,
            costmap,
            labels,
            context,
            size: (size, size),
            costs_by_label: meta.costs_by_label,
            kinds_by_label: meta.kinds_by_label,
        })
    }

    /// Reads every sample ([`Self::get`]), in parallel; returns the first error by index.
    pub fn validate_all(&self) -> Result<()> {
        let errors: Vec<(usize, Error)> = (0..self.len())
            .into_par_iter()
            .filter_map(|i| self.get(i).err().map(|e| (i, e)))
            .collect();
        match errors.into_iter().min_by_key(|(i, _)| *i) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }
}
