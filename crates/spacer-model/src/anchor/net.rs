//! The context-anchored network: a learned linear metric over pixel features, a soft
//! assignment of every pixel to the context's clicked patches, and the costmap as the
//! assignment-weighted sum of the terrains' Bradley-Terry costs.
//!
//! The costs of the context's terrains are known from the context alone (spacer-prefs'
//! context-level inverse), so the network only has to answer "which clicked terrain does this
//! pixel look like?". Strength-following holds by construction: a changed strength changes the
//! terrains' costs and nothing else.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext};

use super::block_weights::BlockWeights;
use super::features::{box_mean, describe, mean_rows, FeatureConfig, FeatureLayout, PixelFeatures};
use super::prepared::{AnchorPrepared, MirrorWork};
use super::smooth::EdgeSmoothing;
use crate::checkpoint::read_json;
use crate::checkpoint::save_safetensors_atomic;
use crate::nearest_patch::{context_costs, encode_image, read_rgb, ContextNodes, LatentGrid};
use crate::{Costmap, Error, Result};
use spacer_nn::TinyAutoencoder;

/// Version of [`AnchorConfig`].
pub const ANCHOR_CONFIG_VERSION: u32 = 1;
/// The metric's weights in an anchored checkpoint.
pub const ANCHOR_WEIGHTS_FILE: &str = "anchor.safetensors";
/// The config of an anchored checkpoint.
pub const ANCHOR_CONFIG_FILE: &str = "anchor.json";
/// The inference sharpness chosen on the validation images (`docs/MODEL.md`): with the
/// edge-aware smoothing after it, nearly hard assignments err less than the trained ones.
const RECOMMENDED_SHARPNESS: f32 = 4.0;
/// The sharpness of the costmaps a planner is given, chosen on the validation images'
/// planning environments (`docs/MODEL.md`, "Costs for a planner").
const RECOMMENDED_PLANNING_SHARPNESS: f32 = 0.25;
/// The largest image averaged with its mirror by default: one whole-image encoder pass
/// (1,024 x 1,024 pixels). Larger maps keep the large-map time budget.
const RECOMMENDED_MIRROR_MAX_PIXELS: u64 = 1 << 20;
/// The spread power chosen on the validation images (`docs/MODEL.md`).
const RECOMMENDED_SPREAD_POWER: f32 = 0.25;
/// The largest [`AnchorConfig::spread_power`] a config may ask for.
const MAX_SPREAD_POWER: f32 = 2.0;
/// How far a patch's spread along one embedded axis may lie from the context's mean spread
/// along it, as a factor either way, before its weight stops growing: a patch of one flat
/// colour would otherwise take over.
const SPREAD_RATIO_LIMIT: f64 = 100.0;
/// Name of the metric matrix in [`ANCHOR_WEIGHTS_FILE`].
const METRIC_NAME: &str = "metric";

/// Everything that shapes the context-anchored costmap (`anchor.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorConfig {
    /// Format version, [`ANCHOR_CONFIG_VERSION`].
    pub version: u32,
    /// The pixel features.
    pub features: FeatureConfig,
    /// Channels of the frozen latent the features are built from.
    pub latent_dim: usize,
    /// The metric's initial scales per block: latent, colour, spread. The logits are minus
    /// the squared distance, so a scale `s` weighs that block's squared distance by `s^2`.
    /// With several latent blocks each gets `latent / sqrt(blocks)`, so that together they
    /// weigh as one.
    pub init_scales: [f32; 3],
    /// The metric's initial scale of the chromaticity block, when there is one.
    #[serde(default = "default_chroma_scale")]
    pub init_chroma_scale: f32,
    /// Half-width of the box that smooths the final costmap (0: none).
    pub smooth_radius_px: u32,
    /// Multiplies the assignment logits at inference (1: as trained; above 1 each pixel's
    /// assignment concentrates on its nearest terrain).
    #[serde(default = "default_sharpness")]
    pub sharpness: f32,
    /// The sharpness of the costmaps made for a planner ([`AnchorNet::for_planning`]); `None`,
    /// and a config without the field: [`AnchorConfig::sharpness`]. A path's cost is the sum
    /// of its cells' costs, so a planner is best served by each pixel's expected cost over
    /// the terrains it may be; the costmap's error is lowest with each pixel at nearly its
    /// most likely terrain's cost.
    #[serde(default)]
    pub planning_sharpness: Option<f32>,
    /// Edge-aware smoothing of the final costmap (`None`, and a config without the field:
    /// none). New configs get [`EdgeSmoothing::RECOMMENDED`], and every inference setting
    /// below its recommended value.
    #[serde(default)]
    pub edge_smoothing: Option<EdgeSmoothing>,
    /// Test-time mirroring of images of at most this many pixels (0, and a config without
    /// the field: none), in the way [`AnchorConfig::mirror_average`] says. The encoder is not
    /// equivariant to the mirror, so the image and its mirror get different latents, which err
    /// differently. It doubles the encoder's work, so large maps are left unmirrored.
    #[serde(default)]
    pub mirror_max_pixels: u64,
    /// What is averaged over the mirror (a config without the field: the assignments, as
    /// before the field existed; new configs: the latents).
    #[serde(default)]
    pub mirror_average: MirrorAverage,
    /// Inference-time multipliers of the metric's latent and colour blocks ([`BlockWeights`]);
    /// `None`, and a config without the field: the metric as trained. Training ignores them.
    #[serde(default)]
    pub block_weights: Option<BlockWeights>,
    /// Per-patch kernel widths at inference: along each axis `d` of the embedded space
    /// (`W f`), a patch's squared distance is weighed by `(v_d / mean v_d)^-spread_power`,
    /// where `v_d`, the patch's spread along `d`, is the mean of `(W (f(x) - f_j))_d^2` over
    /// its own pixels and the mean is over the context's patches. A terrain clicked on a
    /// patch that varies little along an axis gets a narrower kernel along it, a textured
    /// one a wider one. 0, and a config without the field: every patch and axis alike.
    /// Training's loss ignores it; the validation that picks a run's kept step scores
    /// costmaps with it.
    #[serde(default)]
    pub spread_power: f32,
}

/// What [`AnchorConfig::mirror_max_pixels`] averages over an image and its left-right mirror.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MirrorAverage {
    /// Every latent block is the mean of the image's encoding and its mirror's, mirrored back
    /// onto the image's cells; the pixels are then assigned once. Chosen on `../shared/val`
    /// (`docs/MODEL.md`).
    Latents,
    /// The costmap before smoothing is the mean of the image's assignment and its mirror's
    /// (the mirror's features and patches mirrored), mirrored back: twice the assignment's
    /// work and twice the features a prepared image keeps.
    #[default]
    Assignment,
}

fn default_sharpness() -> f32 {
    1.0
}

fn default_chroma_scale() -> f32 {
    10.0
}

impl Default for AnchorConfig {
    fn default() -> Self {
        Self {
            version: ANCHOR_CONFIG_VERSION,
            features: FeatureConfig::default(),
            latent_dim: 32,
            init_scales: [7.0, 10.0, 5.0],
            init_chroma_scale: default_chroma_scale(),
            smooth_radius_px: 0,
            sharpness: RECOMMENDED_SHARPNESS,
            planning_sharpness: Some(RECOMMENDED_PLANNING_SHARPNESS),
            edge_smoothing: Some(EdgeSmoothing::RECOMMENDED),
            mirror_max_pixels: RECOMMENDED_MIRROR_MAX_PIXELS,
            mirror_average: MirrorAverage::Latents,
            block_weights: None,
            spread_power: RECOMMENDED_SPREAD_POWER,
        }
    }
}

impl AnchorConfig {
    /// The sharpness of the costmaps a planner is given: [`AnchorConfig::planning_sharpness`],
    /// or without one [`AnchorConfig::sharpness`].
    pub fn planning_sharpness(&self) -> f32 {
        self.planning_sharpness.unwrap_or(self.sharpness)
    }

    /// Whether an image of `width` x `height` pixels has its latents averaged with its
    /// mirror's ([`MirrorAverage::Latents`] within [`AnchorConfig::mirror_max_pixels`]).
    pub fn mirrors_latents(&self, width: u32, height: u32) -> bool {
        self.mirrors(width, height) && self.mirror_average == MirrorAverage::Latents
    }

    /// Whether an image of `width` x `height` pixels has its assignment averaged with its
    /// mirror's.
    fn mirrors_assignment(&self, width: u32, height: u32) -> bool {
        self.mirrors(width, height) && self.mirror_average == MirrorAverage::Assignment
    }

    /// Whether an image of `width` x `height` pixels is averaged with its mirror.
    fn mirrors(&self, width: u32, height: u32) -> bool {
        u64::from(width) * u64::from(height) <= self.mirror_max_pixels
    }

    /// Checks every field; the error names the field.
    pub fn validate(&self) -> Result<()> {
        if self.version != ANCHOR_CONFIG_VERSION {
            return Err(Error::Config(format!(
                "anchor config version {} is not supported (expected {ANCHOR_CONFIG_VERSION})",
                self.version
            )));
        }
        if !self.sharpness.is_finite() || self.sharpness <= 0.0 {
            return Err(Error::Config(format!(
                "anchor sharpness {} must be a positive number",
                self.sharpness
            )));
        }
        if let Some(p) = self.planning_sharpness {
            if !p.is_finite() || p <= 0.0 {
                return Err(Error::Config(format!(
                    "anchor planning_sharpness {p} must be a positive number (or absent: the sharpness)"
                )));
            }
        }
        if !(self.spread_power.is_finite() && (0.0..=MAX_SPREAD_POWER).contains(&self.spread_power))
        {
            return Err(Error::Config(format!(
                "anchor spread_power {} must be in [0, {MAX_SPREAD_POWER}]",
                self.spread_power
            )));
        }
        if let Some(e) = &self.edge_smoothing {
            if !e.is_valid() {
                return Err(Error::Config(format!(
                    "anchor edge_smoothing {e:?}: radius_px at most 16, both sigmas positive"
                )));
            }
        }
        if let Some(b) = &self.block_weights {
            if !b.is_valid() {
                return Err(Error::Config(format!(
                    "anchor block_weights {b:?}: both multipliers in (0, 10]"
                )));
            }
        }
        if self.latent_dim == 0 {
            return Err(Error::Config("anchor latent_dim must be at least 1".into()));
        }
        if self
            .init_scales
            .iter()
            .chain([&self.init_chroma_scale])
            .any(|s| !s.is_finite() || *s < 0.0)
        {
            return Err(Error::Config(format!(
                "anchor init_scales {:?} must be finite and >= 0",
                self.init_scales
            )));
        }
        let r = [
            self.features.colour_radius_px,
            self.features.spread_radius_px,
            self.smooth_radius_px,
        ];
        let scales = &self.features.extra_latent_scales;
        if scales.len() > 4
            || scales
                .iter()
                .any(|s| !(s.is_finite() && *s > 0.0 && *s <= 4.0))
        {
            return Err(Error::Config(format!(
                "anchor extra_latent_scales {scales:?}: at most 4 scales, each in (0, 4]"
            )));
        }
        if let Some(by) = self.features.extra_scales_by_side {
            if !(8..=65_536).contains(&by.reference_px) || by.up_to_px < by.reference_px {
                return Err(Error::Config(format!(
                    "anchor extra_scales_by_side {by:?}: reference_px must be in [8, 65536] \
                     pixels and up_to_px at least reference_px"
                )));
            }
        }
        if r.iter().any(|&r| r > 64) {
            return Err(Error::Config(format!(
                "anchor radii {r:?} must be at most 64 pixels"
            )));
        }
        Ok(())
    }

    /// Where each block sits in a feature vector.
    pub fn layout(&self) -> FeatureLayout {
        FeatureLayout {
            latent_dim: self.latent_dim,
            latent_blocks: 1 + self.features.extra_latent_scales.len(),
            chroma: self.features.chroma,
        }
    }
}

/// The learned metric: `W` of shape `(dim, dim)`; the distance of features `a`, `b` is
/// `|W (a - b)|^2`.
#[derive(Debug, Clone)]
pub struct AnchorNet {
    config: AnchorConfig,
    metric: Tensor,
}

impl AnchorNet {
    /// The untrained metric: diagonal, each block at its [`AnchorConfig::init_scales`].
    pub fn init(config: AnchorConfig) -> Result<Self> {
        config.validate()?;
        let layout = config.layout();
        let dim = layout.dim();
        let mut w = vec![0f32; dim * dim];
        let [latent, colour, spread] = config.init_scales;
        let per_block = latent / (layout.latent_blocks as f32).sqrt();
        let mut blocks: Vec<_> = (0..layout.latent_blocks)
            .map(|b| (layout.latent(b), per_block))
            .collect();
        blocks.push((layout.colour(), colour));
        blocks.push((layout.spread(), spread));
        blocks.push((layout.chroma(), config.init_chroma_scale));
        for (range, s) in blocks {
            for i in range {
                w[i * dim + i] = s;
            }
        }
        let metric = Tensor::from_vec(w, (dim, dim), &Device::Cpu)?;
        Ok(Self { config, metric })
    }

    /// A network with this config and metric; errors when the metric's shape does not fit.
    pub fn from_parts(config: AnchorConfig, metric: Tensor) -> Result<Self> {
        config.validate()?;
        let dim = config.layout().dim();
        if metric.dims() != [dim, dim] {
            return Err(Error::Config(format!(
                "an anchor metric of shape {:?} for features of {dim} values",
                metric.dims()
            )));
        }
        Ok(Self {
            config,
            metric: metric.to_dtype(DType::F32)?,
        })
    }

    /// Loads `anchor.json` and `anchor.safetensors` from a checkpoint directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let cfg_path = dir.join(ANCHOR_CONFIG_FILE);
        let weights_path = dir.join(ANCHOR_WEIGHTS_FILE);
        for p in [&cfg_path, &weights_path] {
            if !p.is_file() {
                return Err(Error::Checkpoint {
                    path: dir.to_path_buf(),
                    reason: format!(
                        "no {}; point at a directory written by `cargo xtask train-anchor`",
                        p.file_name()
                            .map(|n| n.to_string_lossy())
                            .unwrap_or_default()
                    ),
                });
            }
        }
        let config: AnchorConfig = read_json(&cfg_path)?;
        let mut tensors = candle_core::safetensors::load(&weights_path, &Device::Cpu)?;
        let Some(metric) = tensors.remove(METRIC_NAME) else {
            return Err(Error::Checkpoint {
                path: dir.to_path_buf(),
                reason: format!("{ANCHOR_WEIGHTS_FILE} has no tensor named {METRIC_NAME}"),
            });
        };
        Self::from_parts(config, metric).map_err(|e| Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        })
    }

    /// Writes `anchor.json` and `anchor.safetensors` into `dir` (created), each atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io("create", dir, e))?;
        let mut map = HashMap::new();
        map.insert(METRIC_NAME.to_string(), self.metric.clone());
        save_safetensors_atomic(&map, &dir.join(ANCHOR_WEIGHTS_FILE))?;
        let path = dir.join(ANCHOR_CONFIG_FILE);
        let mut bytes = serde_json::to_vec_pretty(&self.config).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        bytes.push(b'\n');
        Ok(spacer_io::write_atomic(&path, &bytes)?)
    }

    /// The config.
    pub fn config(&self) -> &AnchorConfig {
        &self.config
    }

    /// The same metric with the sharpness of [`AnchorConfig::planning_sharpness`]: the
    /// costmaps a planner is given. An image prepared by either serves both.
    pub fn for_planning(&self) -> Self {
        let mut config = self.config.clone();
        config.sharpness = self.config.planning_sharpness();
        Self {
            config,
            metric: self.metric.clone(),
        }
    }

    /// The metric matrix `(dim, dim)`.
    pub fn metric(&self) -> &Tensor {
        &self.metric
    }

    /// The metric as a trainable variable (a copy; see [`AnchorNet::from_parts`] to rebuild).
    pub fn metric_var(&self) -> Result<Var> {
        Ok(Var::from_tensor(&self.metric)?)
    }

    /// The costmap of `image` under `context`, encoding the image with `vae`: the same
    /// costmap as [`AnchorNet::prepare`] then [`AnchorNet::costmap_prepared`].
    pub fn costmap(
        &self,
        vae: &TinyAutoencoder,
        image: &RgbImage,
        context: &PreferenceContext,
        bt: &BradleyTerry,
    ) -> Result<Costmap> {
        context.validate(Some(image.dimensions()))?;
        let prepared = self.prepare(vae, image)?;
        self.costmap_prepared(vae, &prepared, context, bt)
    }

    /// [`AnchorNet::costmap`] for an image whose frozen latents `(1, h8, w8, c)` are known
    /// (`vae` encodes the extra scales and file patches).
    pub fn costmap_from_latents(
        &self,
        vae: &TinyAutoencoder,
        image: &RgbImage,
        latents: &Tensor,
        context: &PreferenceContext,
        bt: &BradleyTerry,
    ) -> Result<Costmap> {
        context.validate(Some(image.dimensions()))?;
        let prepared = self.prepare_from_latents(vae, image, latents)?;
        self.costmap_prepared(vae, &prepared, context, bt)
    }

    /// The work on `image` that no context changes: its frozen latents at every scale the
    /// features use, and its colour statistics. Each costmap of the image under a context is
    /// then [`AnchorNet::costmap_prepared`], which runs no encoder (except for file patches).
    pub fn prepare(&self, vae: &TinyAutoencoder, image: &RgbImage) -> Result<AnchorPrepared> {
        let latents = encode_image(vae, image)?;
        self.prepare_from_latents(vae, image, &latents)
    }

    /// [`AnchorNet::prepare`] for an image whose frozen latents `(1, h8, w8, c)` are known
    /// (`vae` encodes the extra scales).
    pub fn prepare_from_latents(
        &self,
        vae: &TinyAutoencoder,
        image: &RgbImage,
        latents: &Tensor,
    ) -> Result<AnchorPrepared> {
        let (width, height) = image.dimensions();
        let grid = LatentGrid::covering(latents, (width, height))?;
        if grid.c != self.config.latent_dim {
            return Err(Error::Input(format!(
                "latents of {} channels for an anchor metric built for {}",
                grid.c, self.config.latent_dim
            )));
        }
        let mirrored_latents = self.config.mirrors_latents(width, height);
        let (features, centres) = describe(
            vae,
            image,
            latents,
            &self.config.features,
            None,
            mirrored_latents,
        )?;
        let mirror = if self.config.mirrors_assignment(width, height) {
            let mirrored = image::imageops::flip_horizontal(image);
            let latents = encode_image(vae, &mirrored)?;
            let (features, centres) =
                describe(vae, &mirrored, &latents, &self.config.features, None, false)?;
            Some(Box::new(MirrorWork { features, centres }))
        } else {
            None
        };
        Ok(AnchorPrepared {
            features_config: self.config.features.clone(),
            width,
            height,
            features,
            centres,
            mirrored_latents,
            mirror,
            image: image.clone(),
        })
    }

    /// The costmap of a prepared image ([`AnchorNet::prepare`]) under `context`: bit for bit
    /// [`AnchorNet::costmap`] of that image. `vae` encodes file patches only.
    pub fn costmap_prepared(
        &self,
        vae: &TinyAutoencoder,
        prepared: &AnchorPrepared,
        context: &PreferenceContext,
        bt: &BradleyTerry,
    ) -> Result<Costmap> {
        let mut maps = self.costmaps_at(vae, prepared, context, bt, &[self.config.sharpness])?;
        Ok(maps.remove(0))
    }

    /// The costmap and the planner's costmap of a prepared image under `context`, bit for bit
    /// [`AnchorNet::costmap_prepared`] of this net and of [`AnchorNet::for_planning`], from one
    /// pass over the pixels: the two differ only in the sharpness applied to the same logits.
    pub fn costmap_pair_prepared(
        &self,
        vae: &TinyAutoencoder,
        prepared: &AnchorPrepared,
        context: &PreferenceContext,
        bt: &BradleyTerry,
    ) -> Result<(Costmap, Costmap)> {
        let planning = self.config.planning_sharpness();
        let mut maps = self.costmaps_at(
            vae,
            prepared,
            context,
            bt,
            &[self.config.sharpness, planning],
        )?;
        let planning = maps.remove(1);
        Ok((maps.remove(0), planning))
    }

    /// The costmaps of a prepared image under `context`, one for each of `sharpness` in its
    /// place of [`AnchorConfig::sharpness`].
    fn costmaps_at(
        &self,
        vae: &TinyAutoencoder,
        prepared: &AnchorPrepared,
        context: &PreferenceContext,
        bt: &BradleyTerry,
        sharpness: &[f32],
    ) -> Result<Vec<Costmap>> {
        let (width, height) = (prepared.width, prepared.height);
        context.validate(Some((width, height)))?;
        if prepared.features_config != self.config.features
            || prepared.features.layout() != self.config.layout()
        {
            return Err(Error::Input(
                "the image was prepared by an anchored model with other features; prepare it again with this one".into(),
            ));
        }
        if self.config.mirrors_assignment(width, height) != prepared.mirror.is_some()
            || self.config.mirrors_latents(width, height) != prepared.mirrored_latents
        {
            return Err(Error::Input(
                "the image was prepared by an anchored model with another mirroring; prepare it again with this one".into(),
            ));
        }
        let nodes = ContextNodes::of(context);
        let unit = context_costs(&nodes.terrain_pairs, bt)?;
        let groups = TerrainGroups::of(&nodes.patch_terrain);
        let terrain_cost: Vec<f32> = groups
            .terrains
            .iter()
            .map(|t| unit.get(t).copied().unwrap_or(0.5))
            .collect();
        let metric = match &self.config.block_weights {
            Some(w) => w.apply(&self.metric, self.config.layout())?,
            None => self.metric.clone(),
        };
        let assign = |feats: &PixelFeatures, centres: &[Vec<f32>], mirrored: bool| {
            let patches: Vec<Patch> = nodes
                .patches
                .iter()
                .map(|p| {
                    if mirrored {
                        mirror_patch(p, width)
                    } else {
                        p.clone()
                    }
                })
                .collect();
            let target = Assignment {
                patches: &patches,
                groups: &groups,
                terrain_cost: &terrain_cost,
                metric: &metric,
                mirrored_latents: prepared.mirrored_latents,
            };
            self.assign(vae, feats, centres, &target, mirrored, sharpness)
        };
        let mut all = assign(&prepared.features, &prepared.centres, false)?;
        if let Some(m) = &prepared.mirror {
            let backs = assign(&m.features, &m.centres, true)?;
            let w = width as usize;
            for (costs, back) in all.iter_mut().zip(&backs) {
                for (row, mrow) in costs.chunks_exact_mut(w).zip(back.chunks_exact(w)) {
                    for (c, b) in row.iter_mut().zip(mrow.iter().rev()) {
                        *c = 0.5 * (*c + b);
                    }
                }
            }
        }
        all.into_iter()
            .map(|costs| {
                let costs = smooth(
                    costs,
                    width as usize,
                    height as usize,
                    self.config.smooth_radius_px,
                );
                let costs = match &self.config.edge_smoothing {
                    Some(e) => e.apply(&costs, &prepared.image),
                    None => costs,
                };
                Costmap::new(width, height, costs)
            })
            .collect()
    }

    /// Every pixel's expected cost: its soft assignment to the terrains of `patches` (grouped
    /// by `groups`) times `terrain_cost`, a block of rows at a time, so that the features and
    /// the (pixels x patches) logits stay small whatever the image's size; one costmap for each
    /// of `sharpness`, from the same logits. `mirrored`: the features are the mirrored image's,
    /// and a patch file is mirrored too.
    fn assign(
        &self,
        vae: &TinyAutoencoder,
        feats: &PixelFeatures,
        centres: &[Vec<f32>],
        target: &Assignment<'_>,
        mirrored: bool,
        sharpness: &[f32],
    ) -> Result<Vec<Vec<f32>>> {
        let Assignment {
            patches,
            groups,
            terrain_cost,
            metric,
            mirrored_latents,
        } = *target;
        let look = PatchLook {
            mirrored,
            mirrored_latents,
        };
        let dim = feats.layout().dim();
        let mut prototypes: Vec<f32> = Vec::new();
        let mut spreads: Vec<Vec<f32>> = Vec::new();
        for patch in patches {
            let pixels = self.patch_pixels(vae, feats, centres, patch, look)?;
            let prototype = mean_rows(&pixels, dim);
            if self.config.spread_power != 0.0 {
                spreads.push(metric_spreads(&pixels, &prototype, metric)?);
            }
            prototypes.extend(prototype);
        }
        let (fw, fh) = (feats.width(), feats.height());
        let protos = Tensor::from_vec(prototypes, (patches.len(), dim), &Device::Cpu)?;
        let p = protos.matmul(&metric.t()?)?;
        let axis_weights = if self.config.spread_power != 0.0 {
            let w = spread_weights(&spreads, self.config.spread_power);
            Some(Tensor::from_vec(w, p.dims2()?, &Device::Cpu)?)
        } else {
            None
        };
        let c = Tensor::from_slice(terrain_cost, (terrain_cost.len(), 1), &Device::Cpu)?;
        let embedded = feats.embedded(metric)?;
        let out = metric.dim(0)?;
        let mut costs = vec![Vec::with_capacity(fw * fh); sharpness.len()];
        let rows = ((1 << 15) / fw).max(1);
        for y0 in (0..fh).step_by(rows) {
            let y1 = (y0 + rows).min(fh);
            let e = Tensor::from_vec(embedded.rows(y0, y1), ((y1 - y0) * fw, out), &Device::Cpu)?;
            let patch_logits = match &axis_weights {
                Some(w) => weighted_logits(&e, &p, w)?,
                None => embedded_logits(&e, &p)?,
            };
            let logits = groups.terrain_logits(&patch_logits)?;
            for (out, &s) in costs.iter_mut().zip(sharpness) {
                let prob = if s != 1.0 {
                    candle_nn::ops::softmax_last_dim(&(&logits * f64::from(s))?)?
                } else {
                    candle_nn::ops::softmax_last_dim(&logits)?
                };
                out.extend(prob.matmul(&c)?.flatten_all()?.to_vec1::<f32>()?);
            }
        }
        Ok(costs)
    }

    /// The features of a patch's pixels, row-major: its rectangle's (clipped to the image), or
    /// a patch file's (encoded with `vae`, centred on this image's latent means, seen as
    /// `look` says). Its prototype is their mean.
    fn patch_pixels(
        &self,
        vae: &TinyAutoencoder,
        feats: &PixelFeatures,
        centres: &[Vec<f32>],
        patch: &Patch,
        look: PatchLook,
    ) -> Result<Vec<f32>> {
        match patch {
            Patch::Rect {
                x,
                y,
                width,
                height,
            } => {
                let (x, y, w, h) = (*x as usize, *y as usize, *width as usize, *height as usize);
                Ok(feats.rect_clipped(x, y, w, h))
            }
            Patch::File { path } => {
                let mut img = read_rgb(path)?;
                if look.mirrored {
                    img = image::imageops::flip_horizontal(&img);
                }
                let latents = encode_image(vae, &img)?;
                let (f, _) = describe(
                    vae,
                    &img,
                    &latents,
                    &self.config.features,
                    Some(centres),
                    look.mirrored_latents,
                )?;
                Ok(f.rect(0, 0, f.width(), f.height()))
            }
        }
    }
}

/// A patch's spreads: along each axis of the embedded space, the mean over its pixels of
/// `(W (x - prototype))_d^2`.
pub(crate) fn metric_spreads(
    pixels: &[f32],
    prototype: &[f32],
    metric: &Tensor,
) -> Result<Vec<f32>> {
    let dim = prototype.len();
    let n = pixels.len() / dim;
    let centred: Vec<f32> = pixels
        .chunks_exact(dim)
        .flat_map(|row| row.iter().zip(prototype).map(|(v, m)| v - m))
        .collect();
    let e = Tensor::from_vec(centred, (n, dim), &Device::Cpu)?.matmul(&metric.t()?)?;
    Ok(e.sqr()?.mean(0)?.to_vec1::<f32>()?)
}

/// Each patch's weight along each embedded axis, `(v_jd / mean_j v_jd)^-power`, row-major
/// `(patches, axes)`, with the ratio held within [`SPREAD_RATIO_LIMIT`] either way; 1 along
/// an axis where every patch's spread is zero.
pub(crate) fn spread_weights(spreads: &[Vec<f32>], power: f32) -> Vec<f32> {
    let axes = spreads.first().map_or(0, Vec::len);
    let mut weights = vec![1f32; spreads.len() * axes];
    for d in 0..axes {
        let mean = spreads.iter().map(|v| f64::from(v[d])).sum::<f64>() / spreads.len() as f64;
        if mean <= 0.0 {
            continue;
        }
        for (j, v) in spreads.iter().enumerate() {
            let ratio =
                (f64::from(v[d]) / mean).clamp(1.0 / SPREAD_RATIO_LIMIT, SPREAD_RATIO_LIMIT);
            weights[j * axes + d] = ratio.powf(-f64::from(power)) as f32;
        }
    }
    weights
}

/// Every patch's spreads under `metric` `(d, dim)` from its feature covariance `cov`
/// `(patches, dim, dim)`: the diagonal of `W C_j W^T`, `(patches, d)`, which is
/// [`metric_spreads`] of the patch's pixels. Differentiable in `metric`.
pub(crate) fn metric_spreads_of(cov: &Tensor, metric: &Tensor) -> Result<Tensor> {
    let (k, _, _) = cov.dims3()?;
    let (d, dim) = metric.dims2()?;
    let w = metric
        .unsqueeze(0)?
        .broadcast_as((k, d, dim))?
        .contiguous()?;
    Ok((w.matmul(cov)? * w)?.sum(2)?)
}

/// [`spread_weights`] as a differentiable tensor op on spreads `(patches, axes)`: each
/// patch's ratio to the patches' mean spread along each axis, held within
/// [`SPREAD_RATIO_LIMIT`] either way, to the power `-power`.
pub(crate) fn spread_weights_of(spreads: &Tensor, power: f32) -> Result<Tensor> {
    // The tiny offset keeps an axis along which every patch is flat at weight 1.
    let eps = 1e-12;
    let mean = (spreads.mean_keepdim(0)? + eps)?;
    let ratio = (spreads + eps)?
        .broadcast_div(&mean)?
        .clamp(1.0 / SPREAD_RATIO_LIMIT, SPREAD_RATIO_LIMIT)?;
    Ok((ratio.log()? * -f64::from(power))?.exp()?)
}

/// Minus the weighted squared distance of every embedded pixel `e` `(n, d)` to every embedded
/// prototype `p` `(k, d)`, `-sum_d w_jd (e_d - p_jd)^2` with `w` `(k, d)`: `(n, k)`.
pub(crate) fn weighted_logits(e: &Tensor, p: &Tensor, w: &Tensor) -> Result<Tensor> {
    let wp = (w * p)?;
    let e2 = e.sqr()?.matmul(&w.t()?)?;
    let p2 = (&wp * p)?.sum_keepdim(1)?.t()?;
    let cross = e.matmul(&wp.t()?)?;
    Ok(cross
        .affine(2.0, 0.0)?
        .broadcast_sub(&e2)?
        .broadcast_sub(&p2)?)
}

/// What a costmap assigns the pixels to: the context's patches, grouped into terrains, each
/// terrain's cost, and the metric.
#[derive(Clone, Copy)]
struct Assignment<'a> {
    patches: &'a [Patch],
    groups: &'a TerrainGroups,
    terrain_cost: &'a [f32],
    metric: &'a Tensor,
    /// Whether the image's latents are averaged with its mirror's (a patch file's are too).
    mirrored_latents: bool,
}

/// How a patch file is seen: `mirrored` for the mirrored image's assignment, and with its
/// latents averaged with its mirror's where the image's are.
#[derive(Clone, Copy)]
struct PatchLook {
    mirrored: bool,
    mirrored_latents: bool,
}

/// `patch` in the left-right mirror of an image `width` pixels wide.
fn mirror_patch(patch: &Patch, width: u32) -> Patch {
    match patch {
        Patch::Rect {
            x,
            y,
            width: w,
            height,
        } => Patch::Rect {
            x: width.saturating_sub(x + w),
            y: *y,
            width: *w,
            height: *height,
        },
        other => other.clone(),
    }
}

/// Minus the squared metric distance of every row of `x` `(n, dim)` to every prototype
/// `(k, dim)`: `(n, k)`. Differentiable in all three inputs.
pub(crate) fn patch_logits(x: &Tensor, protos: &Tensor, metric: &Tensor) -> Result<Tensor> {
    let e = x.matmul(&metric.t()?)?;
    let p = protos.matmul(&metric.t()?)?;
    embedded_logits(&e, &p)
}

/// Minus the squared distance of every embedded pixel `e` `(n, d)` to every embedded prototype
/// `p` `(k, d)`: `(n, k)`.
pub(crate) fn embedded_logits(e: &Tensor, p: &Tensor) -> Result<Tensor> {
    let e2 = e.sqr()?.sum_keepdim(1)?;
    let p2 = p.sqr()?.sum_keepdim(1)?.t()?;
    let cross = e.matmul(&p.t()?)?;
    Ok(cross
        .affine(2.0, 0.0)?
        .broadcast_sub(&e2)?
        .broadcast_sub(&p2)?)
}

/// The patches of a context grouped by terrain: a terrain's logit is the log of the mean of
/// its patches' likelihoods (a mixture over its clicks).
#[derive(Debug, Clone)]
pub(crate) struct TerrainGroups {
    /// Distinct terrain ids, in order of first appearance.
    pub(crate) terrains: Vec<u32>,
    /// For each terrain, the indices of its patches.
    members: Vec<Vec<usize>>,
}

impl TerrainGroups {
    pub(crate) fn of(patch_terrain: &[u32]) -> Self {
        let mut terrains: Vec<u32> = Vec::new();
        let mut members: Vec<Vec<usize>> = Vec::new();
        for (i, t) in patch_terrain.iter().enumerate() {
            match terrains.iter().position(|u| u == t) {
                Some(j) => members[j].push(i),
                None => {
                    terrains.push(*t);
                    members.push(vec![i]);
                }
            }
        }
        Self { terrains, members }
    }

    /// The index of a terrain id in [`TerrainGroups::terrains`].
    pub(crate) fn index_of(&self, terrain: u32) -> Option<usize> {
        self.terrains.iter().position(|&t| t == terrain)
    }

    /// Per-terrain logits `(n, terrains)` from per-patch logits `(n, patches)`.
    pub(crate) fn terrain_logits(&self, patch_logits: &Tensor) -> Result<Tensor> {
        if self.members.iter().all(|m| m.len() == 1) {
            let order: Vec<u32> = self.members.iter().map(|m| m[0] as u32).collect();
            let idx = Tensor::from_vec(order, self.members.len(), patch_logits.device())?;
            return Ok(patch_logits.index_select(&idx, 1)?);
        }
        let mut cols = Vec::with_capacity(self.members.len());
        for m in &self.members {
            let idx: Vec<u32> = m.iter().map(|&i| i as u32).collect();
            let sel = patch_logits
                .index_select(&Tensor::from_vec(idx, m.len(), patch_logits.device())?, 1)?;
            let max = sel.max_keepdim(1)?.detach();
            let lse = sel
                .broadcast_sub(&max)?
                .exp()?
                .mean_keepdim(1)?
                .log()?
                .broadcast_add(&max)?;
            cols.push(lse);
        }
        Ok(Tensor::cat(&cols, 1)?)
    }
}

/// The costmap smoothed by a `(2 r + 1)^2` box (clipped at the borders).
fn smooth(costs: Vec<f32>, width: usize, height: usize, radius: u32) -> Vec<f32> {
    if radius == 0 {
        return costs;
    }
    let rgb: Vec<f32> = costs.iter().flat_map(|&c| [c, c, c]).collect();
    box_mean(&rgb, width, height, radius as usize)
        .chunks_exact(3)
        .map(|c| c[0])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logits_are_minus_squared_metric_distances() {
        let x = Tensor::new(&[[0f32, 0.0], [1.0, 2.0]], &Device::Cpu).expect("x");
        let p = Tensor::new(&[[1f32, 0.0]], &Device::Cpu).expect("p");
        let w = Tensor::new(&[[2f32, 0.0], [0.0, 1.0]], &Device::Cpu).expect("w");
        let l = patch_logits(&x, &p, &w)
            .and_then(|t| Ok(t.to_vec2::<f32>()?))
            .expect("logits");
        // (0,0) to (1,0): W d = (-2, 0) -> 4; (1,2) to (1,0): W d = (0, 2) -> 4.
        assert!((l[0][0] + 4.0).abs() < 1e-5 && (l[1][0] + 4.0).abs() < 1e-5);
    }

    #[test]
    fn terrain_logits_mix_a_terrains_patches() {
        let groups = TerrainGroups::of(&[5, 7, 5]);
        assert_eq!(groups.terrains, vec![5, 7]);
        assert_eq!(groups.index_of(7), Some(1));
        let l = Tensor::new(&[[0f32, -1.0, -2.0]], &Device::Cpu).expect("l");
        let t = groups
            .terrain_logits(&l)
            .and_then(|t| Ok(t.to_vec2::<f32>()?))
            .expect("terrain logits");
        let want = ((1.0f32 + (-2.0f32).exp()) / 2.0).ln();
        assert!((t[0][0] - want).abs() < 1e-5 && (t[0][1] + 1.0).abs() < 1e-6);
    }

    #[test]
    fn an_edge_smoothing_out_of_range_is_a_config_error_and_absent_means_none() {
        let bad = AnchorConfig {
            edge_smoothing: Some(EdgeSmoothing {
                radius_px: 17,
                ..EdgeSmoothing::RECOMMENDED
            }),
            ..AnchorConfig::default()
        };
        let err = bad.validate().expect_err("radius 17").to_string();
        assert!(err.contains("edge_smoothing"), "{err}");
        let zero_sigma = AnchorConfig {
            edge_smoothing: Some(EdgeSmoothing {
                sigma_colour: 0.0,
                ..EdgeSmoothing::RECOMMENDED
            }),
            ..AnchorConfig::default()
        };
        assert!(zero_sigma.validate().is_err());
        let mut json = serde_json::to_value(AnchorConfig::default()).expect("json");
        json.as_object_mut()
            .expect("object")
            .remove("edge_smoothing");
        let old: AnchorConfig = serde_json::from_value(json).expect("an older config");
        assert_eq!(old.edge_smoothing, None);
        assert_eq!(
            AnchorConfig::default().edge_smoothing,
            Some(EdgeSmoothing::RECOMMENDED)
        );
    }

    #[test]
    fn a_planning_sharpness_out_of_range_is_a_config_error_and_older_configs_plan_as_they_map() {
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let cfg = AnchorConfig {
                planning_sharpness: Some(bad),
                ..AnchorConfig::default()
            };
            let err = cfg
                .validate()
                .expect_err("bad planning sharpness")
                .to_string();
            assert!(err.contains("planning_sharpness"), "{err}");
        }
        let mut json = serde_json::to_value(AnchorConfig::default()).expect("json");
        json.as_object_mut()
            .expect("object")
            .remove("planning_sharpness");
        let old: AnchorConfig = serde_json::from_value(json).expect("an older config");
        assert_eq!(old.planning_sharpness, None);
        let net = AnchorNet::init(old.clone()).expect("net");
        assert_eq!(net.for_planning().config(), &old);
        let net = AnchorNet::init(AnchorConfig::default()).expect("net");
        let planning = net.for_planning();
        assert_eq!(planning.config().sharpness, RECOMMENDED_PLANNING_SHARPNESS);
        assert_eq!(
            AnchorConfig {
                sharpness: RECOMMENDED_SHARPNESS,
                ..planning.config().clone()
            },
            AnchorConfig::default()
        );
    }

    #[test]
    fn block_weights_out_of_range_are_a_config_error_and_older_configs_stay_as_they_were() {
        let bad = AnchorConfig {
            block_weights: Some(BlockWeights {
                latent: -1.0,
                colour: 1.0,
            }),
            ..AnchorConfig::default()
        };
        let err = bad.validate().expect_err("negative weight").to_string();
        assert!(err.contains("block_weights"), "{err}");
        let mut json = serde_json::to_value(AnchorConfig::default()).expect("json");
        let fields = json.as_object_mut().expect("object");
        for f in [
            "block_weights",
            "mirror_max_pixels",
            "mirror_average",
            "sharpness",
        ] {
            fields.remove(f);
        }
        let old: AnchorConfig = serde_json::from_value(json).expect("an older config");
        assert_eq!(
            (
                old.block_weights,
                old.mirror_max_pixels,
                old.mirror_average,
                old.sharpness
            ),
            (None, 0, MirrorAverage::Assignment, 1.0)
        );
        assert_eq!(
            AnchorConfig::default().mirror_average,
            MirrorAverage::Latents
        );
    }

    #[test]
    fn spread_weights_are_relative_to_the_mean_spread_along_each_axis_and_bounded() {
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        // Axis 0: mean 2.5, ratios 0.4 and 1.6 (the uniform patch narrows, the varied one
        // widens). Axis 1: alike. Axis 2: a flat patch, held at a hundredth of the mean.
        // Axis 3: zero for every patch.
        let spreads = [vec![1.0, 3.0, 0.0, 0.0], vec![4.0, 3.0, 2.0, 0.0]];
        let w = spread_weights(&spreads, 0.5);
        let want = [
            0.4f32.powf(-0.5),
            1.0,
            10.0,
            1.0,
            1.6f32.powf(-0.5),
            1.0,
            2f32.sqrt().recip(),
            1.0,
        ];
        assert!(close(&w, &want), "{w:?}");
        assert_eq!(spread_weights(&spreads, 0.0), vec![1.0; 8]);
    }

    #[test]
    fn a_patch_spread_is_its_mean_squared_metric_distance_along_each_axis() {
        let metric = Tensor::new(&[[2f32, 0.0], [0.0, 1.0]], &Device::Cpu).expect("metric");
        let flat = metric_spreads(&[0.5, 0.5, 0.5, 0.5], &[0.5, 0.5], &metric).expect("flat");
        assert_eq!(flat, vec![0.0, 0.0]);
        // Two pixels at the prototype plus and minus (0.1, 0.3): W d = (0.2, 0.3).
        let pixels = [0.6f32, 0.8, 0.4, 0.2];
        let proto = mean_rows(&pixels, 2);
        let spread = metric_spreads(&pixels, &proto, &metric).expect("spread");
        assert!(
            (spread[0] - 0.04).abs() < 1e-6 && (spread[1] - 0.09).abs() < 1e-6,
            "{spread:?}"
        );
    }

    #[test]
    fn weighted_logits_weigh_each_axis_of_each_patch() {
        let t =
            |v: &[f32], r: usize, c: usize| Tensor::from_slice(v, (r, c), &Device::Cpu).expect("t");
        let e = t(&[1.0, 2.0, 0.0, -1.0], 2, 2);
        let p = t(&[0.0, 0.0, 1.0, 1.0], 2, 2);
        let ones = t(&[1.0; 4], 2, 2);
        let plain = embedded_logits(&e, &p)
            .and_then(|l| Ok(l.to_vec2::<f32>()?))
            .expect("plain");
        let same = weighted_logits(&e, &p, &ones)
            .and_then(|l| Ok(l.to_vec2::<f32>()?))
            .expect("ones");
        assert_eq!(plain, same);
        // Patch 0 weighs axis 1 by 0.5, patch 1 axis 0 by 3.
        let w = t(&[1.0, 0.5, 3.0, 1.0], 2, 2);
        let l = weighted_logits(&e, &p, &w)
            .and_then(|l| Ok(l.to_vec2::<f32>()?))
            .expect("weighted");
        // Pixel (1, 2): patch 0: 1 + 0.5 * 4 = 3; patch 1: 3 * 0 + 1 = 1.
        // Pixel (0, -1): patch 0: 0 + 0.5 * 1 = 0.5; patch 1: 3 * 1 + 4 = 7.
        assert_eq!(l, vec![vec![-3.0, -1.0], vec![-0.5, -7.0]]);
    }

    #[test]
    fn extra_scales_by_side_out_of_range_are_a_config_error_and_older_configs_have_none() {
        for (reference_px, up_to_px) in [(0, 1024), (4, 1024), (70_000, 80_000), (512, 256)] {
            let mut cfg = AnchorConfig::default();
            cfg.features.extra_scales_by_side = Some(crate::ExtraScalesBySide {
                reference_px,
                up_to_px,
            });
            let err = cfg.validate().expect_err("out of range").to_string();
            assert!(err.contains("extra_scales_by_side"), "{err}");
        }
        let mut cfg = AnchorConfig::default();
        cfg.features.extra_scales_by_side = Some(crate::ExtraScalesBySide {
            reference_px: 256,
            up_to_px: 256,
        });
        assert!(cfg.validate().is_ok());
        // A config written before the field reads as fixed fractions at every size, and one
        // without it writes none.
        let json = serde_json::to_value(AnchorConfig::default()).expect("json");
        assert!(json["features"].get("extra_scales_by_side").is_none());
        let old: AnchorConfig = serde_json::from_value(json).expect("an older config");
        assert_eq!(old.features.extra_scales_by_side, None);
    }

    #[test]
    fn a_spread_power_out_of_range_is_a_config_error_and_older_configs_have_none() {
        for bad in [-0.1, 2.5, f32::NAN] {
            let cfg = AnchorConfig {
                spread_power: bad,
                ..AnchorConfig::default()
            };
            let err = cfg.validate().expect_err("out of range").to_string();
            assert!(err.contains("spread_power"), "{err}");
        }
        let mut json = serde_json::to_value(AnchorConfig::default()).expect("json");
        json.as_object_mut().expect("object").remove("spread_power");
        let old: AnchorConfig = serde_json::from_value(json).expect("an older config");
        assert_eq!(old.spread_power, 0.0);
        assert_eq!(
            AnchorConfig::default().spread_power,
            RECOMMENDED_SPREAD_POWER
        );
    }

    #[test]
    fn init_is_diagonal_with_block_scales_and_config_round_trips() {
        let cfg = AnchorConfig {
            latent_dim: 2,
            init_scales: [3.0, 2.0, 1.0],
            ..AnchorConfig::default()
        };
        let net = AnchorNet::init(cfg.clone()).expect("init");
        let w = net.metric().to_vec2::<f32>().expect("metric");
        assert_eq!(w.len(), 8);
        assert_eq!((w[0][0], w[2][2], w[5][5], w[0][1]), (3.0, 2.0, 1.0, 0.0));
        let dir = tempfile::tempdir().expect("tmp");
        net.save(dir.path()).expect("save");
        let back = AnchorNet::load(dir.path()).expect("load");
        assert_eq!(back.config(), &cfg);
        assert_eq!(back.metric().to_vec2::<f32>().expect("metric"), w);
        assert!(AnchorNet::from_parts(
            cfg,
            Tensor::zeros((3, 3), DType::F32, &Device::Cpu).expect("z")
        )
        .is_err());
    }
}
