//! Fast group norm on NHWC tensors as a candle custom op, with input, scale and shift gradients.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{storage_slice, tensor, with_slice};

/// Group norm over NHWC `(n, h, w, c)`: arguments `(x, weight, bias)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct GroupNormOp {
    pub(super) groups: usize,
    pub(super) eps: f64,
}

/// Per-group mean and reciprocal standard deviation of one image `(h*w, c)`.
fn group_stats(x: &[f32], c: usize, groups: usize, eps: f64) -> Vec<(f32, f32)> {
    let cg = c / groups;
    let count = (x.len() / c * cg) as f64;
    (0..groups)
        .map(|gi| {
            let mut sum = 0f64;
            for px in x.chunks_exact(c) {
                sum += px[gi * cg..(gi + 1) * cg]
                    .iter()
                    .map(|&v| v as f64)
                    .sum::<f64>();
            }
            let mean = sum / count;
            let mut var = 0f64;
            for px in x.chunks_exact(c) {
                var += px[gi * cg..(gi + 1) * cg]
                    .iter()
                    .map(|&v| (v as f64 - mean).powi(2))
                    .sum::<f64>();
            }
            let rstd = 1.0 / (var / count + eps).sqrt();
            (mean as f32, rstd as f32)
        })
        .collect()
}

impl GroupNormOp {
    fn check(&self, x_dims: &[usize], param_len: usize) -> Result<(usize, usize)> {
        let &[n, h, w, c] = x_dims else {
            candle_core::bail!("group norm expects an NHWC input, got shape {x_dims:?}")
        };
        if c != param_len || self.groups == 0 || c % self.groups != 0 {
            candle_core::bail!(
                "group norm: input has {c} channels, weight has {param_len}, groups {}",
                self.groups
            )
        }
        Ok((n, h * w * c))
    }
}

impl GroupNormOp {
    /// The forward on raw NHWC data of shape `x_dims`.
    pub(super) fn forward_slice(
        &self,
        x: &[f32],
        x_dims: &[usize],
        gamma: &[f32],
        beta: &[f32],
    ) -> Result<Vec<f32>> {
        let c = gamma.len();
        let (_, image) = self.check(x_dims, c)?;
        if beta.len() != c || !x.len().is_multiple_of(image.max(1)) {
            candle_core::bail!("group norm: bias or input size does not fit {c} channels")
        }
        let cg = c / self.groups;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(image)
            .zip(x.par_chunks(image))
            .for_each(|(yi, xi)| {
                let stats = group_stats(xi, c, self.groups, self.eps);
                for (yp, xp) in yi.chunks_exact_mut(c).zip(xi.chunks_exact(c)) {
                    for ch in 0..c {
                        let (mean, rstd) = stats[ch / cg];
                        yp[ch] = (xp[ch] - mean) * rstd * gamma[ch] + beta[ch];
                    }
                }
            });
        Ok(y)
    }

    /// The backward on raw data: `(dx, dgamma, dbeta)` from the input `xs` (shape `x_dims`), the
    /// scale and the output gradient `dy`.
    pub(super) fn backward_slice(
        &self,
        xs: &[f32],
        x_dims: &[usize],
        gamma_v: &[f32],
        dy: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let c = gamma_v.len();
        let (_, image) = self.check(x_dims, c)?;
        if dy.len() != xs.len() {
            candle_core::bail!("group norm backward: gradient and input differ in size")
        }
        let (groups, eps) = (self.groups, self.eps);
        let cg = c / groups;
        let mut dx = vec![0f32; xs.len()];
        let zero = || (vec![0f64; c], vec![0f64; c]);
        let (dg, db) = dx
            .par_chunks_mut(image)
            .zip(xs.par_chunks(image).zip(dy.par_chunks(image)))
            .map(|(dxi, (xi, dyi))| {
                let stats = group_stats(xi, c, groups, eps);
                let count = (xi.len() / c * cg) as f64;
                // Per group: sum of dxhat and of dxhat * xhat (dxhat = dy * gamma).
                let mut s1 = vec![0f64; groups];
                let mut s2 = vec![0f64; groups];
                let (mut dg, mut db) = zero();
                for (xp, dp) in xi.chunks_exact(c).zip(dyi.chunks_exact(c)) {
                    for ch in 0..c {
                        let (mean, rstd) = stats[ch / cg];
                        let xhat = ((xp[ch] - mean) * rstd) as f64;
                        let d = dp[ch] as f64;
                        dg[ch] += d * xhat;
                        db[ch] += d;
                        let dxhat = d * gamma_v[ch] as f64;
                        s1[ch / cg] += dxhat;
                        s2[ch / cg] += dxhat * xhat;
                    }
                }
                for (dxp, (xp, dp)) in dxi
                    .chunks_exact_mut(c)
                    .zip(xi.chunks_exact(c).zip(dyi.chunks_exact(c)))
                {
                    for ch in 0..c {
                        let gi = ch / cg;
                        let (mean, rstd) = stats[gi];
                        let xhat = (xp[ch] - mean) * rstd;
                        let dxhat = dp[ch] * gamma_v[ch];
                        let m1 = (s1[gi] / count) as f32;
                        let m2 = (s2[gi] / count) as f32;
                        dxp[ch] = rstd * (dxhat - m1 - xhat * m2);
                    }
                }
                (dg, db)
            })
            .reduce(zero, |(mut a, mut ab), (b, bb)| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                ab.iter_mut().zip(&bb).for_each(|(x, y)| *x += y);
                (a, ab)
            });
        let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
        Ok((dx, to_f32(dg), to_f32(db)))
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "nhwc-group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (
            storage_slice(s1, l1)?,
            storage_slice(s2, l2)?,
            storage_slice(s3, l3)?,
        );
        let y = self.forward_slice(x, l1.dims(), gamma, beta)?;
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = gamma.dim(0)?;
        let gamma_v = crate::cpu::to_vec(gamma)?;
        let (dx, dgamma, dbeta) = with_slice(x, |xs| {
            with_slice(grad, |dy| self.backward_slice(xs, x.dims(), &gamma_v, dy))
        })???;
        Ok((
            Some(tensor(dx, x.dims())?),
            Some(tensor(dgamma, &[c])?),
            Some(tensor(dbeta, &[c])?),
        ))
    }
}
