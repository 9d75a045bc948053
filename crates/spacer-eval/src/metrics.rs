//! Costmap accuracy on labelled images: the ground-truth costmap of a label image, and the
//! total and per-class mean absolute error (after `spacer_model::normalize_min_max`, the
//! project's one normalisation).

use image::GrayImage;

use crate::legend::IGNORE_LABEL;

/// The ground-truth costmap of a label image under a class-cost lookup table (`NaN` where the
/// pixel is ignored or its class has no cost).
pub fn gt_costmap(labels: &GrayImage, lut: &[f32; 256]) -> Vec<f32> {
    labels
        .pixels()
        .map(|p| {
            if p.0[0] == IGNORE_LABEL {
                f32::NAN
            } else {
                lut[p.0[0] as usize]
            }
        })
        .collect()
}

/// Mean absolute error of one costmap, in total and per class.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaeResult {
    /// Over every pixel with a ground truth.
    pub total: f64,
    /// `(class_id, mae, pixel_count)` for every class present, sorted by class id.
    pub per_class: Vec<(u8, f64, u64)>,
}

/// MAE between a (normalised) prediction and the ground truth, over pixels with a ground truth.
pub fn mae_by_class(pred: &[f32], gt: &[f32], labels: &GrayImage) -> MaeResult {
    assert_eq!(pred.len(), gt.len(), "costmaps of different sizes");
    let mut sum = [0f64; 256];
    let mut count = [0u64; 256];
    for ((&p, &g), l) in pred.iter().zip(gt).zip(labels.pixels()) {
        if g.is_finite() {
            sum[l.0[0] as usize] += (p as f64 - g as f64).abs();
            count[l.0[0] as usize] += 1;
        }
    }
    let total_count: u64 = count.iter().sum();
    let total_sum: f64 = sum.iter().sum();
    let per_class = (0..256)
        .filter(|&c| count[c] > 0)
        .map(|c| (c as u8, sum[c] / count[c] as f64, count[c]))
        .collect();
    MaeResult {
        total: if total_count > 0 {
            total_sum / total_count as f64
        } else {
            f64::NAN
        },
        per_class,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_matches_gt_range_and_is_affine_invariant() {
        let gt = vec![0.2, 0.8, f32::NAN, 0.5];
        let pred = vec![10.0, 30.0, 100.0, 20.0];
        let n = spacer_model::normalize_min_max(&pred, &gt);
        assert!((n[0] - 0.2).abs() < 1e-6 && (n[1] - 0.8).abs() < 1e-6);
        assert!((n[3] - 0.5).abs() < 1e-6);
        let scaled: Vec<f32> = pred.iter().map(|p| 3.0 * p - 7.0).collect();
        let n2 = spacer_model::normalize_min_max(&scaled, &gt);
        for (a, b) in n.iter().zip(&n2) {
            assert!((a - b).abs() < 1e-5);
        }
        let flat = spacer_model::normalize_min_max(&[1.0; 4], &gt);
        assert!(flat.iter().all(|v| (v - 0.5).abs() < 1e-6));
    }

    #[test]
    fn mae_counts_only_labelled_pixels() {
        let labels = GrayImage::from_raw(4, 1, vec![1, 1, 2, IGNORE_LABEL]).expect("size");
        let gt = vec![0.0, 0.0, 1.0, f32::NAN];
        let pred = vec![0.5, 0.0, 0.5, 9.0];
        let m = mae_by_class(&pred, &gt, &labels);
        assert!((m.total - 1.0 / 3.0).abs() < 1e-9);
        let classes: Vec<(u8, u64)> = m.per_class.iter().map(|&(c, _, n)| (c, n)).collect();
        assert_eq!(
            classes,
            vec![(1, 2), (2, 1)],
            "the ignored pixel has no class"
        );
        assert!((m.per_class[0].1 - 0.25).abs() < 1e-9);
        assert!((m.per_class[1].1 - 0.5).abs() < 1e-9);
    }
}
