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

    /// [`Self::apply`]; `simd`: whether the rows may run lane-parallel (where the CPU has
    /// AVX-512F). The bits are the same either way.
    fn apply_with(&self, costs: &[f32], image: &RgbImage, simd: bool) -> Vec<f32> {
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
        let window = Window {
            rgb: image.as_raw(),
            costs,
            w,
            h,
            r,
            spatial: &spatial,
            colour_weight: &colour_weight,
        };
        #[cfg(target_arch = "x86_64")]
        let planes = simd.then(|| planar(window.rgb));
        let mut out = vec![0f32; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let mut x = 0;
            #[cfg(target_arch = "x86_64")]
            if let Some(planes) = &planes {
                // SAFETY: `planes` exists only where the CPU has AVX-512F (`simd`).
                x = unsafe { avx512::interior(&window, planes, y, row) };
            }
            // The rest of the row (all of it without AVX-512), pixel by pixel.
            for (x, o) in row.iter_mut().enumerate().skip(x) {
                *o = window.pixel(x, y);
            }
        });
        out
    }

    /// `costs` (row-major, the image's size) filtered with weights
    /// `exp(-|d|^2 / 2 sigma_px^2 - |I(x) - I(y)|^2 / 2 sigma_colour^2)` over the window;
    /// sixteen pixels at a time where the CPU has AVX-512F.
    pub(crate) fn apply(&self, costs: &[f32], image: &RgbImage) -> Vec<f32> {
        self.apply_with(costs, image, avx512_available())
    }
}

/// Whether the CPU has AVX-512F, for the lane-parallel rows.
fn avx512_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The image's channels, one plane each, so that sixteen neighbouring pixels of one channel
/// are one load.
#[cfg(target_arch = "x86_64")]
fn planar(rgb: &[u8]) -> [Vec<u8>; 3] {
    let plane = |c: usize| rgb.iter().skip(c).step_by(3).copied().collect();
    [plane(0), plane(1), plane(2)]
}

/// What every pixel's window reads.
struct Window<'a> {
    rgb: &'a [u8],
    costs: &'a [f32],
    w: usize,
    h: usize,
    r: usize,
    /// The spatial weights of the `(2r + 1)^2` taps, row by row.
    spatial: &'a [f32],
    /// The colour weight of each squared 8-bit colour distance (zero past its end).
    colour_weight: &'a [f32],
}

impl Window<'_> {
    /// The filtered cost of pixel `(x, y)`: the taps row by row, left to right, each weighing
    /// `spatial * colour`; the lane-parallel rows keep this order and these operations, so that
    /// both give the same bits.
    fn pixel(&self, x: usize, y: usize) -> f32 {
        let (w, r, rgb) = (self.w, self.r, self.rgb);
        let side = 2 * r + 1;
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(self.h - 1));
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
            let window = self.spatial[k0..k0 + taps]
                .iter()
                .zip(rgb[(yy * w + x0) * 3..(yy * w + x1 + 1) * 3].chunks_exact(3))
                .zip(&self.costs[yy * w + x0..=yy * w + x1]);
            for ((s, c), cost) in window {
                let d2 = (i32::from(c[0]) - cr).pow(2)
                    + (i32::from(c[1]) - cg).pow(2)
                    + (i32::from(c[2]) - cb).pow(2);
                let cw = self.colour_weight.get(d2 as usize).copied().unwrap_or(0.0);
                let wgt = s * cw;
                sum += wgt * cost;
                norm += wgt;
            }
        }
        // The centre's own weight is 1, so `norm` is never zero.
        sum / norm
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::Window;

    /// Filters the pixels of row `y` whose whole window lies inside the image's columns, sixteen
    /// at a time (one lane each, the taps in [`Window::pixel`]'s order and operations), into
    /// `row`, and the `r` pixels before them one by one; returns the column from which the
    /// pixel-by-pixel filter must fill the rest (0 for an image too narrow for a block).
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `planes` must be [`super::planar`] of `win.rgb`, and `row`
    /// row `y` of the output (`win.w` values).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn interior(
        win: &Window,
        planes: &[Vec<u8>; 3],
        y: usize,
        row: &mut [f32],
    ) -> usize {
        let (w, r) = (win.w, win.r);
        let side = 2 * r + 1;
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(win.h - 1));
        // The first column whose window is inside, and the blocks of 16 that end inside.
        let first = r;
        if w < 2 * r + 16 {
            return 0;
        }
        let blocks = (w - 2 * r) / 16;
        let len = win.colour_weight.len() as i32;
        // SAFETY (every load below): block `b` covers columns `first + 16 b ..+ 16`, whose
        // taps `-r..=r` stay inside `0..w` (`first + 16 blocks + r <= w`), on rows
        // `y0..=y1` inside the image; the planes and the costs have `w * h` entries, and the
        // gather reads only table entries below `len` (masked).
        let load8 = |p: &[u8], at: usize| unsafe {
            _mm512_cvtepu8_epi32(_mm_loadu_si128(p.as_ptr().add(at).cast()))
        };
        for b in 0..blocks {
            let x = first + 16 * b;
            let at = y * w + x;
            let (cr, cg, cb) = (
                load8(&planes[0], at),
                load8(&planes[1], at),
                load8(&planes[2], at),
            );
            let (mut sum, mut norm) = (_mm512_setzero_ps(), _mm512_setzero_ps());
            for yy in y0..=y1 {
                let k0 = (yy + r - y) * side;
                for t in 0..side {
                    let p = yy * w + x + t - r;
                    let dr = _mm512_sub_epi32(load8(&planes[0], p), cr);
                    let dg = _mm512_sub_epi32(load8(&planes[1], p), cg);
                    let db = _mm512_sub_epi32(load8(&planes[2], p), cb);
                    let d2 = _mm512_add_epi32(
                        _mm512_add_epi32(_mm512_mullo_epi32(dr, dr), _mm512_mullo_epi32(dg, dg)),
                        _mm512_mullo_epi32(db, db),
                    );
                    let inside = _mm512_cmplt_epi32_mask(d2, _mm512_set1_epi32(len));
                    // SAFETY: only lanes with `d2 < len` read the table.
                    let cw = unsafe {
                        _mm512_mask_i32gather_ps::<4>(
                            _mm512_setzero_ps(),
                            inside,
                            d2,
                            win.colour_weight.as_ptr().cast(),
                        )
                    };
                    let wgt = _mm512_mul_ps(_mm512_set1_ps(win.spatial[k0 + t]), cw);
                    // SAFETY: see above; 16 costs from `p`.
                    let cost = unsafe { _mm512_loadu_ps(win.costs.as_ptr().add(p)) };
                    sum = _mm512_add_ps(sum, _mm512_mul_ps(wgt, cost));
                    norm = _mm512_add_ps(norm, wgt);
                }
            }
            let o = _mm512_div_ps(sum, norm);
            // SAFETY: columns `x..x + 16` of `row` (`x + 16 <= w - r`).
            unsafe { _mm512_storeu_ps(row.as_mut_ptr().add(x), o) };
        }
        for (x, o) in row.iter_mut().enumerate().take(first) {
            *o = win.pixel(x, y);
        }
        first + 16 * blocks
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

    /// The lane-parallel rows give the pixel-by-pixel filter's bits, at every width (blocks,
    /// borders and images too narrow for a block) and radius.
    #[test]
    fn the_lane_parallel_rows_give_the_same_bits() {
        if !avx512_available() {
            eprintln!("no AVX-512F: only the pixel-by-pixel filter runs here");
            return;
        }
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (w, h) in [(5u32, 4u32), (16, 3), (33, 9), (47, 20), (70, 11)] {
            // Regions of like colour with noise, so that the colour weights vary.
            let img = RgbImage::from_fn(w, h, |x, y| {
                let base = if (x / 7 + y / 5) % 2 == 0 { 60u8 } else { 170 };
                let n = (next() % 40) as u8;
                image::Rgb([base + n, base / 2 + n, 255 - base - n])
            });
            let costs: Vec<f32> = (0..w * h).map(|_| (next() % 1000) as f32 / 999.0).collect();
            for radius_px in [1, 3, 8] {
                let f = EdgeSmoothing {
                    radius_px,
                    sigma_px: 2.5,
                    sigma_colour: 0.1,
                };
                let wide = f.apply_with(&costs, &img, true);
                let narrow = f.apply_with(&costs, &img, false);
                let same = wide
                    .iter()
                    .zip(&narrow)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{w} x {h}, radius {radius_px}");
            }
        }
    }
}
