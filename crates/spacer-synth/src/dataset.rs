//! The dataset on disk: a versioned manifest, per-sample PNGs and context JSON, and a
//! validating reader (the writer is `write.rs`).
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

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use spacer_prefs::{Patch, PreferenceContext};

use crate::io::{decode_cost, read_image};
use crate::scene::SynthConfig;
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

pub(crate) fn manifest_path(dir: &Path) -> PathBuf {
    dir.join("manifest.json")
}

pub(crate) fn to_json<T: Serialize>(value: &T, path: &Path) -> Result<Vec<u8>> {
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

/// Whether sample `index` is finished on disk (its meta file, written last, exists).
pub fn sample_finished(dir: &Path, index: usize) -> bool {
    sample_path(dir, index, "meta.json").is_file()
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
        let size = self.manifest.config.size_px;
        let meta = self.read_meta(index)?;
        let k = meta.costs_by_label.len();
        let image = self.read_image_part(index, size)?;
        let labels = self.read_labels(index, size, k)?;
        let costmap = self.read_costmap(index, size, &meta, &labels)?;
        let context = self.read_context(index, size, k)?;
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

    /// The error for a corrupt `part` of sample `index`.
    fn corrupt(&self, index: usize, part: &str, reason: String) -> Error {
        Error::CorruptSample {
            index,
            path: sample_path(&self.dir, index, part),
            reason,
        }
    }

    /// Sample `index`'s file `part` cannot be read or parsed: `source` says why.
    fn corrupt_file(
        &self,
        index: usize,
        part: &str,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Error {
        Error::CorruptFile {
            index,
            path: sample_path(&self.dir, index, part),
            source: Box::new(source),
        }
    }

    /// Sample `index`'s meta file, checked against its index and its region count.
    fn read_meta(&self, index: usize) -> Result<SampleMeta> {
        let meta_path = sample_path(&self.dir, index, "meta.json");
        let meta: SampleMeta =
            read_json(&meta_path).map_err(|e| self.corrupt_file(index, "meta.json", e))?;
        let k = meta.costs_by_label.len();
        if meta.index != index || k == 0 || meta.kinds_by_label.len() != k {
            return Err(self.corrupt(
                index,
                "meta.json",
                format!(
                    "index {} and {} costs / {} kinds do not fit",
                    meta.index,
                    k,
                    meta.kinds_by_label.len()
                ),
            ));
        }
        Ok(meta)
    }

    /// Sample `index`'s scene image, `size` x `size`.
    fn read_image_part(&self, index: usize, size: u32) -> Result<RgbImage> {
        let corrupt = |r: String| self.corrupt(index, "image.png", r);
        let image = read_image(&sample_path(&self.dir, index, "image.png"))
            .map_err(corrupt)?
            .to_rgb8();
        if image.dimensions() != (size, size) {
            return Err(corrupt(format!(
                "is {:?}, the manifest says {size} x {size}",
                image.dimensions()
            )));
        }
        Ok(image)
    }

    /// Sample `index`'s label ids, each below `k`.
    fn read_labels(&self, index: usize, size: u32, k: usize) -> Result<Vec<u8>> {
        let corrupt = |r: String| self.corrupt(index, "labels.png", r);
        let labels_img =
            read_image(&sample_path(&self.dir, index, "labels.png")).map_err(corrupt)?;
        let image::DynamicImage::ImageLuma8(labels_img) = labels_img else {
            return Err(corrupt("is not an 8-bit grey PNG".to_owned()));
        };
        if labels_img.dimensions() != (size, size) {
            return Err(corrupt(format!(
                "is {:?}, not {size} x {size}",
                labels_img.dimensions()
            )));
        }
        let labels = labels_img.into_raw();
        if let Some(bad) = labels.iter().find(|&&l| usize::from(l) >= k) {
            return Err(corrupt(format!(
                "holds label {bad} but the sample has {k} regions"
            )));
        }
        Ok(labels)
    }

    /// Sample `index`'s costmap, which must equal its regions' costs.
    fn read_costmap(
        &self,
        index: usize,
        size: u32,
        meta: &SampleMeta,
        labels: &[u8],
    ) -> Result<Vec<f32>> {
        let corrupt = |r: String| self.corrupt(index, "costmap.png", r);
        let cost_img =
            read_image(&sample_path(&self.dir, index, "costmap.png")).map_err(corrupt)?;
        let image::DynamicImage::ImageLuma16(cost_img) = cost_img else {
            return Err(corrupt("is not a 16-bit grey PNG".to_owned()));
        };
        if cost_img.dimensions() != (size, size) {
            return Err(corrupt(format!(
                "is {:?}, not {size} x {size}",
                cost_img.dimensions()
            )));
        }
        let costmap: Vec<f32> = cost_img.into_raw().into_iter().map(decode_cost).collect();
        for (i, (&c, &l)) in costmap.iter().zip(labels).enumerate() {
            let expected = meta.costs_by_label[usize::from(l)];
            if (c - expected).abs() > 1.0 / 65535.0 + 1e-6 {
                return Err(corrupt(format!(
                    "pixel {i} has cost {c} but its region {l} costs {expected}"
                )));
            }
        }
        Ok(costmap)
    }

    /// Sample `index`'s context: valid, its terrains below `k`, its patch files present (and
    /// resolved to their paths).
    fn read_context(&self, index: usize, size: u32, k: usize) -> Result<PreferenceContext> {
        let corrupt = |r: String| self.corrupt(index, "context.json", r);
        let context_path = sample_path(&self.dir, index, "context.json");
        let text = std::fs::read_to_string(&context_path)
            .map_err(|e| corrupt(format!("cannot read: {e}")))?;
        let mut context = PreferenceContext::from_json_str(&text, Some((size, size)))
            .map_err(|e| self.corrupt_file(index, "context.json", e))?;
        for (p, pair) in context.pairs.iter_mut().enumerate() {
            for terrain in [pair.preferred_terrain, pair.other_terrain] {
                match terrain {
                    Some(t) if (t as usize) < k => {}
                    _ => {
                        return Err(corrupt(format!(
                            "pair {p} has terrain {terrain:?}, not a label id below {k}"
                        )))
                    }
                }
            }
            for patch in [&mut pair.preferred, &mut pair.other] {
                if let Some(path) = patch.resolved_path(&self.dir.join("samples")) {
                    if !path.is_file() {
                        return Err(corrupt(format!(
                            "pair {p} names patch file {} which is missing",
                            path.display()
                        )));
                    }
                    *patch = Patch::File { path };
                }
            }
        }
        Ok(context)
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
