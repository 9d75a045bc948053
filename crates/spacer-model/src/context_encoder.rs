//! The scaled preference context encoder `F_Xi`: patch latents of both sides and the strength embedding `alpha v_strong + (1 - alpha) v_weak`, concatenated channel-wise per patch position and projected to context tokens.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::attention::ContextTokens;
use crate::config::{ContextLayout, ModelConfig};

/// Additive attention bias of padded tokens.
const MASKED: f32 = -1e9;

/// A batch of encoded contexts, padded to the longest one.
#[derive(Debug, Clone)]
pub struct ContextBatch {
    /// Latents of the preferred patches, `(batch, pairs, p, p, latent_channels)`.
    pub preferred: Tensor,
    /// Latents of the other patches, same shape.
    pub other: Tensor,
    /// Strengths in [0, 1], `(batch, pairs)` (0 on padding).
    pub strengths: Tensor,
    /// Number of real pairs of each batch element (the rest is padding).
    pub lengths: Vec<usize>,
}

impl ContextBatch {
    /// Pads per-scene contexts into one batch. Each entry holds, per pair, the preferred and
    /// other patch latents (`(p, p, c)` each) and the strength.
    pub fn from_pairs(scenes: &[Vec<(Tensor, Tensor, f32)>], device: &Device) -> Result<Self> {
        let Some(first) = scenes.iter().flat_map(|s| s.first()).next() else {
            candle_core::bail!("a context batch needs at least one pair")
        };
        let zero = first.0.zeros_like()?;
        let k_max = scenes.iter().map(Vec::len).max().unwrap_or(0);
        let mut pref = Vec::with_capacity(scenes.len() * k_max);
        let mut other = Vec::with_capacity(scenes.len() * k_max);
        let mut strengths = Vec::with_capacity(scenes.len() * k_max);
        for scene in scenes {
            for i in 0..k_max {
                match scene.get(i) {
                    Some((p, o, s)) => {
                        pref.push(p.clone());
                        other.push(o.clone());
                        strengths.push(*s);
                    }
                    None => {
                        pref.push(zero.clone());
                        other.push(zero.clone());
                        strengths.push(0.0);
                    }
                }
            }
        }
        let (p, _, c) = zero.dims3()?;
        let b = scenes.len();
        Ok(Self {
            preferred: Tensor::stack(&pref, 0)?.reshape((b, k_max, p, p, c))?,
            other: Tensor::stack(&other, 0)?.reshape((b, k_max, p, p, c))?,
            strengths: Tensor::from_vec(strengths, (b, k_max), device)?,
            lengths: scenes.iter().map(Vec::len).collect(),
        })
    }
}

/// `F_Xi`: one token per patch position and pair.
#[derive(Debug, Clone)]
pub(crate) struct ContextEncoder {
    v_strong: Tensor,
    v_weak: Tensor,
    proj: Linear,
    /// Side embeddings `(preferred, other)` of [`ContextLayout::Side`].
    sides: Option<(Tensor, Tensor)>,
    /// Whether the tokens carry their patches' mean latents ([`ModelConfig::latent_matching`]).
    latent_matching: bool,
    span: tracing::Span,
}

impl ContextEncoder {
    /// Builds the encoder (`v_strong`, `v_weak` of width `strength_dim`, a linear projection of
    /// `2 * latent_channels + strength_dim` to `context_dim`).
    pub(crate) fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let (width, sides) = match cfg.context_layout {
            ContextLayout::Pair => (2 * cfg.latent_channels + cfg.strength_dim, None),
            ContextLayout::Side => (
                cfg.latent_channels + cfg.strength_dim,
                Some((
                    vb.get_with_hints(cfg.context_dim, "side_preferred", init)?,
                    vb.get_with_hints(cfg.context_dim, "side_other", init)?,
                )),
            ),
        };
        Ok(Self {
            v_strong: vb.get_with_hints(cfg.strength_dim, "v_strong", init)?,
            v_weak: vb.get_with_hints(cfg.strength_dim, "v_weak", init)?,
            proj: candle_nn::linear(width, cfg.context_dim, vb.pp("proj"))?,
            sides,
            latent_matching: cfg.latent_matching,
            span: tracing::span!(tracing::Level::TRACE, "context_encoder"),
        })
    }

    /// The strength embedding `alpha v_strong + (1 - alpha) v_weak` of `alpha (n,)`: `(n, dim)`.
    pub(crate) fn strength_embedding(&self, alpha: &Tensor) -> Result<Tensor> {
        let a = alpha.unsqueeze(1)?;
        let one_minus = a.affine(-1.0, 1.0)?;
        a.broadcast_mul(&self.v_strong.unsqueeze(0)?)?
            .broadcast_add(&one_minus.broadcast_mul(&self.v_weak.unsqueeze(0)?)?)
    }

    /// Context tokens `(batch, pairs * p * p, context_dim)` (twice as many for
    /// [`ContextLayout::Side`]: the preferred side's, then the other side's) and their
    /// key-padding mask.
    pub(crate) fn forward(&self, ctx: &ContextBatch) -> Result<ContextTokens> {
        let _enter = self.span.enter();
        let (b, k, p, _, c) = ctx.preferred.dims5()?;
        let n_tok = k * p * p;
        let pref = ctx.preferred.reshape((b, n_tok, c))?;
        let other = ctx.other.reshape((b, n_tok, c))?;
        let emb = self.strength_embedding(&ctx.strengths.flatten_all()?)?; // (b*k, e)
        let e = emb.dim(1)?;
        let emb = emb
            .reshape((b, k, 1, e))?
            .broadcast_as((b, k, p * p, e))?
            .reshape((b, n_tok, e))?;
        let (tokens, copies) = match &self.sides {
            None => (
                self.proj
                    .forward(&Tensor::cat(&[&pref, &other, &emb], 2)?)?,
                1,
            ),
            Some((side_pref, side_other)) => {
                let tp = self
                    .proj
                    .forward(&Tensor::cat(&[&pref, &emb], 2)?)?
                    .broadcast_add(side_pref)?;
                let to = self
                    .proj
                    .forward(&Tensor::cat(&[&other, &emb], 2)?)?
                    .broadcast_add(side_other)?;
                (Tensor::cat(&[&tp, &to], 1)?, 2)
            }
        };
        let mut bias = Vec::with_capacity(b * n_tok * copies);
        for &len in &ctx.lengths {
            for _ in 0..copies {
                for i in 0..k {
                    let v = if i < len { 0.0 } else { MASKED };
                    bias.extend(std::iter::repeat_n(v, p * p));
                }
            }
        }
        let mask_bias = Tensor::from_vec(bias, (b, 1, 1, n_tok * copies), ctx.preferred.device())?
            .to_dtype(DType::F32)?;
        let match_keys = if self.latent_matching {
            // Each token's key is its patch's mean latent, in the token order above.
            let mean = |t: &Tensor| -> Result<Tensor> {
                t.reshape((b, k, p * p, c))?
                    .mean_keepdim(2)?
                    .broadcast_as((b, k, p * p, c))?
                    .reshape((b, n_tok, c))
            };
            Some(Tensor::cat(
                &[&mean(&ctx.preferred)?, &mean(&ctx.other)?],
                1,
            )?)
        } else {
            None
        };
        Ok(ContextTokens {
            tokens,
            mask_bias,
            match_keys,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamStore;
    use candle_core::IndexOp;

    #[test]
    fn strength_embedding_interpolates() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = ModelConfig::default();
        let store = ParamStore::new(1);
        let enc = ContextEncoder::new(store.var_builder(&dev), &cfg)?;
        let e = enc.strength_embedding(&Tensor::new(&[0f32, 1.0, 0.5], &dev)?)?;
        let rows = e.to_vec2::<f32>()?;
        for ((mid, weak), strong) in rows[2].iter().zip(&rows[0]).zip(&rows[1]) {
            assert!((mid - 0.5 * (weak + strong)).abs() < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn side_layout_gives_each_side_its_own_masked_tokens() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = ModelConfig {
            context_layout: ContextLayout::Side,
            ..ModelConfig::default()
        };
        let store = ParamStore::new(2);
        let enc = ContextEncoder::new(store.var_builder(&dev), &cfg)?;
        let lat = |v: f64| Tensor::ones((4, 4, 32), DType::F32, &dev)? * v;
        let scenes = vec![
            vec![(lat(1.0)?, lat(-1.0)?, 0.3)],
            vec![(lat(0.5)?, lat(2.0)?, 0.1), (lat(1.0)?, lat(-1.0)?, 0.9)],
        ];
        let batch = ContextBatch::from_pairs(&scenes, &dev)?;
        let t = enc.forward(&batch)?;
        assert_eq!(t.tokens.dims(), &[2, 64, cfg.context_dim]);
        let m = t.mask_bias.flatten_all()?.to_vec1::<f32>()?;
        // Scene 0 has one pair of two: per side, 16 real tokens then 16 padded ones.
        assert_eq!(
            (m[15], m[16], m[32 + 15], m[32 + 16]),
            (0.0, MASKED, 0.0, MASKED)
        );
        assert!(m[64..].iter().all(|&v| v == 0.0));
        // Latent matching keys: each token carries its own patch's mean latent.
        let keys = t.match_keys.as_ref().expect("matching is on by default");
        assert_eq!(keys.dims(), &[2, 64, 32]);
        let k = keys.i((1, .., 0))?.to_vec1::<f32>()?;
        assert_eq!((k[0], k[16], k[32], k[48]), (0.5, 1.0, 2.0, -1.0));
        // Swapping the sides of a pair changes its tokens (the side embeddings differ).
        let swapped = ContextBatch::from_pairs(&[vec![(lat(-1.0)?, lat(1.0)?, 0.3)]], &dev)?;
        let a = enc.forward(&ContextBatch::from_pairs(&scenes[..1], &dev)?)?;
        let b = enc.forward(&swapped)?;
        let d = (a.tokens - b.tokens)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d > 1e-3, "side embeddings had no effect ({d})");
        Ok(())
    }

    #[test]
    fn tokens_and_mask_have_the_padded_shape() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = ModelConfig {
            context_layout: ContextLayout::Pair,
            latent_matching: false,
            ..ModelConfig::default()
        };
        let store = ParamStore::new(1);
        let enc = ContextEncoder::new(store.var_builder(&dev), &cfg)?;
        let lat = || Tensor::zeros((4, 4, 32), DType::F32, &dev);
        let scenes = vec![
            vec![(lat()?, lat()?, 0.3)],
            vec![(lat()?, lat()?, 0.1), (lat()?, lat()?, 0.9)],
        ];
        let batch = ContextBatch::from_pairs(&scenes, &dev)?;
        let t = enc.forward(&batch)?;
        assert_eq!(t.tokens.dims(), &[2, 32, cfg.context_dim]);
        let m = t.mask_bias.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(m[15], 0.0);
        assert_eq!(m[16], MASKED);
        assert_eq!(m[32 + 31], 0.0);
        Ok(())
    }
}
