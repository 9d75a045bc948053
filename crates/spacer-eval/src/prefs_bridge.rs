//! The evaluation's uses of spacer-prefs' model in one place: the context-level inverse for
//! terrain chains and the forward model. (A simulated operator becomes a `PreferenceContext`
//! in `clicks.rs`.)

use spacer_prefs::{
    infer_costs, BradleyTerry, InferenceConfig, Patch, ScaledPreference, MAX_CONTEXT_PAIRS,
};

use crate::error::{Error, Result};

/// Costs of `n` terrains (ids `0..n`) from `(preferred, other, strength)` pairs by the
/// context-level weighted least squares inverse of spacer-prefs (uniform weights), in cost
/// units, up to an additive constant.
pub(crate) fn infer_terrain_costs(
    pairs: &[(u32, u32, f32)],
    n: usize,
    bt: &BradleyTerry,
) -> Result<Vec<f64>> {
    // The inverse works on terrain ids only; the patches are placeholders.
    let prefs: Vec<ScaledPreference> = pairs
        .iter()
        .map(|&(a, b, s)| {
            ScaledPreference::new(Patch::rect(0, 0, 1, 1), Patch::rect(1, 0, 1, 1), s)
                .with_terrains(a, b)
        })
        .collect();
    let est =
        infer_costs(&prefs, bt, &InferenceConfig::default()).map_err(|source| Error::Prefs {
            what: "the context-level inverse failed",
            source,
        })?;
    if !est.is_connected() {
        return Err(Error::Config(format!(
            "the pairs leave the terrains in {} unconnected groups",
            est.components.len()
        )));
    }
    (0..n as u32)
        .map(|t| {
            est.cost_of(t)
                .ok_or_else(|| Error::Config(format!("terrain {t} appears in no pair")))
        })
        .collect()
}

/// Forward Bradley-Terry: the strength of a preference with cost gap `gap`, clamped to [0, 1].
pub(crate) fn strength_from_gap(bt: &BradleyTerry, gap: f32) -> f32 {
    bt.strength_from_gap(gap).clamp(0.0, 1.0)
}

/// The largest context spacer-prefs accepts.
pub(crate) fn max_context_pairs() -> usize {
    MAX_CONTEXT_PAIRS
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain_inverse_is_cumulative_gaps() {
        // On a chain (a tree) the least-squares inverse must reproduce every gap exactly.
        let bt = BradleyTerry { beta: 5.0 };
        let s = [0.3f32, 0.6, 0.1];
        let pairs: Vec<(u32, u32, f32)> = (0..3).map(|i| (i, i + 1, s[i as usize])).collect();
        let h = infer_terrain_costs(&pairs, 4, &bt).expect("chain");
        for i in 0..3 {
            let gap = h[i + 1] - h[i];
            let want = bt.gap_from_strength_f64(f64::from(s[i]));
            assert!((gap - want).abs() < 1e-9, "{gap} vs {want}");
        }
    }

    #[test]
    fn a_failed_inverse_keeps_the_prefs_error_as_its_source() {
        let bt = BradleyTerry { beta: 5.0 };
        let err = infer_terrain_costs(&[], 2, &bt).expect_err("no pairs");
        assert!(matches!(err, Error::Prefs { .. }), "{err:?}");
        assert!(std::error::Error::source(&err).is_some(), "{err}");
        assert!(err.to_string().contains("context-level inverse"), "{err}");
    }
}
