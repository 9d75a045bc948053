//! Model selection on real labelled images: a fixed set of Q1 cases (the set's own orderings
//! from its `preferences.json`, and seeded random orderings of the classes present in each
//! image, [`random_settings`]) prepared once, so that a training run can score any
//! costmap method on them every few steps.

use std::path::Path;

use candle_core::Tensor;
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::clicks::to_preference_context;
use crate::clicks::{simulate_operator, ClickConfig, ClickSites, ContextLength};
use crate::dataset::{discover_sets, load_set, EvalImage, LoadConfig};
use crate::error::{Error, Result};
use crate::methods::encode_for_methods;
use crate::metrics::{gt_costmap, mae_by_class};
use crate::settings::{present_classes, random_settings, PreferenceSetting, RANDOM_MIN_SHARE};
use spacer_model::normalize_min_max;

/// How the selection cases are drawn.
#[derive(Debug, Clone)]
pub struct SelectionConfig {
    /// Working resolution (longest side, pixels).
    pub max_side: u32,
    /// Random orderings per image.
    pub random_orderings: usize,
    /// Seed of the clicks, orderings and strengths.
    pub seed: u64,
    /// The simulated operator.
    pub click: ClickConfig,
    /// Bradley-Terry scale of the ground truth.
    pub beta: f32,
}

impl Default for SelectionConfig {
    fn default() -> Self {
        Self {
            max_side: 192,
            random_orderings: 2,
            seed: 0,
            click: ClickConfig::default(),
            beta: 5.0,
        }
    }
}

/// One Q1 case: an image, a context and its ground truth.
struct Case {
    image: usize,
    random: bool,
    context: PreferenceContext,
    gt: Vec<f32>,
}

/// One set's images (with their latents) and cases.
struct SelectionSet {
    name: String,
    images: Vec<(EvalImage, Tensor)>,
    cases: Vec<Case>,
}

/// The prepared cases of every set under a folder.
pub struct SelectionData {
    sets: Vec<SelectionSet>,
}

/// One set's score.
#[derive(Debug, Clone, PartialEq)]
pub struct SetScore {
    /// The set's folder name.
    pub name: String,
    /// Mean total MAE over the cases of the set's own orderings (`NaN` without any).
    pub fixed_mae: f64,
    /// Mean total MAE over the random-ordering cases.
    pub random_mae: f64,
    /// Share of the context's pairs, over every case, whose preferred class has the lower mean
    /// predicted cost over its pixels.
    pub pair_accuracy: f64,
    /// Cases scored.
    pub cases: usize,
}

/// A method's score on every set.
#[derive(Debug, Clone, PartialEq)]
pub struct SelectionScore {
    /// Per set, in folder order.
    pub sets: Vec<SetScore>,
}

impl SelectionScore {
    /// The share of the context's pairs ordered right, over every set's pairs (each set
    /// weighted equally).
    pub fn pair_accuracy(&self) -> f64 {
        let v: Vec<f64> = self
            .sets
            .iter()
            .map(|s| s.pair_accuracy)
            .filter(|a| a.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }

    /// The selection objective: the mean over sets of the mean of the fixed-ordering and the
    /// random-ordering MAE (lower is better).
    pub fn objective(&self) -> f64 {
        let per_set: Vec<f64> = self
            .sets
            .iter()
            .map(|s| {
                let v: Vec<f64> = [s.fixed_mae, s.random_mae]
                    .into_iter()
                    .filter(|v| v.is_finite())
                    .collect();
                v.iter().sum::<f64>() / v.len().max(1) as f64
            })
            .collect();
        per_set.iter().sum::<f64>() / per_set.len().max(1) as f64
    }

    /// The largest ratio to `reference` (e.g. nearest patch) over every set and both kinds
    /// of ordering: the selection objective when every set must beat the reference (lower is
    /// better; `NaN` without a common finite cell).
    pub fn worst_ratio(&self, reference: &SelectionScore) -> f64 {
        let mut worst = f64::NAN;
        for s in &self.sets {
            let Some(r) = reference.sets.iter().find(|r| r.name == s.name) else {
                continue;
            };
            for (a, b) in [(s.fixed_mae, r.fixed_mae), (s.random_mae, r.random_mae)] {
                if a.is_finite() && b.is_finite() && b > 0.0 {
                    worst = if worst.is_nan() {
                        a / b
                    } else {
                        worst.max(a / b)
                    };
                }
            }
        }
        worst
    }

    /// One line per set with the ratio to a reference score (e.g. nearest patch).
    pub fn table(&self, reference: Option<&SelectionScore>) -> String {
        let mut out = String::new();
        for s in &self.sets {
            let r = reference.and_then(|r| r.sets.iter().find(|t| t.name == s.name));
            let ratio = |a: f64, b: Option<f64>| match b {
                Some(b) if b > 0.0 && a.is_finite() => format!(" ({:.2}x)", a / b),
                _ => String::new(),
            };
            out.push_str(&format!(
                "{}: {} cases, own orderings {:.4}{}, random orderings {:.4}{}, pair accuracy {:.3}\n",
                s.name,
                s.cases,
                s.fixed_mae,
                ratio(s.fixed_mae, r.map(|r| r.fixed_mae)),
                s.random_mae,
                ratio(s.random_mae, r.map(|r| r.random_mae)),
                s.pair_accuracy,
            ));
        }
        out
    }
}

/// A costmap method as selection calls it: image, its frozen latents, the context; returns the
/// raw costmap at the image's size, row-major.
pub type SelectionMethod<'a> =
    dyn Fn(&RgbImage, &Tensor, &PreferenceContext) -> spacer_model::Result<Vec<f32>> + 'a;

impl SelectionData {
    /// Loads every set under `root` (each with its `preferences.json`), encodes each image once
    /// and draws the cases.
    pub fn load(root: &Path, vae: &TinyAutoencoder, cfg: &SelectionConfig) -> Result<Self> {
        let bt = BradleyTerry::new(cfg.beta).map_err(|source| Error::Prefs {
            what: "selection beta",
            source,
        })?;
        let mut sets = Vec::new();
        for name in discover_sets(root)? {
            let set = load_set(
                root,
                &name,
                &LoadConfig {
                    max_side: cfg.max_side,
                    limit: None,
                },
            )?;
            let orderings = set.preferences.ordering_list();
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            rng.set_stream(sets.len() as u64 + 1);
            let mut images = Vec::new();
            let mut cases = Vec::new();
            for img in set.images {
                let latents = encode_for_methods(vae, &img.image)?;
                let index = images.len();
                let present = present_classes(&img.labels, &set.legend, RANDOM_MIN_SHARE);
                let sites = ClickSites::find(&img.labels, &present, &cfg.click);
                let fixed = orderings.iter().map(|o| (PreferenceSetting::q1(o), false));
                let random =
                    random_settings(&img.labels, &set.legend, cfg.random_orderings, &mut rng)
                        .into_iter()
                        .map(|s| (s, true));
                for (setting, random) in fixed.chain(random).collect::<Vec<_>>() {
                    if setting.ordering.classes.len() < 2 {
                        continue;
                    }
                    let costs = setting.class_costs(&set.legend, &bt)?;
                    let Some(sim) =
                        simulate_operator(&sites, &costs, ContextLength::Chain, &bt, &mut rng)
                    else {
                        continue;
                    };
                    // As in Q1: every class of the ordering at its [0, 1] cost.
                    let gt = gt_costmap(&img.labels, &costs.lut());
                    cases.push(Case {
                        image: index,
                        random,
                        context: to_preference_context(&sim)?,
                        gt,
                    });
                }
                images.push((img, latents));
            }
            sets.push(SelectionSet {
                name,
                images,
                cases,
            });
        }
        if sets.is_empty() {
            return Err(Error::Config(format!(
                "no labelled sets under {}; each needs images/, labels/, legend.tsv and preferences.json",
                root.display()
            )));
        }
        Ok(Self { sets })
    }

    /// Cases over all sets.
    pub fn cases(&self) -> usize {
        self.sets.iter().map(|s| s.cases.len()).sum()
    }

    /// Scores a method on every case (the paper's min/max normalisation, total MAE).
    pub fn score(&self, method: &SelectionMethod<'_>) -> Result<SelectionScore> {
        let mut out = Vec::with_capacity(self.sets.len());
        for set in &self.sets {
            let (mut fixed, mut random) = (Vec::new(), Vec::new());
            let (mut right, mut pairs) = (0usize, 0usize);
            for case in &set.cases {
                let (img, latents) = &set.images[case.image];
                let pred =
                    method(&img.image, latents, &case.context).map_err(|e| Error::Method {
                        method: "selection".into(),
                        image: img.stem.clone(),
                        source: Box::new(e),
                    })?;
                let norm = normalize_min_max(&pred, &case.gt);
                let m = mae_by_class(&norm, &case.gt, &img.labels).total;
                let class_mean = class_means(&pred, &img.labels);
                for p in case.context.iter() {
                    let (Some(a), Some(b)) = (p.preferred_terrain, p.other_terrain) else {
                        continue;
                    };
                    let (Some(ma), Some(mb)) = (
                        class_mean.get(a as usize).copied().flatten(),
                        class_mean.get(b as usize).copied().flatten(),
                    ) else {
                        continue;
                    };
                    pairs += 1;
                    right += usize::from(ma < mb);
                }
                if case.random {
                    random.push(m);
                } else {
                    fixed.push(m);
                }
            }
            let mean = |v: &[f64]| {
                if v.is_empty() {
                    f64::NAN
                } else {
                    v.iter().sum::<f64>() / v.len() as f64
                }
            };
            out.push(SetScore {
                name: set.name.clone(),
                fixed_mae: mean(&fixed),
                random_mae: mean(&random),
                pair_accuracy: if pairs == 0 {
                    f64::NAN
                } else {
                    right as f64 / pairs as f64
                },
                cases: set.cases.len(),
            });
        }
        Ok(SelectionScore { sets: out })
    }
}

/// The mean of `values` over the pixels of each class id (`None` for a class without pixels).
fn class_means(values: &[f32], labels: &image::GrayImage) -> Vec<Option<f64>> {
    let mut sum = [0f64; 256];
    let mut count = [0u64; 256];
    for (v, l) in values.iter().zip(labels.pixels()) {
        sum[l.0[0] as usize] += f64::from(*v);
        count[l.0[0] as usize] += 1;
    }
    (0..256)
        .map(|c| (count[c] > 0).then(|| sum[c] / count[c] as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(cells: &[(&str, f64, f64)]) -> SelectionScore {
        SelectionScore {
            sets: cells
                .iter()
                .map(|&(name, fixed_mae, random_mae)| SetScore {
                    name: name.into(),
                    fixed_mae,
                    random_mae,
                    pair_accuracy: 1.0,
                    cases: 1,
                })
                .collect(),
        }
    }

    #[test]
    fn objective_is_the_mean_over_sets_and_worst_ratio_the_largest_cell() {
        let method = score(&[("a", 0.1, 0.2), ("b", 0.3, f64::NAN)]);
        let reference = score(&[("a", 0.2, 0.4), ("b", 0.4, 0.4)]);
        // Set a: (0.1 + 0.2) / 2; set b: only its fixed orderings.
        assert!((method.objective() - (0.15 + 0.3) / 2.0).abs() < 1e-12);
        assert!((method.worst_ratio(&reference) - 0.75).abs() < 1e-12);
        assert!(method.worst_ratio(&score(&[("c", 0.1, 0.1)])).is_nan());
        let table = method.table(Some(&reference));
        assert!(
            table.contains("(0.50x)") && table.contains("(0.75x)"),
            "{table}"
        );
    }
}
