//! The cheapest baseline: nearest colour. Every pixel takes the cost of the clicked patch whose
//! mean RGB is nearest to its own colour; no encoder, no training.

use image::RgbImage;
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext};

use crate::error::{Error, Result};

/// The nearest-colour costmap of `image` under `context`, at the image's size, row-major.
///
/// 1. The context's terrains get costs from spacer-prefs' context-level inverse (each linked
///    group's cheapest terrain at 0, the gaps its strengths ask for, a group wider than 1
///    scaled to end at 1), by the same function as [`spacer_model::nearest_patch_costmap`]
///    ([`spacer_model::patch_costs`]): a side without a terrain id is its own terrain
///    (identical patches share one).
/// 2. Each distinct patch is described by its mean RGB in [0, 1]: over the pixels of a
///    rectangle, or over the whole image of a file patch.
/// 3. Each pixel takes the cost of the patch of smallest squared Euclidean RGB distance (ties
///    to the earlier patch).
///
/// Errors when the context is invalid for this image, a file patch cannot be read, or the
/// inverse fails.
pub(crate) fn nearest_colour_costmap(
    image: &RgbImage,
    context: &PreferenceContext,
    bt: &BradleyTerry,
) -> Result<Vec<f32>> {
    context
        .validate(Some(image.dimensions()))
        .map_err(|source| Error::Prefs {
            what: "nearest colour",
            source,
        })?;
    let costs = spacer_model::patch_costs(context, bt).map_err(|source| Error::Model {
        what: "nearest colour",
        source,
    })?;
    let mut means = Vec::with_capacity(costs.patches.len());
    for patch in &costs.patches {
        means.push(patch_mean_rgb(image, patch)?);
    }
    let patch_cost = costs.costs;
    Ok(image
        .pixels()
        .map(|p| {
            let c = rgb_unit(p.0);
            let mut best = (f32::INFINITY, 0usize);
            for (i, m) in means.iter().enumerate() {
                let d: f32 = c.iter().zip(m).map(|(a, b)| (a - b) * (a - b)).sum();
                if d < best.0 {
                    best = (d, i);
                }
            }
            patch_cost[best.1]
        })
        .collect())
}

fn rgb_unit(p: [u8; 3]) -> [f32; 3] {
    p.map(|v| f32::from(v) / 255.0)
}

/// The mean RGB in [0, 1] of a rectangle of `image` (clipped to it) or of a file's image.
fn patch_mean_rgb(image: &RgbImage, patch: &Patch) -> Result<[f32; 3]> {
    match patch {
        Patch::Rect {
            x,
            y,
            width,
            height,
        } => {
            let (w, h) = image.dimensions();
            let (x1, y1) = ((x + width).min(w), (y + height).min(h));
            Ok(mean_rgb(image, *x..x1, *y..y1))
        }
        Patch::File { path } => {
            let file = image::open(path)
                .map_err(|source| Error::Image {
                    path: path.clone(),
                    source,
                })?
                .to_rgb8();
            let (w, h) = file.dimensions();
            Ok(mean_rgb(&file, 0..w, 0..h))
        }
    }
}

fn mean_rgb(image: &RgbImage, xs: std::ops::Range<u32>, ys: std::ops::Range<u32>) -> [f32; 3] {
    let mut sum = [0f64; 3];
    let mut n = 0u64;
    for y in ys {
        for x in xs.clone() {
            let c = rgb_unit(image.get_pixel(x, y).0);
            for (s, v) in sum.iter_mut().zip(c) {
                *s += f64::from(v);
            }
            n += 1;
        }
    }
    sum.map(|s| (s / n.max(1) as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use spacer_prefs::ScaledPreference;

    /// 16x8: the left half dark green grass, the right half light grey road, and one
    /// blue-ish pixel of neither.
    fn image() -> RgbImage {
        let mut img = RgbImage::from_fn(16, 8, |x, _| {
            if x < 8 {
                image::Rgb([30, 120, 40])
            } else {
                image::Rgb([200, 200, 190])
            }
        });
        img.put_pixel(3, 3, image::Rgb([60, 60, 250]));
        img
    }

    #[test]
    fn pixels_take_the_cost_of_the_nearest_mean_colour() {
        let bt = BradleyTerry { beta: 5.0 };
        // Road (terrain 1) preferred over grass (terrain 0).
        let ctx = PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(10, 2, 4, 4),
            Patch::rect(1, 1, 4, 4),
            0.6,
        )
        .with_terrains(1, 0)])
        .expect("context");
        let costs = nearest_colour_costmap(&image(), &ctx, &bt).expect("costmap");
        assert_eq!(costs.len(), 16 * 8);
        // The grass costs the gap its strength asks for: logit(0.8) / 5.
        let grass = (0.8f32 / 0.2).ln() / 5.0;
        for y in 0..8 {
            for x in 0..16 {
                let want = if x < 8 { grass } else { 0.0 };
                let got = costs[y * 16 + x];
                assert!(
                    (got - want).abs() < 1e-6,
                    "pixel ({x}, {y}): {got}, want {want}"
                );
            }
        }
        // The grass patch covers the blue pixel (mean pulled towards blue), which is still
        // nearer to the grass patch than to the grey road.
        assert!((costs[3 * 16 + 3] - grass).abs() < 1e-6);
    }

    #[test]
    fn costs_follow_the_inverse_with_three_terrains() {
        let bt = BradleyTerry { beta: 5.0 };
        // Three vertical bands: red, green, blue; red < green (0.3), green < blue (0.3):
        // equal gaps, so green sits in the middle.
        let img = RgbImage::from_fn(24, 8, |x, _| match x / 8 {
            0 => image::Rgb([255, 0, 0]),
            1 => image::Rgb([0, 255, 0]),
            _ => image::Rgb([0, 0, 255]),
        });
        let r = Patch::rect(0, 0, 8, 8);
        let g = Patch::rect(8, 0, 8, 8);
        let b = Patch::rect(16, 0, 8, 8);
        let ctx = PreferenceContext::new(vec![
            ScaledPreference::new(r.clone(), g.clone(), 0.3).with_terrains(5, 6),
            ScaledPreference::new(g, b, 0.3).with_terrains(6, 7),
            // The red patch again under the same terrain id shares its node.
            ScaledPreference::new(r, Patch::rect(16, 0, 4, 4), 0.51).with_terrains(5, 7),
        ])
        .expect("context");
        let costs = nearest_colour_costmap(&img, &ctx, &bt).expect("costmap");
        // Least squares on the gaps a = logit(0.65) / 5 (red to green, green to blue) and
        // c = logit(0.755) / 5 (red to blue), red at 0: blue 2 (a + c) / 3, green half of it.
        let gap = |s: f32| ((1.0 + s) / (1.0 - s)).ln() / 5.0;
        let blue = 2.0 * (gap(0.3) + gap(0.51)) / 3.0;
        assert_eq!(costs[0], 0.0);
        assert!((costs[12] - blue / 2.0).abs() < 1e-5, "green {}", costs[12]);
        assert!((costs[23] - blue).abs() < 1e-5, "blue {}", costs[23]);
        // A context that does not fit the image is an error, not a panic.
        let outside = PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(20, 0, 8, 8),
            Patch::rect(0, 0, 8, 8),
            0.5,
        )
        .with_terrains(0, 1)])
        .expect("context");
        assert!(nearest_colour_costmap(&img, &outside, &bt).is_err());
    }
}
