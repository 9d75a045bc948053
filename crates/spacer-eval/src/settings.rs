//! Preference settings: the fixed orderings P1..P3 per dataset, the strengths, the planning
//! environments E1..E7, and the ground-truth class costs they imply.

use crate::dataset::Legend;
use crate::error::{Error, Result};
use crate::prefs_bridge;

/// Strengths of the adjacent pairs of an ordering for Q1, cycled over the pairs. Chosen inside
/// the range of strengths the synthetic training data contains (see `docs/EVAL.md`), unequal so
/// that the costs are not simply evenly spaced.
pub const Q1_STRENGTHS: [f32; 6] = [0.45, 0.20, 0.60, 0.30, 0.50, 0.25];

/// The strength of every other adjacent pair while one pair is swept (Q2 and the sweep figure).
pub const SWEEP_BASE_STRENGTH: f32 = 0.40;

/// The strengths of the swept pair (the first two classes of the ordering) in Q2.
pub const Q2_SWEEP_STRENGTHS: [f32; 3] = [0.10, 0.50, 0.90];

/// The strengths of the swept pair in the strength-sweep figure.
pub const FIGURE_SWEEP_STRENGTHS: [f32; 5] = [0.05, 0.25, 0.50, 0.75, 0.95];

/// A total ordering over class names, lowest cost (most preferred) first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ordering {
    /// `P1`, `P2` or `P3`.
    pub name: String,
    /// Class names, most preferred first.
    pub classes: Vec<String>,
}

/// An ordering plus the strength of each adjacent pair.
#[derive(Debug, Clone, PartialEq)]
pub struct PreferenceSetting {
    /// A short label (`P1`, `P1/s=0.05`).
    pub label: String,
    /// The ordering, restricted to the classes of the legend.
    pub ordering: Ordering,
    /// `strengths[i]` is the strength of `classes[i]` preferred to `classes[i + 1]`.
    pub strengths: Vec<f32>,
}

/// The ground-truth costs of a setting for every class of the ordering.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassCosts {
    /// Class ids, in the ordering's order (most preferred first).
    pub class_ids: Vec<u8>,
    /// Bradley-Terry costs from the context-level inverse, before mapping (first class at 0).
    pub raw: Vec<f64>,
    /// The costs mapped to [0, 1] (the ground truth).
    pub unit: Vec<f32>,
}

impl ClassCosts {
    /// The [0, 1] cost of a class, `None` for a class outside the ordering.
    pub fn unit_cost(&self, class_id: u8) -> Option<f32> {
        self.class_ids
            .iter()
            .position(|&c| c == class_id)
            .map(|i| self.unit[i])
    }

    /// The raw Bradley-Terry cost of a class.
    pub fn raw_cost(&self, class_id: u8) -> Option<f64> {
        self.class_ids
            .iter()
            .position(|&c| c == class_id)
            .map(|i| self.raw[i])
    }

    /// A lookup table from class id to [0, 1] cost (`NaN` outside the ordering).
    pub fn lut(&self) -> [f32; 256] {
        let mut lut = [f32::NAN; 256];
        for (i, &c) in self.class_ids.iter().enumerate() {
            lut[c as usize] = self.unit[i];
        }
        lut
    }
}

fn names(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// The three orderings of a dataset (documented in `docs/EVAL.md`), `None` for an unknown set.
pub fn orderings_for(set: &str) -> Option<[Ordering; 3]> {
    let (p1, p2, p3): (&[&str], &[&str], &[&str]) = match set {
        "aerial-dubai" => (
            // A wheeled robot that likes roads and must stay out of water.
            &["road", "land_unpaved", "vegetation", "building", "water"],
            // An off-road robot that avoids roads.
            &["vegetation", "land_unpaved", "road", "water", "building"],
            // A lawn-protecting operator with an amphibious robot.
            &["land_unpaved", "road", "water", "vegetation", "building"],
        ),
        "aerial-loveda" => (
            &[
                "road",
                "barren",
                "background",
                "agriculture",
                "forest",
                "building",
                "water",
            ],
            &[
                "agriculture",
                "forest",
                "barren",
                "background",
                "road",
                "water",
                "building",
            ],
            &[
                "barren",
                "road",
                "forest",
                "water",
                "agriculture",
                "background",
                "building",
            ],
        ),
        "aerial-potsdam" | "aerial-vaihingen-irrg" => (
            &[
                "impervious_surface",
                "low_vegetation",
                "clutter_background",
                "tree",
                "car",
                "building",
            ],
            &[
                "low_vegetation",
                "tree",
                "impervious_surface",
                "clutter_background",
                "building",
                "car",
            ],
            &[
                "tree",
                "impervious_surface",
                "low_vegetation",
                "car",
                "building",
                "clutter_background",
            ],
        ),
        "offroad-rellis3d" => (
            &[
                "asphalt", "concrete", "dirt", "grass", "mud", "puddle", "rubble", "bush", "log",
                "water", "tree", "fence", "barrier", "pole", "object", "building", "vehicle",
                "person",
            ],
            &[
                "grass", "dirt", "mud", "bush", "puddle", "asphalt", "concrete", "rubble", "log",
                "water", "tree", "fence", "barrier", "pole", "object", "building", "vehicle",
                "person",
            ],
            &[
                "mud", "puddle", "water", "grass", "bush", "dirt", "rubble", "log", "concrete",
                "asphalt", "tree", "fence", "barrier", "pole", "object", "building", "vehicle",
                "person",
            ],
        ),
        _ => return None,
    };
    let mk = |name: &str, list: &[&str]| Ordering {
        name: name.to_string(),
        classes: names(list),
    };
    Some([mk("P1", p1), mk("P2", p2), mk("P3", p3)])
}

/// Class names that are not terrain and are ignored in a set (pixels become ignored).
pub fn ignored_classes_for(set: &str) -> Vec<String> {
    match set {
        "aerial-dubai" => names(&["unlabeled"]),
        "offroad-rellis3d" => names(&["sky"]),
        _ => Vec::new(),
    }
}

/// The class whose top rows are cropped (the sky of the RELLIS-3D camera frame).
pub fn crop_class_for(set: &str) -> Option<String> {
    (set == "offroad-rellis3d").then(|| "sky".to_string())
}

impl Ordering {
    /// The ordering restricted to the classes that the legend has.
    pub fn restricted_to(&self, legend: &Legend) -> Ordering {
        Ordering {
            name: self.name.clone(),
            classes: self
                .classes
                .iter()
                .filter(|c| legend.by_name(c).is_some())
                .cloned()
                .collect(),
        }
    }
}

impl PreferenceSetting {
    /// The Q1 setting of an ordering: [`Q1_STRENGTHS`] cycled over the adjacent pairs.
    pub fn q1(ordering: &Ordering) -> Self {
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
    pub fn sweep(ordering: &Ordering, strength: f32) -> Self {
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
    pub fn class_costs(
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
        let raw = prefs_bridge::infer_terrain_costs(&pairs, class_ids.len(), bt)
            .map_err(|e| bad(e.to_string()))?;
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

/// A planning environment of Q2.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Environment {
    /// `E1` .. `E7`.
    pub name: String,
    /// The evaluation set it comes from.
    pub set: String,
    /// The image group (a Dubai large tile, or the set name).
    pub group: String,
    /// Whether its terrain looks as it usually does (false for the false-colour Vaihingen).
    pub visually_canonical: bool,
}

/// The environments E1..E7: the four Dubai large tiles, LoveDA, Potsdam, Vaihingen (IRRG).
pub fn environments() -> Vec<Environment> {
    let mk = |name: &str, set: &str, group: &str, canonical: bool| Environment {
        name: name.into(),
        set: set.into(),
        group: group.into(),
        visually_canonical: canonical,
    };
    vec![
        mk("E1", "aerial-dubai", "Tile1", true),
        mk("E2", "aerial-dubai", "Tile2", true),
        mk("E3", "aerial-dubai", "Tile3", true),
        mk("E4", "aerial-dubai", "Tile4", true),
        mk("E5", "aerial-loveda", "aerial-loveda", true),
        mk("E6", "aerial-potsdam", "aerial-potsdam", true),
        mk(
            "E7",
            "aerial-vaihingen-irrg",
            "aerial-vaihingen-irrg",
            false,
        ),
    ]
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
    fn every_known_set_has_three_distinct_orderings() {
        for set in crate::run::EVAL_SETS {
            let o = orderings_for(set).expect("orderings");
            assert!(o[0].classes != o[1].classes && o[1].classes != o[2].classes);
            let mut a = o[0].classes.clone();
            let mut b = o[2].classes.clone();
            a.sort();
            b.sort();
            assert_eq!(a, b, "{set}: orderings over different classes");
        }
    }

    #[test]
    fn class_costs_follow_the_ordering_and_strengths() {
        let bt = spacer_prefs::BradleyTerry { beta: 5.0 };
        let legend = legend();
        let o = orderings_for("aerial-dubai").expect("dubai")[0].restricted_to(&legend);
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
}
