//! Model selection on real labelled images: a fixed set of Q1 cases (the set's own orderings
//! from its `preferences.json`, and seeded random orderings of the classes present in each
//! image with strengths in [0.15, 0.65]) prepared once, so that a training run can score any
//! costmap method on them every few steps.

use std::path::Path;

use candle_core::Tensor;
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use spacer_model::TinyAutoencoder;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::clicks::{simulate_operator, ClickConfig, ClickSites, ContextLength};
use crate::dataset::{discover_sets, load_set, EvalImage, LoadConfig, IGNORE_LABEL};
use crate::error::{Error, Result};
use crate::methods::encode_for_methods;
use crate::metrics::{gt_costmap, mae, normalise_to_gt};
use crate::prefs_bridge::to_preference_context;
use crate::settings::{Ordering, PreferenceSetting};

/// The range random strengths are drawn from.
pub const RANDOM_STRENGTHS: std::ops::RangeInclusive<f32> = 0.15..=0.65;
/// A class takes part in a random ordering when it covers at least this share of the image's
/// labelled pixels.
pub const RANDOM_MIN_SHARE: f64 = 0.02;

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

/// The parts of a set's `preferences.json` selection reads.
#[derive(Debug, Deserialize)]
struct SetPreferences {
    #[serde(default)]
    ignore: Vec<String>,
    #[serde(default)]
    crop_top_class: Option<String>,
    #[serde(default)]
    orderings: std::collections::BTreeMap<String, Vec<String>>,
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
                "{}: {} cases, own orderings {:.4}{}, random orderings {:.4}{}\n",
                s.name,
                s.cases,
                s.fixed_mae,
                ratio(s.fixed_mae, r.map(|r| r.fixed_mae)),
                s.random_mae,
                ratio(s.random_mae, r.map(|r| r.random_mae)),
            ));
        }
        out
    }
}

/// A costmap method as selection calls it: image, its frozen latents, the context; returns the
/// raw costmap at the image's size, row-major.
pub type SelectionMethod<'a> =
    dyn Fn(&RgbImage, &Tensor, &PreferenceContext) -> std::result::Result<Vec<f32>, String> + 'a;

impl SelectionData {
    /// Loads every set under `root` (each with its `preferences.json`), encodes each image once
    /// and draws the cases.
    pub fn load(root: &Path, vae: &TinyAutoencoder, cfg: &SelectionConfig) -> Result<Self> {
        let bt = BradleyTerry::new(cfg.beta)
            .map_err(|e| Error::Config(format!("selection beta: {e}")))?;
        let mut sets = Vec::new();
        for name in discover_sets(root)? {
            let prefs_path = root.join(&name).join("preferences.json");
            let text =
                std::fs::read_to_string(&prefs_path).map_err(|e| Error::io(&prefs_path, e))?;
            let prefs: SetPreferences = serde_json::from_str(&text)
                .map_err(|e| Error::Config(format!("{}: {e}", prefs_path.display())))?;
            let set = load_set(
                root,
                &name,
                &LoadConfig {
                    max_side: cfg.max_side,
                    limit: None,
                    ignore_names: prefs.ignore.clone(),
                    crop_top_class: prefs.crop_top_class.clone(),
                },
            )?;
            let orderings: Vec<Ordering> = prefs
                .orderings
                .iter()
                .map(|(k, v)| Ordering {
                    name: k.clone(),
                    classes: v.clone(),
                })
                .collect();
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            rng.set_stream(sets.len() as u64 + 1);
            let mut images = Vec::new();
            let mut cases = Vec::new();
            for img in set.images {
                let latents = encode_for_methods(vae, &img.image)?;
                let index = images.len();
                let present = present_classes(&img, &set.legend, &prefs.ignore);
                let sites = ClickSites::find(&img.labels, &present, &cfg.click);
                let mut settings: Vec<(PreferenceSetting, bool)> = orderings
                    .iter()
                    .map(|o| (PreferenceSetting::q1(&o.restricted_to(&set.legend)), false))
                    .collect();
                for r in 0..cfg.random_orderings {
                    let mut order: Vec<u8> = present.clone();
                    order.shuffle(&mut rng);
                    let classes: Vec<String> = order
                        .iter()
                        .filter_map(|c| set.legend.by_id(*c).map(|i| i.name.clone()))
                        .collect();
                    let n = classes.len().saturating_sub(1);
                    let strengths = (0..n).map(|_| rng.gen_range(RANDOM_STRENGTHS)).collect();
                    settings.push((
                        PreferenceSetting {
                            label: format!("R{r}"),
                            ordering: Ordering {
                                name: format!("R{r}"),
                                classes,
                            },
                            strengths,
                        },
                        true,
                    ));
                }
                for (setting, random) in settings {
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
            for case in &set.cases {
                let (img, latents) = &set.images[case.image];
                let pred =
                    method(&img.image, latents, &case.context).map_err(|e| Error::Method {
                        method: "selection".into(),
                        image: img.stem.clone(),
                        reason: e,
                    })?;
                let norm = normalise_to_gt(&pred, &case.gt);
                let m = mae(&norm, &case.gt, &img.labels).total;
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
                cases: set.cases.len(),
            });
        }
        Ok(SelectionScore { sets: out })
    }
}

/// The classes of an image that cover at least [`RANDOM_MIN_SHARE`] of its labelled pixels and
/// are not ignored, by class id.
fn present_classes(img: &EvalImage, legend: &crate::dataset::Legend, ignore: &[String]) -> Vec<u8> {
    let mut count = [0u64; 256];
    for p in img.labels.pixels() {
        count[p.0[0] as usize] += 1;
    }
    let labelled: u64 = (0..256)
        .filter(|&c| c != IGNORE_LABEL as usize)
        .map(|c| count[c])
        .sum();
    (0..=255u8)
        .filter(|&c| c != IGNORE_LABEL)
        .filter(|&c| count[c as usize] as f64 >= RANDOM_MIN_SHARE * labelled.max(1) as f64)
        .filter(|&c| {
            legend
                .by_id(c)
                .is_some_and(|i| !ignore.iter().any(|n| *n == i.name))
        })
        .collect()
}
