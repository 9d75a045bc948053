//! Multi-head attention blocks on NHWC feature maps: self-attention over pixels and cross-attention to the context tokens (with a key-padding mask).

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, Linear, VarBuilder};

use crate::config::MATCH_SCALE_INIT;
use spacer_nn::{silu, GroupNorm};

/// Context tokens with their additive key mask.
#[derive(Debug, Clone)]
pub(crate) struct ContextTokens {
    /// `(batch, tokens, context_dim)`.
    pub tokens: Tensor,
    /// `(batch, 1, 1, tokens)`: 0 for real tokens, a large negative number for padding.
    pub mask_bias: Tensor,
    /// Mean frozen-encoder latent of each token's patch, `(batch, tokens, latent_channels)`,
    /// for [`crate::ModelConfig::latent_matching`].
    pub match_keys: Option<Tensor>,
}

/// Scaled dot-product attention of `q (b, h, n, d)` over `k, v (b, h, m, d)`, with additive
/// biases broadcast to `(b, h, n, m)`.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, biases: &[&Tensor]) -> Result<Tensor> {
    let d = q.dim(D::Minus1)?;
    let scale = 1.0 / (d as f64).sqrt();
    let mut scores = (q.matmul(&k.t()?.contiguous()?)? * scale)?;
    for b in biases {
        scores = scores.broadcast_add(b)?;
    }
    // Not `candle_nn::ops::softmax_last_dim`: that op has no backward (candle applies it with
    // `apply_op1_no_bwd`), so no gradient would reach the query and key projections or the
    // latent-matching scales. This one is built from differentiable ops.
    let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
    weights.matmul(v)
}

/// `(b, n, heads * d)` -> `(b, heads, n, d)`.
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    x.reshape((b, n, heads, c / heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// `(b, heads, n, d)` -> `(b, n, heads * d)`.
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b, n, h * d))
}

/// Residual self-attention over the pixels of an NHWC map: `x + O(attn(GN(x)))`.
#[derive(Debug, Clone)]
pub(crate) struct SelfAttention {
    norm: GroupNorm,
    qkv: Linear,
    out: Linear,
    heads: usize,
    span: tracing::Span,
}

impl SelfAttention {
    /// Builds the block for `channels` channels.
    pub(crate) fn new(
        vb: VarBuilder,
        channels: usize,
        heads: usize,
        groups: usize,
    ) -> Result<Self> {
        Ok(Self {
            norm: GroupNorm::new(vb.pp("norm"), groups, channels, 1e-5)?,
            qkv: candle_nn::linear(channels, 3 * channels, vb.pp("qkv"))?,
            out: candle_nn::linear(channels, channels, vb.pp("out"))?,
            heads,
            span: tracing::span!(tracing::Level::TRACE, "self_attention"),
        })
    }
}

impl Module for SelfAttention {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let _enter = self.span.enter();
        let (b, h, w, c) = x.dims4()?;
        let t = self.norm.forward(x)?.reshape((b, h * w, c))?;
        let qkv = self.qkv.forward(&t)?;
        let q = split_heads(&qkv.narrow(2, 0, c)?, self.heads)?;
        let k = split_heads(&qkv.narrow(2, c, c)?, self.heads)?;
        let v = split_heads(&qkv.narrow(2, 2 * c, c)?, self.heads)?;
        let a = merge_heads(&attend(&q, &k, &v, &[])?)?;
        let o = self.out.forward(&a)?.reshape((b, h, w, c))?;
        x + o
    }
}

/// Residual cross-attention from the pixels of an NHWC map to the context tokens, followed by
/// a residual pointwise MLP: `y = x + O(attn(GN(x), ctx))`, `y + MLP(GN(y))`.
#[derive(Debug, Clone)]
pub(crate) struct CrossAttention {
    norm: GroupNorm,
    q: Linear,
    kv: Linear,
    out: Linear,
    mlp_norm: GroupNorm,
    mlp_in: Linear,
    mlp_out: Linear,
    /// Per-head scale `(1, heads, 1, 1)` of the latent-matching scores, when enabled.
    match_scale: Option<Tensor>,
    heads: usize,
    span: tracing::Span,
}

impl CrossAttention {
    /// Builds the block for `channels` channels attending to tokens of width `context_dim`;
    /// `latent_matching` adds the learned per-head scale of the matching scores.
    pub(crate) fn new(
        vb: VarBuilder,
        channels: usize,
        context_dim: usize,
        heads: usize,
        groups: usize,
        latent_matching: bool,
    ) -> Result<Self> {
        let match_scale = if latent_matching {
            Some(
                vb.get_with_hints(heads, "match_scale", Init::Const(MATCH_SCALE_INIT))?
                    .reshape((1, heads, 1, 1))?,
            )
        } else {
            None
        };
        Ok(Self {
            match_scale,
            norm: GroupNorm::new(vb.pp("norm"), groups, channels, 1e-5)?,
            q: candle_nn::linear(channels, channels, vb.pp("q"))?,
            kv: candle_nn::linear(context_dim, 2 * channels, vb.pp("kv"))?,
            out: candle_nn::linear(channels, channels, vb.pp("out"))?,
            mlp_norm: GroupNorm::new(vb.pp("mlp_norm"), groups, channels, 1e-5)?,
            mlp_in: candle_nn::linear(channels, 2 * channels, vb.pp("mlp_in"))?,
            mlp_out: candle_nn::linear(2 * channels, channels, vb.pp("mlp_out"))?,
            heads,
            span: tracing::span!(tracing::Level::TRACE, "cross_attention"),
        })
    }

    /// Applies the block to `x (b, h, w, c)` with the context `ctx`; `similarity (b, 1, h*w,
    /// tokens)` is the latent-matching cosine of every pixel and token (used when the block was
    /// built with latent matching, and then required).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        ctx: &ContextTokens,
        similarity: Option<&Tensor>,
    ) -> Result<Tensor> {
        let _enter = self.span.enter();
        let (b, h, w, c) = x.dims4()?;
        let t = self.norm.forward(x)?.reshape((b, h * w, c))?;
        let q = split_heads(&self.q.forward(&t)?, self.heads)?;
        let kv = self.kv.forward(&ctx.tokens)?;
        let k = split_heads(&kv.narrow(2, 0, c)?, self.heads)?;
        let v = split_heads(&kv.narrow(2, c, c)?, self.heads)?;
        let matching = match (&self.match_scale, similarity) {
            (Some(scale), Some(sim)) => Some(sim.broadcast_mul(scale)?),
            (Some(_), None) => {
                candle_core::bail!(
                    "this cross-attention block matches latents but got no similarity"
                )
            }
            (None, _) => None,
        };
        let mut biases = vec![&ctx.mask_bias];
        biases.extend(matching.as_ref());
        let a = merge_heads(&attend(&q, &k, &v, &biases)?)?;
        let y = (x + self.out.forward(&a)?.reshape((b, h, w, c))?)?;
        let m = self.mlp_norm.forward(&y)?.reshape((b, h * w, c))?;
        let m = self
            .mlp_out
            .forward(&silu(&self.mlp_in.forward(&m)?)?)?
            .reshape((b, h, w, c))?;
        y + m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamStore;
    use candle_core::{DType, Device};

    #[test]
    fn gradients_reach_queries_keys_and_matching_scales() -> Result<()> {
        let dev = Device::Cpu;
        let store = ParamStore::new(5);
        let block = CrossAttention::new(store.var_builder(&dev).pp("x"), 8, 6, 2, 4, true)?;
        let x = Tensor::randn(0f32, 1.0, (1, 2, 2, 8), &dev)?;
        let ctx = ContextTokens {
            tokens: Tensor::randn(0f32, 1.0, (1, 3, 6), &dev)?,
            mask_bias: Tensor::zeros((1, 1, 1, 3), DType::F32, &dev)?,
            match_keys: None,
        };
        let sim = Tensor::randn(0f32, 1.0, (1, 1, 4, 3), &dev)?;
        let target = Tensor::randn(0f32, 1.0, (1, 2, 2, 8), &dev)?;
        let loss = (block.forward(&x, &ctx, Some(&sim))? - target)?
            .sqr()?
            .sum_all()?;
        let grads = loss.backward()?;
        let mut checked = 0;
        for (name, var) in store.named() {
            if ["x.q.weight", "x.kv.weight", "x.match_scale"].contains(&name.as_str()) {
                checked += 1;
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("no gradient for {name}"));
                let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
                assert!(norm > 1e-12, "zero gradient for {name}");
            }
        }
        assert_eq!(checked, 3, "parameter names changed");
        Ok(())
    }

    #[test]
    fn padded_tokens_do_not_change_the_output() -> Result<()> {
        let dev = Device::Cpu;
        let store = ParamStore::new(3);
        let block = CrossAttention::new(store.var_builder(&dev).pp("x"), 8, 6, 2, 4, false)?;
        let x = Tensor::randn(0f32, 1.0, (1, 2, 2, 8), &dev)?;
        let real = Tensor::randn(0f32, 1.0, (1, 3, 6), &dev)?;
        let junk = Tensor::randn(0f32, 5.0, (1, 2, 6), &dev)?;
        let short = ContextTokens {
            tokens: real.clone(),
            mask_bias: Tensor::zeros((1, 1, 1, 3), DType::F32, &dev)?,
            match_keys: None,
        };
        let mask = Tensor::new(&[0f32, 0.0, 0.0, -1e9, -1e9], &dev)?.reshape((1, 1, 1, 5))?;
        let padded = ContextTokens {
            tokens: Tensor::cat(&[&real, &junk], 1)?,
            mask_bias: mask,
            match_keys: None,
        };
        let a = block
            .forward(&x, &short, None)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let b = block
            .forward(&x, &padded, None)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-5, "{p} vs {q}");
        }
        Ok(())
    }
}
