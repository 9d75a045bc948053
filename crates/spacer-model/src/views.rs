//! Test-time views: the eight flips and right-angle rotations of an image (the dihedral group
//! of the square), [`Spacer::costmap_views`] averaging the costmaps of several views mapped
//! back onto the original pixels, and [`evaluate_views`] scoring that on a synthetic dataset.
//!
//! Not in the paper. Overhead terrain has no preferred orientation (training augments textures
//! with flips and rotations), so every view is an equally valid input; averaging them cancels
//! part of the frozen decoder's position-locked artefacts and of the network's variance, at the
//! price of one forward pass per view. Measured in docs/MODEL.md, "Test-time views".

use image::RgbImage;
use spacer_prefs::PreferenceContext;

use crate::infer::Spacer;
use crate::Costmap;
use crate::{Error, Result};

/// One element of the dihedral group of the square, as a pixel mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum View {
    /// The image as it is.
    Identity,
    /// Mirrored left to right.
    FlipX,
    /// Mirrored top to bottom.
    FlipY,
    /// Rotated by 180 degrees.
    Rot180,
    /// Mirrored about the main diagonal (width and height swap).
    Transpose,
    /// Rotated by 90 degrees clockwise.
    Rot90,
    /// Rotated by 90 degrees counter-clockwise.
    Rot270,
    /// Mirrored about the anti-diagonal.
    AntiTranspose,
}

impl View {
    /// All eight, the identity first.
    pub(crate) const ALL: [View; 8] = [
        View::Identity,
        View::FlipX,
        View::FlipY,
        View::Rot180,
        View::Transpose,
        View::Rot90,
        View::Rot270,
        View::AntiTranspose,
    ];

    /// The first `n` views in the order of the variants (1: the plain costmap, 4: the flips,
    /// 8: all);
    /// an error for other counts.
    pub fn first(n: usize) -> Result<&'static [View]> {
        match n {
            1 | 2 | 4 | 8 => Ok(&Self::ALL[..n]),
            _ => Err(Error::Input(format!(
                "{n} test-time views: use 1 (none), 2, 4 (flips) or 8 (flips and rotations)"
            ))),
        }
    }

    fn swaps_axes(self) -> bool {
        matches!(
            self,
            View::Transpose | View::Rot90 | View::Rot270 | View::AntiTranspose
        )
    }

    /// `(width, height)` of a `w x h` grid after this view.
    pub(crate) fn dims(self, w: u32, h: u32) -> (u32, u32) {
        if self.swaps_axes() {
            (h, w)
        } else {
            (w, h)
        }
    }

    /// The source pixel of a `w x h` grid that lands on pixel `(u, v)` of the viewed grid.
    pub(crate) fn source(self, w: u32, h: u32, u: u32, v: u32) -> (u32, u32) {
        match self {
            View::Identity => (u, v),
            View::FlipX => (w - 1 - u, v),
            View::FlipY => (u, h - 1 - v),
            View::Rot180 => (w - 1 - u, h - 1 - v),
            View::Transpose => (v, u),
            View::Rot90 => (v, h - 1 - u),
            View::Rot270 => (w - 1 - v, u),
            View::AntiTranspose => (w - 1 - v, h - 1 - u),
        }
    }

    /// The image seen through this view.
    pub(crate) fn apply(self, image: &RgbImage) -> RgbImage {
        let (w, h) = image.dimensions();
        let (vw, vh) = self.dims(w, h);
        RgbImage::from_fn(vw, vh, |u, v| {
            let (x, y) = self.source(w, h, u, v);
            *image.get_pixel(x, y)
        })
    }

    /// Maps `costs`, computed on the view of a `w x h` image, back onto the image's pixels.
    pub(crate) fn restore(self, costs: &[f32], w: u32, h: u32) -> Vec<f32> {
        let (vw, vh) = self.dims(w, h);
        let mut out = vec![0f32; (w * h) as usize];
        for v in 0..vh {
            for u in 0..vw {
                let (x, y) = self.source(w, h, u, v);
                out[(y * w + x) as usize] = costs[(v * vw + u) as usize];
            }
        }
        out
    }
}

impl Spacer {
    /// The mean of the costmaps of `views` of `image`, each mapped back onto the image's pixels.
    /// Each view sees its context patches through the same view. `[View::Identity]` is
    /// [`Spacer::costmap`].
    pub fn costmap_views(
        &self,
        image: &RgbImage,
        ctx: &PreferenceContext,
        views: &[View],
    ) -> Result<Costmap> {
        if views.is_empty() {
            return Err(Error::Input(
                "no test-time views given; use at least one".into(),
            ));
        }
        let (w, h) = image.dimensions();
        let mut sum = vec![0f64; (w * h) as usize];
        for &view in views {
            let batch = self.encode_context_viewed(image, ctx, view)?;
            let c = self.costmap_encoded(&view.apply(image), &batch)?;
            for (s, v) in sum.iter_mut().zip(view.restore(c.costs(), w, h)) {
                *s += f64::from(v);
            }
        }
        let k = views.len() as f64;
        Costmap::new(w, h, sum.into_iter().map(|s| (s / k) as f32).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_view_is_a_bijection_that_restore_undoes() {
        for (w, h) in [(1, 1), (3, 2), (5, 7), (8, 8)] {
            let grid: Vec<f32> = (0..w * h).map(|i| i as f32).collect();
            let image = RgbImage::from_fn(w, h, |x, y| {
                let i = y * w + x;
                image::Rgb([(i % 256) as u8, (i / 256) as u8, 0])
            });
            for view in View::ALL {
                let seen = view.apply(&image);
                let (vw, vh) = view.dims(w, h);
                assert_eq!(seen.dimensions(), (vw, vh));
                // The viewed image's pixel ids, restored, are the identity grid again.
                let ids: Vec<f32> = seen
                    .pixels()
                    .map(|p| f32::from(p[0]) + 256.0 * f32::from(p[1]))
                    .collect();
                assert_eq!(view.restore(&ids, w, h), grid, "{view:?} on {w}x{h}");
            }
        }
    }

    #[test]
    fn views_are_the_eight_distinct_symmetries() {
        let image = RgbImage::from_fn(3, 2, |x, y| image::Rgb([(3 * y + x) as u8, 0, 0]));
        let seen: std::collections::HashSet<Vec<u8>> = View::ALL
            .iter()
            .map(|v| v.apply(&image).into_raw())
            .collect();
        assert_eq!(seen.len(), 8);
        // Rot90 is clockwise: the top-left pixel goes to the top-right corner.
        let r = View::Rot90.apply(&image);
        assert_eq!(r.get_pixel(1, 0)[0], 0);
        assert_eq!(View::first(4).expect("4").len(), 4);
        assert!(View::first(3).is_err());
    }
}
