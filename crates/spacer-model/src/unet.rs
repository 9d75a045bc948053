//! The latent conditional UNet `U` (NHWC): ResNet blocks with group norm and SiLU, cross-attention to the context on every level, self-attention where configured, skip connections.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::attention::{ContextTokens, CrossAttention, SelfAttention};
use crate::config::ModelConfig;
use spacer_nn::{silu, upsample_nearest2x, Conv2d, Conv2dConfig, Grad, GroupNorm};

fn conv3(vb: VarBuilder, i: usize, o: usize, stride: usize) -> Result<Conv2d> {
    Conv2d::new(
        vb,
        i,
        o,
        Conv2dConfig {
            kernel: 3,
            stride,
            padding: 1,
            bias: true,
        },
        Grad::Trainable,
    )
}

/// `GN, SiLU, conv3x3, GN, SiLU, conv3x3` plus a (1x1-projected where needed) skip.
#[derive(Debug, Clone)]
pub(crate) struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    skip: Option<Conv2d>,
    span: tracing::Span,
}

impl ResBlock {
    /// A block from `in_c` to `out_c` channels.
    pub(crate) fn new(vb: VarBuilder, in_c: usize, out_c: usize, groups: usize) -> Result<Self> {
        let skip = if in_c == out_c {
            None
        } else {
            Some(Conv2d::new(
                vb.pp("skip"),
                in_c,
                out_c,
                Conv2dConfig {
                    kernel: 1,
                    stride: 1,
                    padding: 0,
                    bias: true,
                },
                Grad::Trainable,
            )?)
        };
        Ok(Self {
            norm1: GroupNorm::new(vb.pp("norm1"), groups, in_c, 1e-5)?,
            conv1: conv3(vb.pp("conv1"), in_c, out_c, 1)?,
            norm2: GroupNorm::new(vb.pp("norm2"), groups, out_c, 1e-5)?,
            conv2: conv3(vb.pp("conv2"), out_c, out_c, 1)?,
            skip,
            span: tracing::span!(tracing::Level::TRACE, "resblock"),
        })
    }
}

impl Module for ResBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let _enter = self.span.enter();
        let h = self.conv1.forward(&silu(&self.norm1.forward(x)?)?)?;
        let h = self.conv2.forward(&silu(&self.norm2.forward(&h)?)?)?;
        let s = match &self.skip {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        h + s
    }
}

/// One UNet stage: a ResNet block, optional self-attention, cross-attention.
#[derive(Debug, Clone)]
struct Stage {
    res: ResBlock,
    self_attn: Option<SelfAttention>,
    cross: CrossAttention,
}

impl Stage {
    fn new(
        vb: VarBuilder,
        in_c: usize,
        out_c: usize,
        self_attn: bool,
        cfg: &ModelConfig,
    ) -> Result<Self> {
        Ok(Self {
            res: ResBlock::new(vb.pp("res"), in_c, out_c, cfg.groups)?,
            self_attn: if self_attn {
                Some(SelfAttention::new(
                    vb.pp("self_attn"),
                    out_c,
                    cfg.heads,
                    cfg.groups,
                )?)
            } else {
                None
            },
            cross: CrossAttention::new(
                vb.pp("cross"),
                out_c,
                cfg.context_dim,
                cfg.heads,
                cfg.groups,
                cfg.latent_matching,
            )?,
        })
    }

    fn forward(&self, x: &Tensor, ctx: &ContextTokens, sim: Option<&Tensor>) -> Result<Tensor> {
        let h = self.res.forward(x)?;
        let h = match &self.self_attn {
            Some(a) => a.forward(&h)?,
            None => h,
        };
        self.cross.forward(&h, ctx, sim)
    }
}

/// Unit vectors along the last axis (a zero vector stays zero).
fn unit(x: &Tensor) -> Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.affine(1.0, 1e-6)?;
    x.broadcast_div(&norm)
}

/// 2x2 average pooling of an NHWC map with even sides.
fn avg_pool2x(x: &Tensor) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.reshape((b, h / 2, 2, w / 2, 2, c))?.mean(4)?.mean(2)
}

/// The latent-matching cosines of every level, finest first: `(b, 1, h_l * w_l, tokens)` between
/// the image latents `z (b, h, w, c)`, average-pooled to the level, and the tokens' patch
/// latents `keys (b, tokens, c)`, both centred on the image's mean latent. Constant with respect
/// to the trainable weights (the latents are the frozen encoder's).
fn matching_similarities(z: &Tensor, keys: &Tensor, levels: usize) -> Result<Vec<Tensor>> {
    let (b, h, w, c) = z.dims4()?;
    let mu = z.reshape((b, h * w, c))?.mean_keepdim(1)?; // (b, 1, c)
    let keys_t = unit(&keys.broadcast_sub(&mu)?)?.t()?.contiguous()?; // (b, c, m)
    let mut out = Vec::with_capacity(levels);
    let mut zl = z.clone();
    for l in 0..levels {
        if l > 0 {
            zl = avg_pool2x(&zl)?;
        }
        let (_, hl, wl, _) = zl.dims4()?;
        let q = unit(&zl.reshape((b, hl * wl, c))?.broadcast_sub(&mu)?)?;
        out.push(q.matmul(&keys_t)?.unsqueeze(1)?.detach());
    }
    Ok(out)
}

/// The latent UNet: `(b, h, w, latent_channels)` image latents and context tokens to output
/// latents of the same shape (`h`, `w` multiples of `2^(levels - 1)`).
#[derive(Debug, Clone)]
pub(crate) struct LatentUnet {
    conv_in: Conv2d,
    down: Vec<Stage>,
    downsample: Vec<Conv2d>,
    mid: Stage,
    up: Vec<Stage>,
    upsample: Vec<Conv2d>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    span: tracing::Span,
}

impl LatentUnet {
    /// Builds the UNet described by `cfg`.
    pub(crate) fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let ch = &cfg.channels;
        let n = ch.len();
        let conv_in = conv3(vb.pp("conv_in"), cfg.latent_channels, ch[0], 1)?;
        let mut down = Vec::with_capacity(n);
        let mut downsample = Vec::with_capacity(n.saturating_sub(1));
        for l in 0..n {
            down.push(Stage::new(
                vb.pp(format!("down.{l}")),
                ch[l],
                ch[l],
                cfg.self_attention[l],
                cfg,
            )?);
            if l + 1 < n {
                downsample.push(conv3(
                    vb.pp(format!("downsample.{l}")),
                    ch[l],
                    ch[l + 1],
                    2,
                )?);
            }
        }
        let mid = Stage::new(vb.pp("mid"), ch[n - 1], ch[n - 1], true, cfg)?;
        let mut up = Vec::with_capacity(n);
        let mut upsample = Vec::with_capacity(n.saturating_sub(1));
        for l in 0..n {
            up.push(Stage::new(
                vb.pp(format!("up.{l}")),
                2 * ch[l],
                ch[l],
                cfg.self_attention[l],
                cfg,
            )?);
            if l > 0 {
                upsample.push(conv3(vb.pp(format!("upsample.{l}")), ch[l], ch[l - 1], 1)?);
            }
        }
        Ok(Self {
            conv_in,
            down,
            downsample,
            mid,
            up,
            upsample,
            norm_out: GroupNorm::new(vb.pp("norm_out"), cfg.groups, ch[0], 1e-5)?,
            conv_out: conv3(vb.pp("conv_out"), ch[0], cfg.latent_channels, 1)?,
            span: tracing::span!(tracing::Level::TRACE, "unet"),
        })
    }

    /// Output latents for image latents `x` and context `ctx`.
    pub(crate) fn forward(&self, x: &Tensor, ctx: &ContextTokens) -> Result<Tensor> {
        let _enter = self.span.enter();
        let n = self.down.len();
        let sims = match &ctx.match_keys {
            Some(keys) => Some(matching_similarities(x, keys, n)?),
            None => None,
        };
        let sim = |l: usize| sims.as_ref().map(|s| &s[l]);
        let mut h = self.conv_in.forward(x)?;
        let mut skips = Vec::with_capacity(n);
        for l in 0..n {
            h = self.down[l].forward(&h, ctx, sim(l))?;
            skips.push(h.clone());
            if l + 1 < n {
                h = self.downsample[l].forward(&h)?;
            }
        }
        h = self.mid.forward(&h, ctx, sim(n - 1))?;
        for l in (0..n).rev() {
            let skip = &skips[l];
            h = Tensor::cat(&[&h, skip], 3)?;
            h = self.up[l].forward(&h, ctx, sim(l))?;
            if l > 0 {
                h = self.upsample[l - 1].forward(&upsample_nearest2x(&h)?)?;
            }
        }
        self.conv_out.forward(&silu(&self.norm_out.forward(&h)?)?)
    }
}

/// The decoder-free head: `conv3x3 (latent -> hidden), SiLU, conv3x3 (hidden -> 1)` on the output
/// latents, then nearest upsampling by 8: `(b, h, w, c)` -> `(b, 8h, 8w)`.
#[derive(Debug, Clone)]
pub(crate) struct LightHead {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl LightHead {
    /// Builds the head.
    pub(crate) fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(Self {
            conv1: conv3(
                vb.pp("conv1"),
                cfg.latent_channels,
                cfg.light_head_channels,
                1,
            )?,
            conv2: conv3(vb.pp("conv2"), cfg.light_head_channels, 1, 1)?,
        })
    }

    /// Costmap `(b, 8h, 8w)` from output latents.
    pub(crate) fn forward(&self, latents: &Tensor) -> Result<Tensor> {
        let h = self.conv2.forward(&silu(&self.conv1.forward(latents)?)?)?;
        let h = upsample_nearest2x(&upsample_nearest2x(&upsample_nearest2x(&h)?)?)?;
        h.squeeze(3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};

    #[test]
    fn matching_scores_are_highest_for_the_patch_a_pixel_looks_like() -> Result<()> {
        let dev = Device::Cpu;
        // Two terrains with orthogonal latents: the left half of a 4x4 latent is `a`, the
        // right half `b`; tokens 0..2 show `a`, tokens 2..4 show `b` (slightly perturbed).
        let a: Vec<f32> = (0..8).map(|i| if i < 4 { 1.0 } else { 0.0 }).collect();
        let b: Vec<f32> = (0..8).map(|i| if i < 4 { 0.0 } else { 1.0 }).collect();
        let mut z: Vec<f32> = Vec::new();
        for _y in 0..4 {
            for x in 0..4 {
                z.extend_from_slice(if x < 2 { &a } else { &b });
            }
        }
        let z = Tensor::from_vec(z, (1, 4, 4, 8), &dev)?;
        let keys: Vec<f32> = [&a, &a, &b, &b]
            .iter()
            .enumerate()
            .flat_map(|(t, v)| v.iter().map(move |x| x + 0.01 * t as f32))
            .collect();
        let keys = Tensor::from_vec(keys, (1, 4, 8), &dev)?;
        let sims = matching_similarities(&z, &keys, 2)?;
        assert_eq!(sims[0].dims(), &[1, 1, 16, 4]);
        assert_eq!(sims[1].dims(), &[1, 1, 4, 4]);
        let fine = sims[0].i((0, 0))?.to_vec2::<f32>()?;
        for (p, row) in fine.iter().enumerate() {
            let left = p % 4 < 2;
            let (mine, theirs) = if left { (0, 2) } else { (2, 0) };
            assert!(row[mine] > 0.9 && row[theirs] < -0.9, "pixel {p}: {row:?}");
        }
        // The coarse level pools 2x2 cells: its columns are pure `a` then pure `b` again.
        let coarse = sims[1].i((0, 0))?.to_vec2::<f32>()?;
        assert!(coarse[0][0] > 0.9 && coarse[1][3] > 0.9, "{coarse:?}");
        Ok(())
    }
}
