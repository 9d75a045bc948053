//! AdamW with the same update as `candle_nn::AdamW`, but with its moments in the open so that a checkpoint can save and restore them (candle's fields are private), plus gradient accumulation and clipping.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::{Error, Result};

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWParams {
    /// beta1.
    pub beta1: f64,
    /// beta2.
    pub beta2: f64,
    /// epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

/// AdamW over named variables (sorted by name).
#[derive(Debug)]
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: u64,
    params: AdamWParams,
}

impl AdamW {
    /// A fresh optimiser (zero moments) over `vars`.
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            vars,
            m,
            v,
            t: 0,
            params,
        })
    }

    /// Steps taken.
    pub fn steps_taken(&self) -> u64 {
        self.t
    }

    /// One update with learning rate `lr` from per-variable gradients (aligned with the
    /// variables; `None`: the variable got no gradient and is left alone).
    pub fn step(&mut self, grads: &[Option<Tensor>], lr: f64) -> Result<()> {
        if grads.len() != self.vars.len() {
            return Err(Error::Input(format!(
                "{} gradients for {} variables",
                grads.len(),
                self.vars.len()
            )));
        }
        self.t += 1;
        let p = self.params;
        let t = i32::try_from(self.t).unwrap_or(i32::MAX);
        let scale_m = 1.0 / (1.0 - p.beta1.powi(t));
        let scale_v = 1.0 / (1.0 - p.beta2.powi(t));
        for (i, g) in grads.iter().enumerate() {
            let Some(g) = g else { continue };
            let theta = &self.vars[i].1;
            let next_m = ((&self.m[i] * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let next_v = ((&self.v[i] * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let decayed = (theta.as_tensor() * (1.0 - lr * p.weight_decay))?;
            let update = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
            theta.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = next_m;
            self.v[i] = next_v;
        }
        Ok(())
    }

    /// The state to checkpoint: `w.<name>` (f32 master weights), `m.<name>`, `v.<name>`.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, var)) in self.vars.iter().enumerate() {
            out.insert(format!("w.{name}"), var.as_tensor().clone());
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    /// Restores weights and moments saved by [`Self::state_tensors`] after `t` steps.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, t: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let get = |prefix: &str| {
                state.get(&format!("{prefix}.{name}")).ok_or_else(|| {
                    Error::Input(format!(
                        "optimizer state lacks {prefix}.{name}; the checkpoint is from another model"
                    ))
                })
            };
            let w = get("w")?;
            if w.dims() != var.dims() {
                return Err(Error::Input(format!(
                    "optimizer state {name} has shape {:?}, the model expects {:?}",
                    w.dims(),
                    var.dims()
                )));
            }
            var.set(w)?;
            self.m[i] = get("m")?.clone();
            self.v[i] = get("v")?.clone();
        }
        self.t = t;
        Ok(())
    }

    /// The variables, sorted by name.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }
}

/// Sums gradients over micro-batches.
#[derive(Debug)]
pub struct GradAccumulator {
    sums: Vec<Option<Tensor>>,
}

impl GradAccumulator {
    /// An empty accumulator for `n` variables.
    pub fn new(n: usize) -> Self {
        Self {
            sums: vec![None; n],
        }
    }

    /// Adds the gradients of `vars` found in `grads`.
    pub fn add(&mut self, vars: &[(String, Var)], grads: &GradStore) -> Result<()> {
        for (i, (_, var)) in vars.iter().enumerate() {
            if let Some(g) = grads.get(var.as_tensor()) {
                self.sums[i] = Some(match self.sums[i].take() {
                    Some(s) => (s + g)?,
                    None => g.clone(),
                });
            }
        }
        Ok(())
    }

    /// The summed gradients scaled by `scale`, clipped to global L2 norm `clip` (0: no clip);
    /// also returns the norm before clipping.
    pub fn finish(self, scale: f64, clip: f64) -> Result<(Vec<Option<Tensor>>, f64)> {
        let scaled = self
            .sums
            .into_iter()
            .map(|g| g.map(|g| g * scale).transpose())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut sq = 0f64;
        for g in scaled.iter().flatten() {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
        let norm = sq.sqrt();
        if clip > 0.0 && norm > clip {
            let f = clip / norm;
            let clipped = scaled
                .into_iter()
                .map(|g| g.map(|g| g * f).transpose())
                .collect::<candle_core::Result<Vec<_>>>()?;
            return Ok((clipped, norm));
        }
        Ok((scaled, norm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::Optimizer;

    #[test]
    fn matches_candle_adamw() -> Result<()> {
        let dev = Device::Cpu;
        let init = Tensor::new(&[0.5f32, -1.0, 2.0], &dev)?;
        let a = Var::from_tensor(&init)?;
        let b = Var::from_tensor(&init)?;
        let params = AdamWParams {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        };
        let mut ours = AdamW::new(vec![("x".into(), a.clone())], params)?;
        let mut theirs = candle_nn::AdamW::new(
            vec![b.clone()],
            candle_nn::ParamsAdamW {
                lr: 0.1,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                weight_decay: 0.01,
            },
        )?;
        for _ in 0..3 {
            let ga = a.as_tensor().sqr()?.sum_all()?.backward()?;
            let g = ga.get(a.as_tensor()).cloned();
            ours.step(&[g], 0.1)?;
            let gb = b.as_tensor().sqr()?.sum_all()?.backward()?;
            theirs.step(&gb)?;
        }
        let x = a.as_tensor().to_vec1::<f32>()?;
        let y = b.as_tensor().to_vec1::<f32>()?;
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < 1e-6, "{p} vs {q}");
        }
        let _ = DType::F32;
        Ok(())
    }
}
