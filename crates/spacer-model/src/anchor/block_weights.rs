//! Inference-time weights of the metric's latent and colour blocks.
//!
//! The metric is learned on synthetic scenes, and one metric cannot serve every survey equally:
//! aerial tiles are told apart mostly by colour, off-road frames mostly by texture (the
//! latents). These multipliers re-balance the two blocks at inference without retraining. With
//! the latents averaged over the mirror (the shipped default) the validation images are best
//! served by the metric as trained, so the shipped checkpoint sets none (`docs/MODEL.md`).

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::features::FeatureLayout;
use crate::Result;

/// Multipliers of the metric's columns: a feature block's squared distance weighs by the
/// square of its multiplier.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlockWeights {
    /// Multiplier of every latent block's columns.
    pub latent: f32,
    /// Multiplier of the colour block's columns.
    pub colour: f32,
}

impl BlockWeights {
    /// Whether both multipliers are finite and in (0, 10].
    pub fn is_valid(&self) -> bool {
        [self.latent, self.colour]
            .iter()
            .all(|m| m.is_finite() && *m > 0.0 && *m <= 10.0)
    }

    /// `metric` `(dim, dim)` with its latent columns times `latent` and its colour columns
    /// times `colour`: the metric of features whose blocks are so scaled.
    pub(crate) fn apply(&self, metric: &Tensor, layout: FeatureLayout) -> Result<Tensor> {
        let dim = layout.dim();
        let mut s = vec![1f32; dim];
        for b in 0..layout.latent_blocks {
            s[layout.latent(b)].fill(self.latent);
        }
        s[layout.colour()].fill(self.colour);
        let s = Tensor::from_vec(s, (1, dim), &Device::Cpu)?;
        Ok(metric.broadcast_mul(&s)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weights_scale_only_their_blocks_columns() {
        let layout = FeatureLayout {
            latent_dim: 2,
            latent_blocks: 2,
            chroma: false,
        };
        let dim = layout.dim();
        let metric = Tensor::ones((dim, dim), candle_core::DType::F32, &Device::Cpu).expect("m");
        let w = BlockWeights {
            latent: 2.0,
            colour: 3.0,
        };
        let out = w
            .apply(&metric, layout)
            .and_then(|t| Ok(t.to_vec2::<f32>()?))
            .expect("apply");
        for row in &out {
            assert_eq!(&row[0..4], &[2.0; 4]);
            assert_eq!(&row[4..7], &[3.0; 3]);
            assert_eq!(&row[7..10], &[1.0; 3]);
        }
        assert!(w.is_valid());
        assert!(!BlockWeights {
            latent: 0.0,
            colour: 1.0
        }
        .is_valid());
        assert!(!BlockWeights {
            latent: 1.0,
            colour: f32::NAN
        }
        .is_valid());
    }
}
