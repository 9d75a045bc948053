//! Edge-aware smoothing of the costmap: a joint bilateral filter guided by the image's colours.
//!
//! The costmap is linear in the pixels' assignments, so averaging costs over neighbours of like
//! colour is averaging their assignments: a pixel that alone looks like another terrain takes
//! its region's cost, while a border between unlike colours stays sharp.

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The joint bilateral filter's settings (`anchor.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeSmoothing {
    /// Half-width of the square window, in pixels.
    pub radius_px: u32,
    /// Width of the spatial Gaussian, in pixels.
    pub sigma_px: f32,
    /// Width of the colour Gaussian on RGB in [0, 1] (Euclidean over the three channels).
    pub sigma_colour: f32,
}

impl EdgeSmoothing {
    /// The setting chosen on the real validation sets (`docs/MODEL.md`, "Edge-aware
    /// smoothing"): a 17 x 17 window, spatial width 5 px, colour width 0.1.
    pub const RECOMMENDED: Self = Self {
        radius_px: 8,
        sigma_px: 5.0,
        sigma_colour: 0.1,
    };

    /// Whether every field is in range: the radius at most 16 pixels, both widths positive.
    pub(crate) fn is_valid(&self) -> bool {
        self.radius_px <= 16
            && self.sigma_px.is_finite()
            && self.sigma_px > 0.0
            && self.sigma_colour.is_finite()
            && self.sigma_colour > 0.0
    }

    /// `costs` (row-major, the image's size) filtered with weights
    /// `exp(-|d|^2 / 2 sigma_px^2 - |I(x) - I(y)|^2 / 2 sigma_colour^2)` over the window.
    pub(crate) fn apply(&self, costs: &[f32], image: &RgbImage) -> Vec<f32> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        debug_assert_eq!(costs.len(), w * h);
        let r = self.radius_px;
        if r == 0 {
            return costs.to_vec();
        }
        let r = r as usize;
        let side = 2 * r + 1;
        let spatial: Vec<f32> = (0..side * side)
            .map(|k| {
                let (dx, dy) = ((k % side) as f32 - r as f32, (k / side) as f32 - r as f32);
                (-(dx * dx + dy * dy) / (2.0 * self.sigma_px * self.sigma_px)).exp()
            })
            .collect();
        // On 8-bit differences, so that no float copy of the image is made, and through a table
        // of the colour weight for each squared difference, so that no tap evaluates an
        // exponential. The table ends where the weight falls below 1e-7 of the centre's, so that
        // it stays in cache; a tap beyond it weighs nothing.
        let inv_colour = 1.0 / (2.0 * (self.sigma_colour * 255.0).powi(2));
        let colour_weight: Vec<f32> = (0..=3 * 255 * 255)
            .map(|d2: i32| (-(d2 as f32) * inv_colour).exp())
            .take_while(|&v| v >= 1e-7)
            .collect();
        let rgb = image.as_raw();
        let mut out = vec![0f32; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
            for (x, o) in row.iter_mut().enumerate() {
                let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
                let centre = &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
                let (cr, cg, cb) = (
                    i32::from(centre[0]),
                    i32::from(centre[1]),
                    i32::from(centre[2]),
                );
                let (mut sum, mut norm) = (0f32, 0f32);
                for yy in y0..=y1 {
                    let k0 = (yy + r - y) * side + (x0 + r - x);
                    let taps = x1 - x0 + 1;
                    let window = spatial[k0..k0 + taps]
                        .iter()
                        .zip(rgb[(yy * w + x0) * 3..(yy * w + x1 + 1) * 3].chunks_exact(3))
                        .zip(&costs[yy * w + x0..=yy * w + x1]);
                    for ((s, c), cost) in window {
                        let d2 = (i32::from(c[0]) - cr).pow(2)
                            + (i32::from(c[1]) - cg).pow(2)
                            + (i32::from(c[2]) - cb).pow(2);
                        let cw = colour_weight.get(d2 as usize).copied().unwrap_or(0.0);
                        let wgt = s * cw;
                        sum += wgt * cost;
                        norm += wgt;
                    }
                }
                // The centre's own weight is 1, so `norm` is never zero.
                *o = sum / norm;
            }
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_halves(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, _| {
            if x < w / 2 {
                image::Rgb([20, 120, 30])
            } else {
                image::Rgb([200, 190, 180])
            }
        })
    }

    #[test]
    fn a_lone_pixel_takes_its_regions_cost_and_the_border_stays_sharp() {
        let (w, h) = (16u32, 8u32);
        let img = two_halves(w, h);
        let mut costs: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 0.0 } else { 1.0 })
            .collect();
        let lone = (3 * w + 3) as usize;
        costs[lone] = 1.0;
        let f = EdgeSmoothing {
            radius_px: 3,
            sigma_px: 2.0,
            sigma_colour: 0.1,
        };
        let out = f.apply(&costs, &img);
        assert!(out[lone] < 0.1, "the lone pixel keeps {}", out[lone]);
        let (left, right) = (3 * w as usize + 7, 3 * w as usize + 8);
        assert!(
            out[left] < 0.05 && out[right] > 0.95,
            "{} {}",
            out[left],
            out[right]
        );
    }

    #[test]
    fn a_uniform_image_is_a_gaussian_blur_that_keeps_a_flat_costmap() {
        let img = RgbImage::from_pixel(9, 9, image::Rgb([90, 90, 90]));
        let flat = vec![0.25f32; 81];
        let f = EdgeSmoothing {
            radius_px: 2,
            sigma_px: 1.0,
            sigma_colour: 0.05,
        };
        assert!(f.apply(&flat, &img).iter().all(|v| (v - 0.25).abs() < 1e-6));
        let mut spike = vec![0f32; 81];
        spike[40] = 1.0;
        let out = f.apply(&spike, &img);
        assert!(out[40] < 1.0 && out[41] > 0.0 && (out[41] - out[39]).abs() < 1e-6);
    }
}
