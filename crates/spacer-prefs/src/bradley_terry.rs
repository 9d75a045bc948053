//! The Bradley-Terry model linking a preference strength to a cost gap, with a scale `beta`.
//!
//! Forward: `strength = 2 * sigmoid(beta * gap) - 1 = tanh(beta * gap / 2)` where
//! `gap = h_other - h_preferred`. Inverse: `gap = logit((strength + 1) / 2) / beta
//! = 2 * atanh(strength) / beta`. The paper uses `beta = 1`; see `docs/PREFERENCES.md` for why
//! the shipped model uses a larger beta.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The paper's scale: `strength = 2 * sigmoid(gap) - 1`.
pub const PAPER_BETA: f32 = 1.0;

/// Strengths are clamped into `[-MAX_STRENGTH, MAX_STRENGTH]` before inversion, because the gap
/// is infinite at strength 1. At beta = 1 the largest gap is `2 * atanh(1 - 1e-6) = 14.51`.
pub const MAX_STRENGTH: f64 = 1.0 - 1e-6;

/// The Bradley-Terry model with scale `beta` (`Default`: the paper's `beta = 1`).
///
/// Callers should take `beta` from their config rather than rely on the default: a model
/// trained with one beta must be queried with the same beta.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BradleyTerry {
    /// Scale of the cost gap inside the sigmoid; finite and > 0.
    pub beta: f32,
}

impl Default for BradleyTerry {
    fn default() -> Self {
        Self { beta: PAPER_BETA }
    }
}

impl BradleyTerry {
    /// A model with scale `beta`, which must be finite and > 0.
    pub fn new(beta: f32) -> Result<Self> {
        let model = Self { beta };
        model.validate()?;
        Ok(model)
    }

    /// Checks that `beta` is finite and > 0.
    pub fn validate(&self) -> Result<()> {
        if self.beta.is_finite() && self.beta > 0.0 {
            Ok(())
        } else {
            Err(Error::InvalidBeta { beta: self.beta })
        }
    }

    /// Forward model: the strength of the preference for the cheaper side given
    /// `gap = h_other - h_preferred`; `2 * sigmoid(beta * gap) - 1`, in (-1, 1)
    /// (negative when `preferred` is in fact the dearer side). NaN in, NaN out.
    pub fn strength_from_gap(&self, gap: f32) -> f32 {
        self.strength_from_gap_f64(f64::from(gap)) as f32
    }

    /// [`Self::strength_from_gap`] in double precision.
    pub fn strength_from_gap_f64(&self, gap: f64) -> f64 {
        (f64::from(self.beta) * gap * 0.5).tanh()
    }

    /// Inverse model: the cost gap `h_other - h_preferred` that a strength asks for;
    /// `logit((strength + 1) / 2) / beta = 2 * atanh(strength) / beta`.
    ///
    /// The strength is first clamped into `[-MAX_STRENGTH, MAX_STRENGTH]` (the gap is infinite
    /// at 1), so the result is at most [`Self::max_gap`] in magnitude. NaN in, NaN out.
    pub fn gap_from_strength(&self, strength: f32) -> f32 {
        self.gap_from_strength_f64(f64::from(strength)) as f32
    }

    /// [`Self::gap_from_strength`] in double precision.
    pub fn gap_from_strength_f64(&self, strength: f64) -> f64 {
        let clamped = strength.clamp(-MAX_STRENGTH, MAX_STRENGTH);
        2.0 * clamped.atanh() / f64::from(self.beta)
    }

    /// The largest gap the inverse returns: `2 * atanh(MAX_STRENGTH) / beta`.
    pub fn max_gap(&self) -> f32 {
        self.gap_from_strength_f64(MAX_STRENGTH) as f32
    }

    /// The strength whose gap equals `gap` (for example, the strongest preference that still
    /// fits a cost range of width 1 is `strength_limit_for_gap(1.0)`: 0.462 at beta = 1,
    /// 0.987 at beta = 5).
    pub fn strength_limit_for_gap(&self, gap: f32) -> f32 {
        self.strength_from_gap(gap)
    }

    /// Strength from the means of a costmap over the two sides' masks (the loss's and the data
    /// curation's view): `strength_from_gap(mu_other - mu_preferred)`.
    pub fn strength_from_mask_means(&self, mu_preferred: f32, mu_other: f32) -> f32 {
        self.strength_from_gap_f64(f64::from(mu_other) - f64::from(mu_preferred)) as f32
    }

    /// The paper's dataset-curation formula (Sec. "Data Curation"), in its softmax form:
    /// `alpha = 2 * exp(b * mu_other) / (exp(b * mu_preferred) + exp(b * mu_other)) - 1`
    /// with `b = beta` (the paper writes it for `beta = 1`). Evaluated stably (the larger
    /// exponent is subtracted first); equal to [`Self::strength_from_mask_means`].
    pub fn curation_strength(&self, mu_preferred: f32, mu_other: f32) -> f32 {
        let beta = f64::from(self.beta);
        let a = beta * f64::from(mu_preferred);
        let b = beta * f64::from(mu_other);
        let top = a.max(b);
        let exp_pref = (a - top).exp();
        let exp_other = (b - top).exp();
        (2.0 * exp_other / (exp_pref + exp_other) - 1.0) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_constants() {
        let paper = BradleyTerry::default();
        assert!((paper.strength_limit_for_gap(1.0) - 0.462_117_16).abs() < 1e-6);
        let shipped = BradleyTerry { beta: 5.0 };
        assert!((shipped.strength_limit_for_gap(1.0) - 0.986_614_3).abs() < 1e-6);
        assert!((paper.max_gap() - 14.508_658).abs() < 1e-3);
    }

    #[test]
    fn inverse_is_two_atanh() {
        let bt = BradleyTerry::default();
        for s in [0.0f32, 0.1, 0.5, 0.9] {
            let logit = ((f64::from(s) + 1.0) / 2.0 / (1.0 - (f64::from(s) + 1.0) / 2.0)).ln();
            assert!((f64::from(bt.gap_from_strength(s)) - logit).abs() < 1e-5);
        }
    }

    #[test]
    fn clamp_at_one_is_finite() {
        let bt = BradleyTerry { beta: 5.0 };
        let gap = bt.gap_from_strength(1.0);
        assert!(gap.is_finite());
        assert_eq!(gap, bt.max_gap());
        assert_eq!(bt.gap_from_strength(-1.0), -bt.max_gap());
        assert!(bt.gap_from_strength(f32::NAN).is_nan());
    }

    #[test]
    fn beta_is_validated() {
        assert!(BradleyTerry::new(0.0).is_err());
        assert!(BradleyTerry::new(-1.0).is_err());
        assert!(BradleyTerry::new(f32::NAN).is_err());
        assert!(BradleyTerry::new(f32::INFINITY).is_err());
        assert!(BradleyTerry::new(5.0).is_ok());
    }
}
