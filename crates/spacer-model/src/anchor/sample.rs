//! A synthetic training scene reduced to what the anchored metric sees, and the loss on it.

use candle_core::{Device, Tensor};
use image::RgbImage;
use rand::Rng;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::{infer_costs, BradleyTerry, InferenceConfig, Patch, PreferenceContext};

use super::features::{describe, FeatureConfig};
use super::net::{patch_logits, TerrainGroups};
use crate::nearest_patch::{encode_image, unit_costs, ContextNodes, LatentGrid};
use crate::{Error, Result};

/// One training scene reduced to what the metric sees: sampled pixels' features and true
/// terrains, the context patches' mean features, and the terrains' Bradley-Terry costs.
#[derive(Debug, Clone)]
pub struct AnchorSample {
    /// Sampled pixels' features, `pixels x dim`, row-major.
    feats: Vec<f32>,
    /// Each sampled pixel's terrain, as an index into the groups' terrains.
    labels: Vec<u32>,
    /// The context patches' mean features, `patches x dim`.
    protos: Vec<f32>,
    /// The patches grouped by terrain.
    groups: TerrainGroups,
    /// The [0, 1] cost of each terrain of the groups.
    costs: Vec<f32>,
    /// Feature dimension.
    dim: usize,
}

impl AnchorSample {
    /// Reduces a scene: `labels` holds each pixel's terrain id (row-major, the image's size),
    /// the context's patches must be rectangles in the image with terrain ids, and `pixels`
    /// pixels whose terrain is in the context are drawn with `rng`. With `mirror_latents` the
    /// latents are averaged with the mirrored scene's, as [`crate::AnchorConfig::mirrors_latents`]
    /// says inference does.
    ///
    /// `None` when the context names fewer than two terrains or fewer than `pixels / 4` pixels
    /// belong to its terrains (the scene teaches the metric nothing).
    #[allow(clippy::too_many_arguments)]
    pub fn from_scene(
        vae: &TinyAutoencoder,
        image: &RgbImage,
        context: &PreferenceContext,
        labels: &[u32],
        bt: &BradleyTerry,
        features: &FeatureConfig,
        mirror_latents: bool,
        pixels: usize,
        rng: &mut impl Rng,
    ) -> Result<Option<Self>> {
        let (w, h) = image.dimensions();
        if labels.len() != w as usize * h as usize {
            return Err(Error::Input(format!(
                "a training scene of {w}x{h} pixels has {} labels; give one per pixel",
                labels.len()
            )));
        }
        let latents = encode_image(vae, image)?;
        LatentGrid::covering(&latents, image.dimensions())?;
        let (feats, _) = describe(vae, image, &latents, features, None, mirror_latents)?;
        let nodes = ContextNodes::of(context);
        let estimate = infer_costs(&nodes.terrain_pairs, bt, &InferenceConfig::default())?;
        let unit = unit_costs(&estimate.terrains, &estimate.costs);
        let groups = TerrainGroups::of(&nodes.patch_terrain);
        let mut protos = Vec::new();
        for patch in &nodes.patches {
            let Patch::Rect {
                x,
                y,
                width,
                height,
            } = patch
            else {
                return Err(Error::Input(
                    "anchored training needs scene patches (patch_source \"scene\")".into(),
                ));
            };
            protos.extend(feats.rect_mean(
                *x as usize,
                *y as usize,
                *width as usize,
                *height as usize,
            ));
        }
        let costs: Vec<f32> = groups
            .terrains
            .iter()
            .map(|t| unit.get(t).copied().unwrap_or(0.5))
            .collect();
        let eligible: Vec<(usize, u32)> = labels
            .iter()
            .enumerate()
            .filter_map(|(p, &l)| groups.index_of(l).map(|k| (p, k as u32)))
            .collect();
        if groups.terrains.len() < 2 || eligible.len() < pixels / 4 {
            return Ok(None);
        }
        let dim = feats.layout().dim();
        let mut sample_feats = Vec::with_capacity(pixels * dim);
        let mut sample_labels = Vec::with_capacity(pixels);
        for _ in 0..pixels {
            let (p, k) = eligible[rng.gen_range(0..eligible.len())];
            sample_feats.extend(feats.pixel(p));
            sample_labels.push(k);
        }
        Ok(Some(Self {
            feats: sample_feats,
            labels: sample_labels,
            protos,
            groups,
            costs,
            dim,
        }))
    }

    /// Feature dimension of the sample.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The loss under `metric` (`dim x dim`): `(ce_weight * CE + cost_weight * |E[cost] -
    /// cost|, CE, cost error)`, where CE is the cross-entropy of the sampled pixels' terrain
    /// assignment and the cost error the mean absolute error of their expected cost.
    pub fn loss(
        &self,
        metric: &Tensor,
        ce_weight: f64,
        cost_weight: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = Device::Cpu;
        let n = self.labels.len();
        let x = Tensor::from_slice(&self.feats, (n, self.dim), &dev)?;
        let protos =
            Tensor::from_slice(&self.protos, (self.protos.len() / self.dim, self.dim), &dev)?;
        let logits = self
            .groups
            .terrain_logits(&patch_logits(&x, &protos, metric)?)?;
        let logp = candle_nn::ops::log_softmax(&logits, 1)?;
        let labels = Tensor::from_slice(&self.labels, n, &dev)?;
        let ce = logp.gather(&labels.unsqueeze(1)?, 1)?.mean_all()?.neg()?;
        let k = self.costs.len();
        let costs = Tensor::from_slice(&self.costs, (k, 1), &dev)?;
        let expected = logp.exp()?.matmul(&costs)?.squeeze(1)?;
        let truth: Vec<f32> = self
            .labels
            .iter()
            .map(|&l| self.costs[l as usize])
            .collect();
        let truth = Tensor::from_vec(truth, n, &dev)?;
        let cost_err = (expected - truth)?.abs()?.mean_all()?;
        let total = ((&ce * ce_weight)? + (&cost_err * cost_weight)?)?;
        Ok((total, ce, cost_err))
    }
}
