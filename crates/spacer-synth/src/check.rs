//! An independent check of a dataset on disk, from the raw files only: the masks partition the
//! image, every strength equals the Bradley-Terry forward model of the two regions' mean costs
//! in C_T, and every patch lies inside its region.

use std::path::Path;

use image::GrayImage;
use rayon::prelude::*;
use serde::Serialize;
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};

use crate::dataset::{read_manifest, sample_path};
use crate::io::{decode_cost, read_image};
use crate::{Error, Result};

/// Largest accepted difference between a stored strength and the forward model of the costmap
/// (the 16-bit costmap quantises costs to 1/65535, which moves a strength by at most
/// `beta / 2 / 65535`).
pub const STRENGTH_TOLERANCE: f32 = 1e-4;

/// What [`check_dataset`] found.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CheckReport {
    /// Samples checked.
    pub samples: usize,
    /// Context pairs checked.
    pub pairs: usize,
    /// Number of contexts of each length (index = length).
    pub context_lengths: Vec<usize>,
    /// Number of scenes with each region count (index = k).
    pub region_counts: Vec<usize>,
    /// Largest |stored strength - forward model|.
    pub max_strength_error: f32,
    /// Mean stored strength.
    pub mean_strength: f32,
    /// Largest stored strength.
    pub max_strength: f32,
    /// Pairs with equal costs (strength 0).
    pub ties: usize,
    /// Smallest region area seen, as a fraction of the image.
    pub min_region_frac: f32,
}

struct One {
    pairs: usize,
    len: usize,
    k: usize,
    max_err: f32,
    sum_strength: f32,
    max_strength: f32,
    ties: usize,
    min_frac: f32,
}

fn check_sample(dir: &Path, index: usize, bt: BradleyTerry) -> std::result::Result<One, Error> {
    let fail = |part: &str, reason: String| Error::CorruptSample {
        index,
        path: sample_path(dir, index, part),
        reason,
    };
    let labels = read_image(&sample_path(dir, index, "labels.png"))
        .map_err(|r| fail("labels.png", r))?
        .to_luma8();
    let costs = read_image(&sample_path(dir, index, "costmap.png"))
        .map_err(|r| fail("costmap.png", r))?
        .to_luma16();
    let (w, h) = labels.dimensions();
    let image =
        read_image(&sample_path(dir, index, "image.png")).map_err(|r| fail("image.png", r))?;
    if (image.width(), image.height()) != (w, h) {
        return Err(fail(
            "image.png",
            format!(
                "is {} x {} but labels.png is {w} x {h}",
                image.width(),
                image.height()
            ),
        ));
    }
    if costs.dimensions() != (w, h) {
        return Err(fail(
            "costmap.png",
            format!("is {:?} but labels.png is {w} x {h}", costs.dimensions()),
        ));
    }
    // Partition: each pixel has exactly one label (a label map), labels 0..k all present.
    let k = usize::from(labels.as_raw().iter().copied().max().unwrap_or(0)) + 1;
    let mut area = vec![0usize; k];
    let mut sum = vec![0f64; k];
    for (l, c) in labels.as_raw().iter().zip(costs.as_raw()) {
        area[usize::from(*l)] += 1;
        sum[usize::from(*l)] += f64::from(decode_cost(*c));
    }
    if let Some(empty) = area.iter().position(|&a| a == 0) {
        return Err(fail("labels.png", format!("labels run to {} but label {empty} covers no pixel: the masks do not partition the image into non-empty regions", k - 1)));
    }
    let mean: Vec<f32> = sum
        .iter()
        .zip(&area)
        .map(|(s, &a)| (s / a as f64) as f32)
        .collect();
    let context_path = sample_path(dir, index, "context.json");
    let context =
        PreferenceContext::load(&context_path, Some((w, h))).map_err(|e| Error::CorruptFile {
            index,
            path: context_path.clone(),
            source: Box::new(e),
        })?;
    let mut one = One {
        pairs: context.len(),
        len: context.len(),
        k,
        max_err: 0.0,
        sum_strength: 0.0,
        max_strength: 0.0,
        ties: 0,
        min_frac: area.iter().copied().min().unwrap_or(0) as f32 / (w * h) as f32,
    };
    for (p, pair) in context.pairs.iter().enumerate() {
        let (a, b, err) = check_pair(dir, index, p, pair, &mean, &labels, bt)?;
        one.max_err = one.max_err.max(err);
        one.sum_strength += pair.strength;
        one.max_strength = one.max_strength.max(pair.strength);
        one.ties += usize::from(mean[a] == mean[b]);
    }
    Ok(one)
}

/// Checks pair `p` of sample `index`'s context against the sample's region mean costs `mean`
/// and its `labels`: terrain ids in range, the preferred region not dearer, the strength the
/// Bradley-Terry model's, each rectangle patch inside its region and each patch file readable.
/// Returns the two terrains and the strength's error.
fn check_pair(
    dir: &Path,
    index: usize,
    p: usize,
    pair: &ScaledPreference,
    mean: &[f32],
    labels: &GrayImage,
    bt: BradleyTerry,
) -> std::result::Result<(usize, usize, f32), Error> {
    let fail = |part: &str, reason: String| Error::CorruptSample {
        index,
        path: sample_path(dir, index, part),
        reason,
    };
    let k = mean.len();
    let (Some(a), Some(b)) = (pair.preferred_terrain, pair.other_terrain) else {
        return Err(fail("context.json", format!("pair {p} lacks terrain ids")));
    };
    let (a, b) = (a as usize, b as usize);
    if a >= k || b >= k || a == b {
        return Err(fail(
            "context.json",
            format!("pair {p} has terrains {a}, {b} for {k} regions"),
        ));
    }
    if mean[a] > mean[b] + 1e-6 {
        return Err(fail(
            "context.json",
            format!(
                "pair {p}: the preferred region {a} costs {} but the other region {b} costs {}",
                mean[a], mean[b]
            ),
        ));
    }
    let model = bt.strength_from_mask_means(mean[a], mean[b]);
    let err = (model - pair.strength).abs();
    if err > STRENGTH_TOLERANCE {
        return Err(fail("context.json", format!("pair {p} has strength {} but the Bradley-Terry model of costs {} and {} gives {model}", pair.strength, mean[a], mean[b])));
    }
    for (side, patch, label) in [("preferred", &pair.preferred, a), ("other", &pair.other, b)] {
        check_patch(dir, index, p, side, patch, label, labels)?;
    }
    Ok((a, b, err))
}

/// Checks that the `side` patch of pair `p` of sample `index` lies inside region `label`
/// (a rectangle) or names a readable file.
fn check_patch(
    dir: &Path,
    index: usize,
    p: usize,
    side: &str,
    patch: &Patch,
    label: usize,
    labels: &GrayImage,
) -> std::result::Result<(), Error> {
    let fail = |part: &str, reason: String| Error::CorruptSample {
        index,
        path: sample_path(dir, index, part),
        reason,
    };
    match patch {
        Patch::Rect {
            x,
            y,
            width,
            height,
        } => {
            for yy in *y..y + height {
                for xx in *x..x + width {
                    let got = usize::from(labels.get_pixel(xx, yy).0[0]);
                    if got != label {
                        return Err(fail("context.json", format!("pair {p}: the {side} patch covers pixel ({xx}, {yy}) of region {got}, outside its region {label}")));
                    }
                }
            }
        }
        Patch::File { path } => {
            let full = if path.is_absolute() {
                path.clone()
            } else {
                dir.join("samples").join(path)
            };
            read_image(&full).map_err(|r| {
                fail(
                    "context.json",
                    format!("pair {p}: {side} patch file {}: {r}", full.display()),
                )
            })?;
        }
    }
    Ok(())
}

/// Checks every sample of the dataset at `dir`; errors on the first (lowest index) violation,
/// naming the sample and the file.
pub fn check_dataset(dir: &Path) -> Result<CheckReport> {
    let manifest = read_manifest(dir)?;
    let bt = BradleyTerry {
        beta: manifest.config.beta,
    };
    let results: Vec<std::result::Result<One, Error>> = (0..manifest.count)
        .into_par_iter()
        .map(|i| check_sample(dir, i, bt))
        .collect();
    let mut report = CheckReport {
        samples: manifest.count,
        min_region_frac: 1.0,
        ..CheckReport::default()
    };
    let mut sum_strength = 0.0f64;
    for r in results {
        let one = r?;
        report.pairs += one.pairs;
        if report.context_lengths.len() <= one.len {
            report.context_lengths.resize(one.len + 1, 0);
        }
        report.context_lengths[one.len] += 1;
        if report.region_counts.len() <= one.k {
            report.region_counts.resize(one.k + 1, 0);
        }
        report.region_counts[one.k] += 1;
        report.max_strength_error = report.max_strength_error.max(one.max_err);
        report.max_strength = report.max_strength.max(one.max_strength);
        report.ties += one.ties;
        report.min_region_frac = report.min_region_frac.min(one.min_frac);
        sum_strength += f64::from(one.sum_strength);
    }
    if report.pairs > 0 {
        report.mean_strength = (sum_strength / report.pairs as f64) as f32;
    }
    Ok(report)
}
