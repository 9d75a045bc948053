//! Small raster operations on row-major `f32` grids and label images: hole filling, area
//! downsampling and the oracle at the latent grid.

use std::collections::VecDeque;

use image::GrayImage;

use crate::legend::IGNORE_LABEL;

/// Fills the non-finite cells of a grid with the value of the nearest finite cell (breadth-first
/// over 4-neighbours, ties broken by visiting order, so deterministic). A grid without any
/// finite cell is filled with `fallback`.
pub(crate) fn fill_nearest(values: &[f32], w: usize, h: usize, fallback: f32) -> Vec<f32> {
    assert_eq!(values.len(), w * h, "grid size mismatch");
    let mut out = values.to_vec();
    let mut queue = VecDeque::new();
    let mut seen = vec![false; w * h];
    for (i, v) in values.iter().enumerate() {
        if v.is_finite() {
            seen[i] = true;
            queue.push_back(i);
        }
    }
    if queue.is_empty() {
        return vec![fallback; w * h];
    }
    while let Some(i) = queue.pop_front() {
        let (x, y) = (i % w, i / w);
        let mut visit = |j: usize| {
            if !seen[j] {
                seen[j] = true;
                out[j] = out[i];
                queue.push_back(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < w {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - w);
        }
        if y + 1 < h {
            visit(i + w);
        }
    }
    out
}

/// Area-average downsampling of a grid to `(nw, nh)` (each output cell averages the input cells
/// whose centres fall inside it).
pub(crate) fn downsample_mean(
    values: &[f32],
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    assert_eq!(values.len(), w * h, "grid size mismatch");
    let mut sum = vec![0f64; nw * nh];
    let mut count = vec![0u32; nw * nh];
    for y in 0..h {
        let oy = (y * nh / h).min(nh - 1);
        for x in 0..w {
            let ox = (x * nw / w).min(nw - 1);
            sum[oy * nw + ox] += values[y * w + x] as f64;
            count[oy * nw + ox] += 1;
        }
    }
    sum.iter()
        .zip(&count)
        .map(|(&s, &c)| if c > 0 { (s / c as f64) as f32 } else { 0.0 })
        .collect()
}

/// The oracle at the latent grid: every `cell x cell` block takes the cost of its most frequent
/// labelled class (ties to the lower id), blocks without labels stay `NaN`; then the block grid
/// is expanded back to pixels. This is the best any method that decides per latent cell can do.
pub fn oracle_costmap(labels: &GrayImage, lut: &[f32; 256], cell: u32) -> Vec<f32> {
    let (w, h) = labels.dimensions();
    let (cw, ch) = (w.div_ceil(cell), h.div_ceil(cell));
    let mut block_cost = vec![f32::NAN; (cw * ch) as usize];
    for by in 0..ch {
        for bx in 0..cw {
            let mut counts = [0u32; 256];
            for y in by * cell..((by + 1) * cell).min(h) {
                for x in bx * cell..((bx + 1) * cell).min(w) {
                    let l = labels.get_pixel(x, y).0[0];
                    if l != IGNORE_LABEL && lut[l as usize].is_finite() {
                        counts[l as usize] += 1;
                    }
                }
            }
            let (best, n) = counts
                .iter()
                .enumerate()
                .fold(
                    (0usize, 0u32),
                    |acc, (c, &n)| if n > acc.1 { (c, n) } else { acc },
                );
            if n > 0 {
                block_cost[(by * cw + bx) as usize] = lut[best];
            }
        }
    }
    let filled = fill_nearest(&block_cost, cw as usize, ch as usize, 0.5);
    let mut out = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            out.push(filled[((y / cell) * cw + x / cell) as usize]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_takes_nearest() {
        let v = vec![1.0, f32::NAN, f32::NAN, f32::NAN, 5.0];
        let f = fill_nearest(&v, 5, 1, 0.0);
        assert_eq!(f, vec![1.0, 1.0, 1.0, 5.0, 5.0]);
        assert_eq!(fill_nearest(&[f32::NAN; 3], 3, 1, 0.25), vec![0.25; 3]);
    }

    #[test]
    fn downsample_averages_blocks() {
        let v: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let d = downsample_mean(&v, 4, 4, 2, 2);
        assert_eq!(d, vec![2.5, 4.5, 10.5, 12.5]);
    }

    #[test]
    fn oracle_is_exact_on_block_aligned_labels() {
        let labels = GrayImage::from_fn(16, 8, |x, _| image::Luma([if x < 8 { 1 } else { 2 }]));
        let mut lut = [f32::NAN; 256];
        lut[1] = 0.0;
        lut[2] = 1.0;
        let o = oracle_costmap(&labels, &lut, 8);
        let gt: Vec<f32> = labels.pixels().map(|p| lut[p.0[0] as usize]).collect();
        assert_eq!(o, gt);
    }
}
