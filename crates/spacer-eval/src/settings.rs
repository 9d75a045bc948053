//! Preference settings: orderings with the strengths of their adjacent pairs (the fixed ones of
//! a set's `preferences.json`, and seeded random ones per image), and the ground-truth class
//! costs they imply.

use image::GrayImage;
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::legend::{Legend, IGNORE_LABEL};
use crate::prefs_bridge;

/// Strengths of the adjacent pairs of an ordering for Q1, cycled over the pairs. Chosen inside
/// the range of strengths the synthetic training data contains (see `docs/EVAL.md`), unequal so
/// that the costs are not simply evenly spaced.
pub(crate) const Q1_STRENGTHS: [f32; 6] = [0.45, 0.20, 0.60, 0.30, 0.50, 0.25];

/// The strength of every other adjacent pair while one pair is swept (Q2 and the sweep figure).
pub(crate) const SWEEP_BASE_STRENGTH: f32 = 0.40;

/// The strengths of the swept pair (the first two classes of the ordering) in Q2.
pub(crate) const Q2_SWEEP_STRENGTHS: [f32; 3] = [0.10, 0.50, 0.90];

/// The strengths of the swept pair in the strength-sweep figure.
pub(crate) const FIGURE_SWEEP_STRENGTHS: [f32; 5] = [0.05, 0.25, 0.50, 0.75, 0.95];

/// A total ordering over class names, lowest cost (most preferred) first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Ordering {
    /// `P1`, `P2`, ... as in `preferences.json`; `R1`, `R2`, ... for random orderings.
    pub name: String,
    /// Class names, most preferred first.
    pub classes: Vec<String>,
}

/// An ordering plus the strength of each adjacent pair.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PreferenceSetting {
    /// A short label (`P1`, `P1/s=0.05`, `R`).
    pub label: String,
    /// The ordering.
    pub ordering: Ordering,
    /// `strengths[i]` is the strength of `classes[i]` preferred to `classes[i + 1]`.
    pub strengths: Vec<f32>,
}

/// The ground-truth costs of a setting for every class of the ordering.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ClassCosts {
    /// Class ids, in the ordering's order (most preferred first).
    pub class_ids: Vec<u8>,
    /// Bradley-Terry costs from the context-level inverse, before mapping (first class at 0).
    pub raw: Vec<f64>,
    /// The costs mapped to [0, 1] (the ground truth).
    pub unit: Vec<f32>,
}

impl ClassCosts {
    /// The [0, 1] cost of a class, `None` for a class outside the ordering.
    pub(crate) fn unit_cost(&self, class_id: u8) -> Option<f32> {
        self.class_ids
            .iter()
            .position(|&c| c == class_id)
            .map(|i| self.unit[i])
    }

    /// The raw Bradley-Terry cost of a class.
    pub(crate) fn raw_cost(&self, class_id: u8) -> Option<f64> {
        self.class_ids
            .iter()
            .position(|&c| c == class_id)
            .map(|i| self.raw[i])
    }

    /// A lookup table from class id to [0, 1] cost (`NaN` outside the ordering).
    pub(crate) fn lut(&self) -> [f32; 256] {
        let mut lut = [f32::NAN; 256];
        for (i, &c) in self.class_ids.iter().enumerate() {
            lut[c as usize] = self.unit[i];
        }
        lut
    }
}

impl PreferenceSetting {
    /// The Q1 setting of an ordering: [`Q1_STRENGTHS`] cycled over the adjacent pairs.
    pub(crate) fn q1(ordering: &Ordering) -> Self {
        let n = ordering.classes.len().saturating_sub(1);
        PreferenceSetting {
            label: ordering.name.clone(),
            ordering: ordering.clone(),
            strengths: (0..n)
                .map(|i| Q1_STRENGTHS[i % Q1_STRENGTHS.len()])
                .collect(),
        }
    }

    /// A sweep setting: the first pair at `strength`, every other pair at
    /// [`SWEEP_BASE_STRENGTH`].
    pub(crate) fn sweep(ordering: &Ordering, strength: f32) -> Self {
        let n = ordering.classes.len().saturating_sub(1);
        let mut strengths = vec![SWEEP_BASE_STRENGTH; n];
        if let Some(s) = strengths.first_mut() {
            *s = strength;
        }
        PreferenceSetting {
            label: format!("{}/s={strength:.2}", ordering.name),
            ordering: ordering.clone(),
            strengths,
        }
    }

    /// The ground-truth class costs: the context over the ordering's adjacent pairs, inverted by
    /// spacer-prefs' context-level Bradley-Terry inverse and mapped to [0, 1].
    pub(crate) fn class_costs(
        &self,
        legend: &Legend,
        bt: &spacer_prefs::BradleyTerry,
    ) -> Result<ClassCosts> {
        let bad = |reason: String| Error::Setting {
            setting: self.label.clone(),
            reason,
        };
        if self.ordering.classes.len() < 2 {
            return Err(bad("an ordering needs at least two classes".into()));
        }
        if self.strengths.len() + 1 != self.ordering.classes.len() {
            return Err(bad(format!(
                "{} classes need {} strengths, got {}",
                self.ordering.classes.len(),
                self.ordering.classes.len() - 1,
                self.strengths.len()
            )));
        }
        let mut class_ids = Vec::with_capacity(self.ordering.classes.len());
        for name in &self.ordering.classes {
            let Some(c) = legend.by_name(name) else {
                return Err(bad(format!("class `{name}` is not in the legend")));
            };
            class_ids.push(c.id);
        }
        let pairs: Vec<(u32, u32, f32)> = self
            .strengths
            .iter()
            .enumerate()
            .map(|(i, &s)| (i as u32, i as u32 + 1, s))
            .collect();
        let raw = prefs_bridge::infer_terrain_costs(&pairs, class_ids.len(), bt).map_err(|e| {
            Error::SettingCosts {
                setting: self.label.clone(),
                source: Box::new(e),
            }
        })?;
        let min = raw.iter().cloned().fold(f64::INFINITY, f64::min);
        let max = raw.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let range = max - min;
        if !range.is_finite() || range <= 1e-12 {
            return Err(bad(format!(
                "the strengths {:?} give all classes the same cost",
                self.strengths
            )));
        }
        let raw: Vec<f64> = raw.iter().map(|h| h - min).collect();
        let unit = raw.iter().map(|h| (h / range) as f32).collect();
        Ok(ClassCosts {
            class_ids,
            raw,
            unit,
        })
    }
}

/// The label of the random orderings in the Q1 tables and `results.json`.
pub const RANDOM_SETTING: &str = "R";

/// The smallest share of an image's labelled pixels that puts a class into its random
/// orderings.
pub(crate) const RANDOM_MIN_SHARE: f64 = 0.02;

/// The range the strength of each adjacent pair of a random ordering is drawn from, uniformly.
pub const RANDOM_STRENGTHS: std::ops::RangeInclusive<f32> = 0.15..=0.65;

/// The classes of the legend that cover at least `min_share` of the labelled (not ignored)
/// pixels of a label image, ascending by id.
pub(crate) fn present_classes(labels: &GrayImage, legend: &Legend, min_share: f64) -> Vec<u8> {
    let mut counts = [0u64; 256];
    for p in labels.pixels() {
        counts[p.0[0] as usize] += 1;
    }
    counts[IGNORE_LABEL as usize] = 0;
    let labelled: u64 = counts.iter().sum();
    let mut ids: Vec<u8> = legend
        .classes
        .iter()
        .map(|c| c.id)
        .filter(|&id| {
            let n = counts[id as usize];
            n > 0 && n as f64 >= min_share * labelled as f64
        })
        .collect();
    ids.sort_unstable();
    ids
}

/// `n` random settings of one image: each a seeded permutation of the classes present in the
/// image ([`present_classes`] with [`RANDOM_MIN_SHARE`]) with a strength drawn uniformly from
/// [`RANDOM_STRENGTHS`] for each adjacent pair, so that no prior about which terrain is cheap
/// can stand in for the operator's context. Labelled [`RANDOM_SETTING`]; the ordering's name
/// numbers the draw (`R1`, `R2`, ...). Empty when fewer than two classes are present.
pub(crate) fn random_settings(
    labels: &GrayImage,
    legend: &Legend,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<PreferenceSetting> {
    let present = present_classes(labels, legend, RANDOM_MIN_SHARE);
    if present.len() < 2 {
        return Vec::new();
    }
    (0..n)
        .map(|k| {
            let mut ids = present.clone();
            ids.shuffle(rng);
            let strengths = (0..ids.len() - 1)
                .map(|_| rng.gen_range(RANDOM_STRENGTHS))
                .collect();
            let classes = ids
                .iter()
                .filter_map(|&id| legend.by_id(id).map(|c| c.name.clone()))
                .collect();
            PreferenceSetting {
                label: RANDOM_SETTING.to_string(),
                ordering: Ordering {
                    name: format!("{RANDOM_SETTING}{}", k + 1),
                    classes,
                },
                strengths,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn legend() -> Legend {
        Legend::parse(
            "id\tname\tr\tg\tb\n0\tbuilding\t0\t0\t0\n1\tland_unpaved\t0\t0\t0\n\
             2\troad\t0\t0\t0\n3\tvegetation\t0\t0\t0\n4\twater\t0\t0\t0\n",
            std::path::Path::new("legend.tsv"),
        )
        .expect("legend")
    }

    #[test]
    fn class_costs_follow_the_ordering_and_strengths() {
        let bt = spacer_prefs::BradleyTerry { beta: 5.0 };
        let legend = legend();
        let o = Ordering {
            name: "P1".into(),
            classes: ["road", "land_unpaved", "vegetation", "building", "water"]
                .map(String::from)
                .to_vec(),
        };
        let costs = PreferenceSetting::q1(&o)
            .class_costs(&legend, &bt)
            .expect("costs");
        assert_eq!(costs.unit[0], 0.0);
        assert!((costs.unit.last().copied().unwrap_or(0.0) - 1.0).abs() < 1e-6);
        assert!(costs.unit.windows(2).all(|w| w[1] > w[0]));
        // Gaps in raw cost units are the inverse Bradley-Terry gaps of the strengths.
        for (i, s) in PreferenceSetting::q1(&o).strengths.iter().enumerate() {
            let gap = costs.raw[i + 1] - costs.raw[i];
            assert!((gap - bt.gap_from_strength_f64(f64::from(*s))).abs() < 1e-6);
        }
        // A weaker first pair brings the first two classes closer.
        let weak = PreferenceSetting::sweep(&o, 0.1)
            .class_costs(&legend, &bt)
            .expect("weak");
        let strong = PreferenceSetting::sweep(&o, 0.9)
            .class_costs(&legend, &bt)
            .expect("strong");
        assert!(weak.unit[1] - weak.unit[0] < strong.unit[1] - strong.unit[0]);
    }

    #[test]
    fn random_orderings_are_seeded_and_only_use_present_classes() {
        use rand::SeedableRng;
        let legend = legend();
        // 100 pixels: road 60, water 38, vegetation 1 (below 2 % of the 99 labelled), one
        // ignored; building and land_unpaved absent.
        let mut px = vec![2u8; 60];
        px.extend([4u8; 38]);
        px.push(3);
        px.push(IGNORE_LABEL);
        let labels = GrayImage::from_raw(10, 10, px).expect("size");
        assert_eq!(
            present_classes(&labels, &legend, RANDOM_MIN_SHARE),
            vec![2, 4]
        );
        let draw =
            |seed| random_settings(&labels, &legend, 6, &mut ChaCha8Rng::seed_from_u64(seed));
        let a = draw(3);
        assert_eq!(a, draw(3), "same seed, same orderings");
        assert_ne!(a, draw(4));
        assert_eq!(a.len(), 6);
        let mut orders = std::collections::BTreeSet::new();
        for (k, s) in a.iter().enumerate() {
            assert_eq!(s.label, RANDOM_SETTING);
            assert_eq!(s.ordering.name, format!("R{}", k + 1));
            let mut sorted = s.ordering.classes.clone();
            sorted.sort();
            assert_eq!(sorted, vec!["road", "water"]);
            assert_eq!(s.strengths.len(), 1);
            assert!(s.strengths.iter().all(|v| RANDOM_STRENGTHS.contains(v)));
            orders.insert(s.ordering.classes.clone());
        }
        assert_eq!(orders.len(), 2, "both permutations appear in six draws");
        // Five present classes: every draw orders all five, with fresh strengths, and its
        // ground truth spans [0, 1].
        let labels =
            GrayImage::from_fn(40, 40, |x, y| image::Luma([((x / 10 + y / 20) % 5) as u8]));
        let s = random_settings(&labels, &legend, 2, &mut ChaCha8Rng::seed_from_u64(0));
        assert_eq!(s[0].ordering.classes.len(), 5);
        assert_ne!(s[0].strengths, s[1].strengths);
        let bt = spacer_prefs::BradleyTerry { beta: 5.0 };
        let costs = s[0].class_costs(&legend, &bt).expect("costs");
        assert_eq!(costs.unit[0], 0.0);
        assert!((costs.unit[4] - 1.0).abs() < 1e-6);
        // One class only: no random ordering.
        let one = GrayImage::from_pixel(8, 8, image::Luma([2]));
        assert!(random_settings(&one, &legend, 2, &mut ChaCha8Rng::seed_from_u64(0)).is_empty());
    }
}
