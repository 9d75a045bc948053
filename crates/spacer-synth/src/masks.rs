//! Segmentation masks from diamond-square fields: a hard label map that partitions the image.

use rand::Rng;

use crate::heightmap::{diamond_square, level_for_side};
use crate::{Error, Result};

/// How a label map is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskConfig {
    /// Number of regions (labels `0..k`), 1 to 255.
    pub k: usize,
    /// Diamond-square roughness in (0, 1]: the amplitude kept per halving of scale.
    pub roughness: f32,
    /// Smallest area of a region as a fraction of the image, in [0, 1/k].
    pub min_region_frac: f32,
    /// Draws of k fresh fields before falling back to equal-area bands of one field.
    pub max_attempts: u32,
}

/// A hard label map: every pixel carries exactly one label in `0..n_labels`, so the masks
/// `labels == l` are disjoint and cover the image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    width: u32,
    height: u32,
    n_labels: usize,
    labels: Vec<u8>,
}

impl LabelMap {
    /// A label map from row-major labels; errors when the length or a label is out of range.
    pub fn new(width: u32, height: u32, n_labels: usize, labels: Vec<u8>) -> Result<Self> {
        let expected = width as usize * height as usize;
        if labels.len() != expected {
            return Err(Error::InvalidConfig {
                field: "labels",
                reason: format!("has {} entries for a {width} x {height} map", labels.len()),
            });
        }
        if let Some(bad) = labels.iter().find(|&&l| usize::from(l) >= n_labels) {
            return Err(Error::InvalidConfig {
                field: "labels",
                reason: format!("holds label {bad} but the map has only {n_labels} labels"),
            });
        }
        Ok(Self {
            width,
            height,
            n_labels,
            labels,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of labels.
    pub fn n_labels(&self) -> usize {
        self.n_labels
    }

    /// The labels, row-major.
    pub fn labels(&self) -> &[u8] {
        &self.labels
    }

    /// The label of pixel `(x, y)`.
    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.labels[y as usize * self.width as usize + x as usize]
    }

    /// Pixel count of each label.
    pub fn areas(&self) -> Vec<usize> {
        label_areas(&self.labels, self.n_labels)
    }

    /// Number of 4-neighbour pixel pairs whose labels differ: the length of all boundaries.
    pub fn boundary_length(&self) -> usize {
        let w = self.width as usize;
        let h = self.height as usize;
        let mut count = 0;
        for y in 0..h {
            let row = &self.labels[y * w..(y + 1) * w];
            count += row.windows(2).filter(|p| p[0] != p[1]).count();
            if y + 1 < h {
                let next = &self.labels[(y + 1) * w..(y + 2) * w];
                count += row.iter().zip(next).filter(|(a, b)| a != b).count();
            }
        }
        count
    }

    /// For each pixel, the side of the largest square of `label` pixels whose bottom-right
    /// corner it is (0 where the pixel is not `label`), row-major; a `side x side` patch with
    /// top-left `(x, y)` lies inside the region exactly when the entry at
    /// `(x + side - 1, y + side - 1)` is at least `side`.
    pub fn square_sides(&self, label: u8) -> Vec<u16> {
        let w = self.width as usize;
        let h = self.height as usize;
        let mut sides = vec![0u16; w * h];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if self.labels[i] != label {
                    continue;
                }
                sides[i] = if x == 0 || y == 0 {
                    1
                } else {
                    1 + sides[i - 1].min(sides[i - w]).min(sides[i - w - 1])
                };
            }
        }
        sides
    }

    /// The summed-area table of `labels == label`, of size `(width + 1) x (height + 1)`.
    pub fn integral(&self, label: u8) -> IntegralImage {
        let w = self.width as usize;
        let h = self.height as usize;
        let stride = w + 1;
        let mut sums = vec![0u32; stride * (h + 1)];
        for y in 0..h {
            let mut row_sum = 0u32;
            for x in 0..w {
                row_sum += u32::from(self.labels[y * w + x] == label);
                sums[(y + 1) * stride + x + 1] = sums[y * stride + x + 1] + row_sum;
            }
        }
        IntegralImage { stride, sums }
    }
}

/// A summed-area table over a binary mask.
#[derive(Debug, Clone)]
pub struct IntegralImage {
    stride: usize,
    sums: Vec<u32>,
}

impl IntegralImage {
    /// Number of mask pixels in the rectangle `[x, x + w) x [y, y + h)`.
    pub fn rect_sum(&self, x: usize, y: usize, w: usize, h: usize) -> u32 {
        let s = self.stride;
        self.sums[(y + h) * s + x + w] + self.sums[y * s + x]
            - self.sums[y * s + x + w]
            - self.sums[(y + h) * s + x]
    }
}

fn label_areas(labels: &[u8], n_labels: usize) -> Vec<usize> {
    let mut areas = vec![0usize; n_labels];
    for &l in labels {
        areas[usize::from(l)] += 1;
    }
    areas
}

/// Draws a label map of `width x height` pixels with `cfg.k` regions.
///
/// Each region owns one diamond-square field, standardised to zero mean and unit variance, and
/// a pixel takes the label of the highest field there (plus a per-region offset), so regions are
/// fractal blobs that may touch any other region. When a region covers less than
/// `min_region_frac` of the image its offset is raised just enough for it to win that many
/// pixels (the pixels where it trails the leader least), and the areas are recounted; this
/// repeats up to `4 * k` times. If that fails, the fields are redrawn (up to `max_attempts`
/// draws in all); after that the map falls back to `k` equal-area bands of a single field's
/// height ranks, which always meets the minimum.
pub fn generate_label_map(
    width: u32,
    height: u32,
    cfg: &MaskConfig,
    rng: &mut impl Rng,
) -> Result<LabelMap> {
    if cfg.k == 0 || cfg.k > 255 {
        return Err(Error::InvalidConfig {
            field: "k",
            reason: format!("is {}; give 1 to 255 regions", cfg.k),
        });
    }
    if !(cfg.roughness > 0.0 && cfg.roughness <= 1.0) {
        return Err(Error::InvalidConfig {
            field: "roughness",
            reason: format!("is {}; give a value in (0, 1]", cfg.roughness),
        });
    }
    let n_pixels = width as usize * height as usize;
    if n_pixels < cfg.k {
        return Err(Error::InvalidConfig {
            field: "size",
            reason: format!("{width} x {height} has fewer pixels than k = {}", cfg.k),
        });
    }
    let k = cfg.k;
    let min_frac = cfg.min_region_frac.clamp(0.0, 1.0 / k as f32);
    let min_area = ((min_frac * n_pixels as f32).ceil() as usize).max(1);
    let level = level_for_side(width.max(height) as usize);
    let w = width as usize;
    let h = height as usize;
    let mut labels = vec![0u8; n_pixels];
    // fields[l * n_pixels + i]: region l's standardised height at pixel i.
    let mut fields = vec![0.0f32; k * n_pixels];
    let mut margins = vec![0.0f32; n_pixels];
    for _ in 0..cfg.max_attempts {
        for l in 0..k {
            let field = diamond_square(level, cfg.roughness, rng);
            let dst = &mut fields[l * n_pixels..(l + 1) * n_pixels];
            for y in 0..h {
                for x in 0..w {
                    dst[y * w + x] = field.get(x, y);
                }
            }
            let mean = dst.iter().map(|&v| f64::from(v)).sum::<f64>() / n_pixels as f64;
            let var = dst
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / n_pixels as f64;
            let inv_std = if var > 1e-12 { 1.0 / var.sqrt() } else { 1.0 };
            for v in dst.iter_mut() {
                *v = ((f64::from(*v) - mean) * inv_std) as f32;
            }
        }
        let mut offsets = vec![0.0f32; k];
        for _ in 0..4 * k {
            assign(&fields, &offsets, n_pixels, &mut labels);
            let areas = label_areas(&labels, k);
            let Some((small, _)) = areas
                .iter()
                .enumerate()
                .filter(|(_, &a)| a < min_area)
                .min_by_key(|(_, &a)| a)
            else {
                return LabelMap::new(width, height, k, labels);
            };
            // Margin by which `small` trails the best other region at each pixel; raising its
            // offset past the min_area-th smallest margin makes it win at least min_area pixels.
            for (i, m) in margins.iter_mut().enumerate() {
                let own = fields[small * n_pixels + i] + offsets[small];
                let best_other = (0..k)
                    .filter(|&l| l != small)
                    .map(|l| fields[l * n_pixels + i] + offsets[l])
                    .fold(f32::NEG_INFINITY, f32::max);
                *m = best_other - own;
            }
            let (_, nth, _) = margins.select_nth_unstable_by(min_area - 1, f32::total_cmp);
            offsets[small] += *nth + 1e-4;
        }
        assign(&fields, &offsets, n_pixels, &mut labels);
        if label_areas(&labels, k).iter().all(|&a| a >= min_area) {
            return LabelMap::new(width, height, k, labels);
        }
    }
    // Fallback: equal-area bands of one field, by the rank of each pixel's height.
    let field = diamond_square(level, cfg.roughness, rng);
    let mut order: Vec<usize> = (0..n_pixels).collect();
    let height_at = |i: usize| field.get(i % w, i / w);
    order.sort_by(|&a, &b| height_at(a).total_cmp(&height_at(b)).then(a.cmp(&b)));
    for (rank, &i) in order.iter().enumerate() {
        labels[i] = (rank * k / n_pixels) as u8;
    }
    LabelMap::new(width, height, k, labels)
}

/// Labels each pixel with the region whose field plus offset is highest (lowest label on ties).
fn assign(fields: &[f32], offsets: &[f32], n_pixels: usize, labels: &mut [u8]) {
    for (i, label) in labels.iter_mut().enumerate() {
        let mut best = 0usize;
        let mut best_v = fields[i] + offsets[0];
        for (l, &o) in offsets.iter().enumerate().skip(1) {
            let v = fields[l * n_pixels + i] + o;
            if v > best_v {
                best_v = v;
                best = l;
            }
        }
        *label = best as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn integral_counts_rectangles() {
        let labels = vec![0, 1, 1, 0, 1, 1, 0, 0, 0];
        let map = LabelMap::new(3, 3, 2, labels).expect("valid map");
        let ii = map.integral(1);
        assert_eq!(ii.rect_sum(0, 0, 3, 3), 4);
        assert_eq!(ii.rect_sum(1, 0, 2, 2), 4);
        assert_eq!(ii.rect_sum(0, 2, 3, 1), 0);
        assert_eq!(map.boundary_length(), 4);
    }

    #[test]
    fn fallback_meets_the_minimum_area() {
        let cfg = MaskConfig {
            k: 6,
            roughness: 0.5,
            min_region_frac: 1.0 / 6.0,
            max_attempts: 0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let map = generate_label_map(60, 40, &cfg, &mut rng).expect("map");
        assert!(map.areas().iter().all(|&a| a == 400), "{:?}", map.areas());
    }

    #[test]
    fn rejects_bad_k() {
        let cfg = MaskConfig {
            k: 0,
            roughness: 0.5,
            min_region_frac: 0.0,
            max_attempts: 1,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(generate_label_map(8, 8, &cfg, &mut rng).is_err());
    }
}
