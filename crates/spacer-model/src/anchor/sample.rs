//! A synthetic training scene reduced to what the anchored metric sees, and the loss on it.

use candle_core::{Device, Tensor};
use image::RgbImage;
use rand::Rng;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::{infer_costs, BradleyTerry, InferenceConfig, Patch, PreferenceContext};

use super::features::mean_rows;
use super::features::{describe, FeatureConfig};
use super::net::{
    metric_spreads_of, patch_logits, spread_weights_of, weighted_logits, TerrainGroups,
};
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
    /// Each patch's covariance of its pixels' features about its mean, `patches x dim x dim`
    /// (empty when the sample was built without them): what the per-patch kernel widths of
    /// [`crate::AnchorConfig::spread_power`] are computed from under any metric.
    patch_cov: Vec<f32>,
    /// Feature dimension.
    dim: usize,
}

impl AnchorSample {
    /// Reduces a scene: `labels` holds each pixel's terrain id (row-major, the image's size),
    /// the context's patches must be rectangles in the image with terrain ids, and `pixels`
    /// pixels whose terrain is in the context are drawn with `rng`. With `mirror_latents` the
    /// latents are averaged with the mirrored scene's, as [`crate::AnchorConfig::mirrors_latents`]
    /// says inference does. With `patch_spreads` each patch's feature covariance is kept too, so
    /// that [`AnchorSample::loss`] can weigh the distances by per-patch kernel widths.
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
        patch_spreads: bool,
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
        let mut patch_cov = Vec::new();
        let dim = feats.layout().dim();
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
            let rows =
                feats.rect_clipped(*x as usize, *y as usize, *width as usize, *height as usize);
            let mean = mean_rows(&rows, dim);
            if patch_spreads {
                patch_cov.extend(covariance(&rows, &mean));
            }
            protos.extend(mean);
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
            patch_cov,
            dim,
        }))
    }

    /// Feature dimension of the sample.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The loss under `metric` (`dim x dim`): `(ce_weight * CE + cost_weight * |E[cost] -
    /// cost|, CE, cost error)`, where CE is the cross-entropy of the sampled pixels' terrain
    /// assignment and the cost error the mean absolute error of their expected cost. With a
    /// `spread_power` above 0 the assignment weighs each patch's distances by its kernel widths
    /// under `metric`, as inference does with [`crate::AnchorConfig::spread_power`]
    /// (differentiable through the widths); that needs a sample built with `patch_spreads`.
    pub fn loss(
        &self,
        metric: &Tensor,
        ce_weight: f64,
        cost_weight: f64,
        spread_power: f32,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = Device::Cpu;
        let n = self.labels.len();
        let k = self.protos.len() / self.dim;
        let x = Tensor::from_slice(&self.feats, (n, self.dim), &dev)?;
        let protos = Tensor::from_slice(&self.protos, (k, self.dim), &dev)?;
        let patch = if spread_power == 0.0 {
            patch_logits(&x, &protos, metric)?
        } else {
            if self.patch_cov.len() != k * self.dim * self.dim {
                return Err(Error::Input(
                    "a loss with per-patch kernel widths needs samples built with patch_spreads"
                        .into(),
                ));
            }
            let cov = Tensor::from_slice(&self.patch_cov, (k, self.dim, self.dim), &dev)?;
            let widths = spread_weights_of(&metric_spreads_of(&cov, metric)?, spread_power)?;
            weighted_logits(
                &x.matmul(&metric.t()?)?,
                &protos.matmul(&metric.t()?)?,
                &widths,
            )?
        };
        let logits = self.groups.terrain_logits(&patch)?;
        let logp = candle_nn::ops::log_softmax(&logits, 1)?;
        let labels = Tensor::from_slice(&self.labels, n, &dev)?;
        let ce = logp.gather(&labels.unsqueeze(1)?, 1)?.mean_all()?.neg()?;
        let costs = Tensor::from_slice(&self.costs, (self.costs.len(), 1), &dev)?;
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

/// The covariance of `rows` (row-major, `mean.len()` columns) about `mean`, divided by the row
/// count: `dim x dim`, row-major. `W C W^T`'s diagonal is then the mean of `(W (x - mean))_d^2`
/// over the rows, the spread [`crate::AnchorConfig::spread_power`] weighs by.
fn covariance(rows: &[f32], mean: &[f32]) -> Vec<f32> {
    let dim = mean.len();
    let n = rows.len() / dim;
    let mut acc = vec![0f64; dim * dim];
    let mut centred = vec![0f64; dim];
    for row in rows.chunks_exact(dim) {
        for ((c, &v), &m) in centred.iter_mut().zip(row).zip(mean) {
            *c = f64::from(v) - f64::from(m);
        }
        for (i, &ci) in centred.iter().enumerate() {
            for (a, &cj) in acc[i * dim..(i + 1) * dim].iter_mut().zip(&centred) {
                *a += ci * cj;
            }
        }
    }
    acc.iter().map(|&a| (a / n.max(1) as f64) as f32).collect()
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::anchor::net::{metric_spreads, spread_weights};

    fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
    }

    /// Three patches of different sizes and spreads, as rows of `dim` features.
    fn patches(rng: &mut ChaCha8Rng, dim: usize) -> Vec<Vec<f32>> {
        [(12, 0.2f32), (30, 1.0), (7, 3.0)]
            .iter()
            .map(|&(n, scale)| random(rng, n * dim).iter().map(|v| v * scale).collect())
            .collect()
    }

    #[test]
    fn kernel_widths_from_the_covariances_are_the_ones_inference_takes_from_the_pixels() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (dim, out) = (6, 4);
        let metric = Tensor::from_vec(random(&mut rng, out * dim), (out, dim), &Device::Cpu)
            .expect("metric");
        let rows = patches(&mut rng, dim);
        let mut cov = Vec::new();
        let mut from_pixels = Vec::new();
        for r in &rows {
            let mean = mean_rows(r, dim);
            cov.extend(covariance(r, &mean));
            from_pixels.push(metric_spreads(r, &mean, &metric).expect("spreads"));
        }
        let cov = Tensor::from_vec(cov, (rows.len(), dim, dim), &Device::Cpu).expect("cov");
        let spreads = metric_spreads_of(&cov, &metric).expect("spreads of");
        for (got, want) in spreads
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("vec")
            .iter()
            .zip(from_pixels.concat())
        {
            assert!(
                (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
        for power in [0.25f32, 1.0] {
            let got = spread_weights_of(&spreads, power)
                .expect("weights")
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("weights as a vector");
            let want = spread_weights(&from_pixels, power);
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-4 * w.max(1.0),
                    "power {power}: {g} vs {w}"
                );
            }
            // The patches differ in spread by far more than the rounding, so the weights do too.
            assert!(want.iter().any(|w| (w - 1.0).abs() > 0.1), "{want:?}");
        }
    }

    fn sample(rng: &mut ChaCha8Rng, with_cov: bool) -> AnchorSample {
        let dim = 5;
        let rows = patches(rng, dim);
        let mut protos = Vec::new();
        let mut patch_cov = Vec::new();
        for r in &rows {
            let mean = mean_rows(r, dim);
            if with_cov {
                patch_cov.extend(covariance(r, &mean));
            }
            protos.extend(mean);
        }
        let n = 40;
        AnchorSample {
            feats: random(rng, n * dim),
            labels: (0..n).map(|i| (i % 2) as u32).collect(),
            protos,
            groups: TerrainGroups::of(&[0, 1, 1]),
            costs: vec![0.0, 1.0],
            patch_cov,
            dim,
        }
    }

    #[test]
    fn the_loss_with_kernel_widths_differs_from_the_plain_one_and_has_a_gradient() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let s = sample(&mut rng, true);
        let metric = candle_core::Var::from_tensor(
            &Tensor::from_vec(random(&mut rng, 25), (5, 5), &Device::Cpu).expect("metric"),
        )
        .expect("var");
        let plain = s.loss(metric.as_tensor(), 1.0, 4.0, 0.0).expect("plain").0;
        let (wide, _, _) = s.loss(metric.as_tensor(), 1.0, 4.0, 0.5).expect("widths");
        let (a, b) = (
            plain.to_scalar::<f32>().expect("a"),
            wide.to_scalar::<f32>().expect("b"),
        );
        assert!(
            a.is_finite() && b.is_finite() && (a - b).abs() > 1e-3,
            "{a} vs {b}"
        );
        let grads = wide.backward().expect("backward");
        let g = grads
            .get(metric.as_tensor())
            .expect("a gradient for the metric")
            .abs()
            .and_then(|t| t.sum_all())
            .and_then(|t| t.to_scalar::<f32>())
            .expect("sum");
        assert!(g.is_finite() && g > 0.0, "{g}");
    }

    #[test]
    fn a_loss_with_kernel_widths_on_a_sample_without_covariances_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let s = sample(&mut rng, false);
        let metric = Tensor::eye(5, candle_core::DType::F32, &Device::Cpu).expect("eye");
        assert!(s.loss(&metric, 1.0, 4.0, 0.0).is_ok());
        let err = s
            .loss(&metric, 1.0, 4.0, 0.25)
            .expect_err("no covariances")
            .to_string();
        assert!(err.contains("patch_spreads"), "{err}");
    }
}
