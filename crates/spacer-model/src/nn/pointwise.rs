//! Fast elementwise and resampling ops on NHWC tensors: ReLU, SiLU, nearest 2x upsampling (backward: 2x2 sums).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::cpu::storage_slice;

/// Elements per parallel chunk of the elementwise ops.
const CHUNK: usize = 1 << 14;

/// `f(x)` elementwise, in parallel.
fn map1(x: &[f32], f: impl Fn(f32) -> f32 + Sync) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(y, x)| y.iter_mut().zip(x).for_each(|(y, &x)| *y = f(x)));
    y
}

/// `f(a, b)` elementwise, in parallel.
fn map2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    let mut y = vec![0f32; a.len()];
    y.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(y, (a, b))| {
            y.iter_mut()
                .zip(a.iter().zip(b))
                .for_each(|(y, (&a, &b))| *y = f(a, b))
        });
    y
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Which activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Activation {
    /// `max(x, 0)`.
    Relu,
    /// `x * sigmoid(x)`.
    Silu,
}

/// Forward of an activation; its backward runs [`ActivationBwd`] on `(grad, saved)` where the
/// saved tensor is the output for ReLU and the input for SiLU.
#[derive(Debug, Clone, Copy)]
pub(super) struct ActivationOp(pub(super) Activation);

/// Backward of [`ActivationOp`]: `(grad, saved) -> grad_in`.
#[derive(Debug, Clone, Copy)]
struct ActivationBwd(Activation);

impl CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        match self.0 {
            Activation::Relu => "fast-relu",
            Activation::Silu => "fast-silu",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = storage_slice(s, l)?;
        let y = match self.0 {
            Activation::Relu => map1(x, |v| v.max(0.0)),
            Activation::Silu => map1(x, |v| v * sigmoid(v)),
        };
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let saved = match self.0 {
            Activation::Relu => res,
            Activation::Silu => arg,
        };
        let g = grad
            .contiguous()?
            .apply_op2_no_bwd(&saved.contiguous()?, &ActivationBwd(self.0))?;
        Ok(Some(g))
    }
}

impl CustomOp2 for ActivationBwd {
    fn name(&self) -> &'static str {
        "fast-activation-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, saved) = (storage_slice(s1, l1)?, storage_slice(s2, l2)?);
        if g.len() != saved.len() {
            candle_core::bail!("activation backward: gradient and saved tensor differ in size")
        }
        let dx = match self.0 {
            Activation::Relu => map2(g, saved, |g, y| if y > 0.0 { g } else { 0.0 }),
            Activation::Silu => map2(g, saved, |g, x| {
                let s = sigmoid(x);
                g * s * (1.0 + x * (1.0 - s))
            }),
        };
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Nearest-neighbour 2x upsampling of NHWC; backward sums each 2x2 block of the gradient.
#[derive(Debug, Clone, Copy)]
pub(super) struct Upsample2x;

/// The 2x2-block sum `(n, 2h, 2w, c) -> (n, h, w, c)`.
#[derive(Debug, Clone, Copy)]
struct Down2Sum;

impl CustomOp1 for Upsample2x {
    fn name(&self) -> &'static str {
        "nhwc-upsample-nearest2x"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = l.shape().dims4()?;
        let x = storage_slice(s, l)?;
        let mut y = vec![0f32; n * 4 * h * w * c];
        // One output row (2w pixels) per chunk.
        y.par_chunks_mut(2 * w * c)
            .enumerate()
            .for_each(|(r, dst)| {
                let (b, oy) = (r / (2 * h), r % (2 * h));
                let src = &x[(b * h + oy / 2) * w * c..][..w * c];
                for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
                    px.copy_from_slice(&src[(ox / 2) * c..(ox / 2 + 1) * c]);
                }
            });
        Ok((CpuStorage::F32(y), Shape::from((n, 2 * h, 2 * w, c))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Down2Sum)?))
    }
}

impl CustomOp1 for Down2Sum {
    fn name(&self) -> &'static str {
        "nhwc-down2-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h2, w2, c) = l.shape().dims4()?;
        let (h, w) = (h2 / 2, w2 / 2);
        let g = storage_slice(s, l)?;
        let mut d = vec![0f32; n * h * w * c];
        d.par_chunks_mut(w * c).enumerate().for_each(|(r, dst)| {
            let (b, y) = (r / h, r % h);
            for dy in 0..2 {
                let src = &g[(b * h2 + 2 * y + dy) * w2 * c..][..w2 * c];
                for (x2, px) in src.chunks_exact(c).enumerate() {
                    let out = &mut dst[(x2 / 2) * c..(x2 / 2 + 1) * c];
                    out.iter_mut().zip(px).for_each(|(o, v)| *o += v);
                }
            }
        });
        Ok((CpuStorage::F32(d), Shape::from((n, h, w, c))))
    }
}
