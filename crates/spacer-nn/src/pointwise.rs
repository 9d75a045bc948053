//! Fast elementwise and resampling ops on NHWC tensors: ReLU, SiLU, nearest 2x upsampling (backward: 2x2 sums), as candle ops and on raw slices.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::storage_slice;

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
        let y = upsample2x_slice(storage_slice(s, l)?, [n, h, w, c]);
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
        let d = down2_sum_slice(storage_slice(s, l)?, [n, h2, w2, c]);
        Ok((CpuStorage::F32(d), Shape::from((n, h2 / 2, w2 / 2, c))))
    }
}

/// Nearest 2x upsampling of NHWC data of shape `[n, h, w, c]` (to `[n, 2h, 2w, c]`).
pub(super) fn upsample2x_slice(x: &[f32], [n, h, w, c]: [usize; 4]) -> Vec<f32> {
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
    y
}

/// The 2x2-block sums of NHWC data of shape `[n, 2h, 2w, c]` (to `[n, h, w, c]`): the backward
/// of [`upsample2x_slice`].
pub(super) fn down2_sum_slice(g: &[f32], [n, h2, w2, c]: [usize; 4]) -> Vec<f32> {
    let (h, w) = (h2 / 2, w2 / 2);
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
    d
}

/// ReLU in place; returns which outputs are positive, one bit per element (bit `i % 64` of
/// word `i / 64`), all the backward needs.
pub(super) fn relu_in_place(x: &mut [f32]) -> Vec<u64> {
    let mut mask = vec![0u64; x.len().div_ceil(64)];
    let simd = avx512();
    mask.par_chunks_mut(CHUNK / 64)
        .zip(x.par_chunks_mut(CHUNK))
        .for_each(|(m, x)| {
            for (word, xs) in m.iter_mut().zip(x.chunks_mut(64)) {
                *word = match xs.len() {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX-512F is present (checked once above) and `xs` holds exactly
                    // 64 floats, the four vectors the kernel reads and writes.
                    64 if simd => unsafe { avx512::relu64(xs) },
                    _ => relu_word(xs),
                };
            }
        });
    mask
}

/// [`relu_in_place`] on up to 64 values: their mask word.
fn relu_word(xs: &mut [f32]) -> u64 {
    let mut bits = 0u64;
    for (i, v) in xs.iter_mut().enumerate() {
        if *v > 0.0 {
            bits |= 1 << i;
        } else {
            *v = 0.0;
        }
    }
    bits
}

/// The ReLU backward in place: zeroes `dy` where [`relu_in_place`]'s mask is clear.
pub(super) fn relu_grad_in_place(dy: &mut [f32], mask: &[u64]) {
    let simd = avx512();
    dy.par_chunks_mut(CHUNK)
        .zip(mask.par_chunks(CHUNK / 64))
        .for_each(|(d, m)| {
            for (ds, &bits) in d.chunks_mut(64).zip(m) {
                match ds.len() {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX-512F is present (checked once above) and `ds` holds exactly
                    // 64 floats.
                    64 if simd => unsafe { avx512::mask64(ds, bits) },
                    _ => {
                        for (i, v) in ds.iter_mut().enumerate() {
                            if bits & (1 << i) == 0 {
                                *v = 0.0;
                            }
                        }
                    }
                }
            }
        });
}

/// Whether the AVX-512 versions of the mask kernels can run.
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// ReLU of 64 floats in place and their positive-mask word.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and `xs.len() == 64`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn relu64(xs: &mut [f32]) -> u64 {
        debug_assert_eq!(xs.len(), 64);
        let mut bits = 0u64;
        let zero = _mm512_setzero_ps();
        for v in 0..4 {
            // SAFETY: `16 * v + 16 <= 64 = xs.len()`; unaligned load and store.
            unsafe {
                let p = xs.as_mut_ptr().add(16 * v);
                let x = _mm512_loadu_ps(p);
                let m = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, zero);
                _mm512_storeu_ps(p, _mm512_maskz_mov_ps(m, x));
                bits |= u64::from(m) << (16 * v);
            }
        }
        bits
    }

    /// Zeroes the 64 floats of `ds` whose bit in `bits` is clear.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and `ds.len() == 64`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn mask64(ds: &mut [f32], bits: u64) {
        debug_assert_eq!(ds.len(), 64);
        for v in 0..4 {
            // SAFETY: `16 * v + 16 <= 64 = ds.len()`; unaligned load and store.
            unsafe {
                let p = ds.as_mut_ptr().add(16 * v);
                let m = (bits >> (16 * v)) as u16;
                _mm512_storeu_ps(p, _mm512_maskz_mov_ps(m, _mm512_loadu_ps(p)));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relu_masks_match_the_scalar_definition() {
        // Odd length (a ragged last word), NaN, signed zeros and both signs.
        let x: Vec<f32> = (0..300)
            .map(|i| match i % 7 {
                0 => f32::NAN,
                1 => -0.0,
                2 => 0.0,
                _ => ((i * 37) % 23) as f32 - 11.5,
            })
            .collect();
        let mut y = x.clone();
        let mask = relu_in_place(&mut y);
        for (i, (&a, &b)) in x.iter().zip(&y).enumerate() {
            let pos = a > 0.0;
            assert_eq!(mask[i / 64] >> (i % 64) & 1 == 1, pos, "mask bit {i}");
            assert_eq!(
                b.to_bits(),
                if pos { a } else { 0.0 }.to_bits(),
                "value {i}"
            );
        }
        let mut g = vec![1.5f32; x.len()];
        relu_grad_in_place(&mut g, &mask);
        for (i, (&a, &gi)) in x.iter().zip(&g).enumerate() {
            assert_eq!(gi, if a > 0.0 { 1.5 } else { 0.0 }, "gradient {i}");
        }
    }
}
