//! Evaluation metrics of predicted costmaps: the paper's min/max normalisation, costmap MAE, pair-ordering accuracy and Spearman correlation of strength and predicted gap.

use serde::{Deserialize, Serialize};

/// The paper's normalisation, the one rule every score of the project uses: maps the
/// prediction affinely so that its lowest and highest cost, over the pixels where both it and
/// the ground truth are finite, equal the ground truth's lowest and highest there.
///
/// Pixels where the ground truth is undefined (`NaN`, ignored classes) go through the same map.
/// A flat prediction carries no ordering: it becomes the middle of the ground truth's range.
/// With no finite ground truth at all the prediction is returned unchanged.
///
/// # Panics
/// When the two costmaps differ in length.
pub fn normalize_min_max(pred: &[f32], truth: &[f32]) -> Vec<f32> {
    assert_eq!(pred.len(), truth.len(), "costmaps of different sizes");
    let (mut pmin, mut pmax) = (f32::INFINITY, f32::NEG_INFINITY);
    let (mut tmin, mut tmax) = (f32::INFINITY, f32::NEG_INFINITY);
    for (&p, &t) in pred.iter().zip(truth) {
        if p.is_finite() && t.is_finite() {
            pmin = pmin.min(p);
            pmax = pmax.max(p);
            tmin = tmin.min(t);
            tmax = tmax.max(t);
        }
    }
    if !tmin.is_finite() {
        return pred.to_vec();
    }
    let range = pmax - pmin;
    pred.iter()
        .map(|&p| {
            if range > 1e-12 && p.is_finite() {
                tmin + (p - pmin) / range * (tmax - tmin)
            } else {
                0.5 * (tmin + tmax)
            }
        })
        .collect()
}

/// Mean of `costs` over the pixels whose label is `label`; `None` when there are none.
pub fn mask_mean(costs: &[f32], labels: &[u32], label: u32) -> Option<f64> {
    let mut sum = 0f64;
    let mut n = 0usize;
    for (&c, &l) in costs.iter().zip(labels) {
        if l == label {
            sum += f64::from(c);
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// Mean absolute error.
pub fn mae(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()).max(1);
    a.iter()
        .zip(b)
        .map(|(&x, &y)| f64::from((x - y).abs()))
        .sum::<f64>()
        / n as f64
}

/// Ranks from 1, ties get their average rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut out = vec![0f64; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            out[k] = r;
        }
        i = j + 1;
    }
    out
}

/// Spearman rank correlation (Pearson correlation of average ranks); `NaN` for fewer than two
/// points or a constant input.
pub(crate) fn spearman(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    if n < 2 {
        return f64::NAN;
    }
    let rx = ranks(&x[..n]);
    let ry = ranks(&y[..n]);
    let mx = rx.iter().sum::<f64>() / n as f64;
    let my = ry.iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0f64, 0f64, 0f64);
    for i in 0..n {
        let (a, b) = (rx[i] - mx, ry[i] - my);
        sxy += a * b;
        sxx += a * a;
        syy += b * b;
    }
    sxy / (sxx * syy).sqrt()
}

/// JSON writes NaN as `null`; read it back as NaN.
fn nan_from_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Accumulates the evaluation metrics over scenes.
#[derive(Debug, Clone, Default)]
pub struct MetricAccumulator {
    mae_sum: f64,
    mae_region_sum: f64,
    mae_region_norm_sum: f64,
    mae_flat_sum: f64,
    scenes: usize,
    correct: usize,
    ordered_pairs: usize,
    strengths: Vec<f64>,
    gaps: Vec<f64>,
    raw_gaps: Vec<f64>,
}

/// The evaluation metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    /// Scenes evaluated.
    pub scenes: usize,
    /// Pairs evaluated.
    pub pairs: usize,
    /// Mean over scenes of the costmap MAE after min/max normalisation.
    #[serde(deserialize_with = "nan_from_null")]
    pub mae: f64,
    /// Share of pairs with strength > 0 whose normalised predicted gap
    /// `mu_other - mu_preferred` is positive.
    #[serde(deserialize_with = "nan_from_null")]
    pub pair_accuracy: f64,
    /// Spearman correlation between strength and normalised predicted gap over all pairs
    /// (NaN, written as JSON `null`, when undefined: fewer than two pairs or constant gaps).
    #[serde(deserialize_with = "nan_from_null")]
    pub spearman: f64,
    /// Diagnostic: the MAE once every region of the normalised prediction is replaced by its
    /// mean. What is left is the error of the region levels; `mae` minus this is roughly what
    /// blur and noise inside the regions add.
    #[serde(default = "nan", deserialize_with = "nan_from_null")]
    pub mae_region_means: f64,
    /// Diagnostic: the MAE when the raw prediction is first replaced by its region means and then
    /// min/max normalised, so that stray pixels no longer set the normalisation's range.
    #[serde(default = "nan", deserialize_with = "nan_from_null")]
    pub mae_region_normalised: f64,
    /// Reference: the MAE of a flat costmap at each scene's mean true cost.
    #[serde(default = "nan", deserialize_with = "nan_from_null")]
    pub mae_flat: f64,
    /// Diagnostic: the Spearman correlation of strength and the gap of the raw (not normalised)
    /// prediction. Above `spearman` when each scene's normalisation scale, set by its extreme
    /// pixels, scatters the gaps.
    #[serde(default = "nan", deserialize_with = "nan_from_null")]
    pub spearman_raw: f64,
}

fn nan() -> f64 {
    f64::NAN
}

/// `costs` with every labelled region replaced by its mean.
fn region_means(costs: &[f32], labels: &[u32]) -> Vec<f32> {
    let mut sums: std::collections::BTreeMap<u32, (f64, usize)> = Default::default();
    for (&c, &l) in costs.iter().zip(labels) {
        let e = sums.entry(l).or_default();
        e.0 += f64::from(c);
        e.1 += 1;
    }
    labels
        .iter()
        .map(|l| {
            let (s, n) = sums[l];
            (s / n as f64) as f32
        })
        .collect()
}

impl MetricAccumulator {
    /// Adds one scene: raw predicted costmap, ground truth, labels and `(preferred label, other
    /// label, strength)` per pair.
    pub fn add_scene(
        &mut self,
        pred: &[f32],
        truth: &[f32],
        labels: &[u32],
        pairs: &[(u32, u32, f32)],
    ) {
        let norm = normalize_min_max(pred, truth);
        self.mae_sum += mae(&norm, truth);
        self.mae_region_sum += mae(&region_means(&norm, labels), truth);
        let levels = normalize_min_max(&region_means(pred, labels), truth);
        self.mae_region_norm_sum += mae(&levels, truth);
        let mean = truth.iter().map(|&v| f64::from(v)).sum::<f64>() / truth.len().max(1) as f64;
        self.mae_flat_sum += mae(&vec![mean as f32; truth.len()], truth);
        self.scenes += 1;
        for &(lp, lo, s) in pairs {
            let (Some(mp), Some(mo)) = (mask_mean(&norm, labels, lp), mask_mean(&norm, labels, lo))
            else {
                continue;
            };
            let raw = mask_mean(pred, labels, lo).zip(mask_mean(pred, labels, lp));
            self.raw_gaps.push(raw.map_or(f64::NAN, |(o, p)| o - p));
            let gap = mo - mp;
            if s > 1e-6 {
                self.ordered_pairs += 1;
                if gap > 0.0 {
                    self.correct += 1;
                }
            }
            self.strengths.push(f64::from(s));
            self.gaps.push(gap);
        }
    }

    /// The metrics so far.
    pub fn finish(&self) -> EvalMetrics {
        EvalMetrics {
            scenes: self.scenes,
            pairs: self.strengths.len(),
            mae: self.mae_sum / self.scenes.max(1) as f64,
            pair_accuracy: self.correct as f64 / self.ordered_pairs.max(1) as f64,
            spearman: spearman(&self.strengths, &self.gaps),
            mae_region_means: self.mae_region_sum / self.scenes.max(1) as f64,
            mae_region_normalised: self.mae_region_norm_sum / self.scenes.max(1) as f64,
            mae_flat: self.mae_flat_sum / self.scenes.max(1) as f64,
            spearman_raw: spearman(&self.strengths, &self.raw_gaps),
        }
    }
}

/// The context-only oracle: the cost of every label that the context's pairs alone imply
/// under the synthetic generator's prior, painted over the label map. It is the reference
/// for what any model can know about a scene's levels without looking at the truth.
///
/// The generator draws each region's cost independently and uniformly from [0, 1] (a grid of
/// 0.1 steps) and states each pair's gap exactly as its Bradley-Terry strength. So:
/// - the terrains joined by pairs (a connected component of the comparison graph) have known
///   relative costs ([`spacer_prefs::infer_costs`], least squares on the gaps), and only their
///   common offset is unknown; it is uniform over the offsets that keep all of them in [0, 1],
///   so the posterior mean puts the component's span in the middle of [0, 1];
/// - a label in no pair is unconstrained, and its posterior mean is 0.5.
///
/// `pairs` are `(preferred label, other label, strength)` as [`MetricAccumulator::add_scene`]
/// takes them; labels `u32::MAX` (a pair without terrain ids) are ignored. Errors when a
/// strength is invalid or `beta` is not a positive finite number.
pub fn context_oracle(
    labels: &[u32],
    pairs: &[(u32, u32, f32)],
    beta: f32,
) -> crate::Result<Vec<f32>> {
    let bt = spacer_prefs::BradleyTerry::new(beta)?;
    let known: Vec<spacer_prefs::ScaledPreference> = pairs
        .iter()
        .filter(|&&(p, o, _)| p != u32::MAX && o != u32::MAX)
        .map(|&(p, o, s)| {
            // The inverse reads only the terrain ids and strengths; the patches are unused.
            let at = spacer_prefs::Patch::rect(0, 0, 1, 1);
            spacer_prefs::ScaledPreference::new(at.clone(), at, s).with_terrains(p, o)
        })
        .collect();
    let mut level: std::collections::BTreeMap<u32, f64> = Default::default();
    if !known.is_empty() {
        let est = spacer_prefs::infer_costs(&known, &bt, &Default::default())?;
        for (ci, comp) in est.components.iter().enumerate() {
            let costs: Vec<(u32, f64)> = est
                .terrains
                .iter()
                .zip(&est.costs)
                .zip(&est.component_of)
                .filter(|(_, &c)| c == ci)
                .map(|((&t, &h), _)| (t, h))
                .collect();
            let lo = costs.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
            let hi = costs.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
            let shift = (1.0 - hi - lo) / 2.0;
            debug_assert_eq!(costs.len(), comp.len());
            for (t, h) in costs {
                level.insert(t, h + shift);
            }
        }
    }
    Ok(labels
        .iter()
        .map(|l| level.get(l).copied().unwrap_or(0.5) as f32)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_uses_average_ranks() {
        // By hand (what scipy.stats.spearmanr computes): average ranks [1, 2.5, 2.5, 4, 5] and
        // [2, 1, 3.5, 3.5, 5], Pearson of the ranks = 7.25 / 9.5.
        let r = spearman(&[1.0, 2.0, 2.0, 3.0, 5.0], &[2.0, 1.0, 4.0, 4.0, 9.0]);
        assert!((r - 7.25 / 9.5).abs() < 1e-12, "{r}");
    }

    #[test]
    fn normalisation_matches_extremes() {
        let n = normalize_min_max(&[2.0, 4.0, 3.0], &[0.1, 0.5, 0.9]);
        for (got, want) in n.iter().zip([0.1f32, 0.9, 0.5]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        let flat = normalize_min_max(&[1.0, 1.0], &[0.0, 1.0]);
        assert_eq!(flat, vec![0.5, 0.5]);
    }

    #[test]
    fn perfect_prediction_scores_perfectly() {
        let truth = [0.2f32, 0.2, 0.8, 0.8, 0.5, 0.5];
        let labels = [0u32, 0, 1, 1, 2, 2];
        let mut acc = MetricAccumulator::default();
        acc.add_scene(
            &truth,
            &truth,
            &labels,
            &[(0, 1, 0.9), (0, 2, 0.6), (2, 1, 0.6)],
        );
        let m = acc.finish();
        assert_eq!(m.pair_accuracy, 1.0);
        assert!(m.mae < 1e-7);
        assert!(m.mae_region_means < 1e-7);
        assert!(m.spearman > 0.8);
        assert!(m.mae_flat > 0.1);
    }

    #[test]
    fn region_means_remove_noise_inside_regions() {
        let truth = [0.0f32, 0.0, 0.5, 0.5, 1.0, 1.0];
        let labels = [0u32, 0, 1, 1, 2, 2];
        let mut acc = MetricAccumulator::default();
        // Noisy inside the middle region, with the right level on average.
        acc.add_scene(&[0.0, 0.0, 0.3, 0.7, 1.0, 1.0], &truth, &labels, &[]);
        let m = acc.finish();
        assert!((m.mae - 0.4 / 6.0).abs() < 1e-6, "{}", m.mae);
        assert!(m.mae_region_means < 1e-6, "{}", m.mae_region_means);
        assert!(
            m.mae_region_normalised < 1e-6,
            "{}",
            m.mae_region_normalised
        );
        assert!((m.mae_flat - 1.0 / 3.0).abs() < 1e-6, "{}", m.mae_flat);
    }

    #[test]
    fn a_stray_pixel_scatters_the_normalised_gaps_but_not_the_raw_ones() {
        let truth = [0.2f32, 0.2, 0.6, 0.6, 0.4, 0.4];
        let labels = [0u32, 0, 1, 1, 2, 2];
        let mut acc = MetricAccumulator::default();
        acc.add_scene(&truth, &truth, &labels, &[(0, 1, 0.9), (0, 2, 0.5)]);
        // Right region levels for the pair, one overshooting pixel in a region outside it.
        let stray = [0.2f32, 0.2, 0.6, 0.6, 0.4, 1.4];
        acc.add_scene(&stray, &truth, &labels, &[(0, 1, 0.95)]);
        let m = acc.finish();
        assert!(
            m.spearman < 0.0,
            "normalised gaps 0.4, 0.2, 0.13: {}",
            m.spearman
        );
        assert!(
            m.spearman_raw > 0.8,
            "raw gaps 0.4, 0.2, 0.4: {}",
            m.spearman_raw
        );
    }

    #[test]
    fn metrics_written_before_the_diagnostics_still_read() {
        let m: EvalMetrics = serde_json::from_str(
            r#"{"scenes":1,"pairs":0,"mae":0.1,"pair_accuracy":1.0,"spearman":null}"#,
        )
        .expect("an older eval.json");
        assert!(m.spearman.is_nan() && m.mae_region_means.is_nan() && m.mae_flat.is_nan());
        assert!(m.mae_region_normalised.is_nan() && m.spearman_raw.is_nan());
    }

    #[test]
    fn the_context_oracle_centres_each_component_and_leaves_the_rest_at_half() {
        // beta 5: labels 0 < 1 by a gap of 0.4, 2 < 3 by 0.2 (another component), 4 in no pair.
        let bt = spacer_prefs::BradleyTerry::new(5.0).expect("beta");
        let pairs = [
            (0, 1, bt.strength_from_gap(0.4)),
            (2, 3, bt.strength_from_gap(0.2)),
            (u32::MAX, 4, 0.5),
        ];
        let labels = [0u32, 1, 2, 3, 4, 4];
        let got = context_oracle(&labels, &pairs, 5.0).expect("oracle");
        for (g, want) in got.iter().zip([0.3f32, 0.7, 0.4, 0.6, 0.5, 0.5]) {
            assert!((g - want).abs() < 1e-4, "{got:?}");
        }
        // A chain keeps its gaps: 0 < 1 < 2 by 0.3 each spans 0.6, centred at 0.2..0.8.
        let chain = [
            (0, 1, bt.strength_from_gap(0.3)),
            (1, 2, bt.strength_from_gap(0.3)),
        ];
        let got = context_oracle(&[0, 1, 2], &chain, 5.0).expect("oracle");
        for (g, want) in got.iter().zip([0.2f32, 0.5, 0.8]) {
            assert!((g - want).abs() < 1e-4, "{got:?}");
        }
        assert!(context_oracle(&[0], &[(0, 1, 0.5)], 0.0).is_err());
        assert!(context_oracle(&[0], &[(0, 1, 1.5)], 5.0).is_err());
    }
}
