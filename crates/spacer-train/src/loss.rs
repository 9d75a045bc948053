//! The paper's loss: `L1 = sum_i Huber(mu_other(C_hat) - mu_pref(C_hat), logit((alpha_i + 1) / 2) / beta)` over the context, `L2 = Huber(C_hat, C_T)`, `L = L1 + lambda L2`.

use candle_core::{Device, Result, Tensor};
use spacer_prefs::BradleyTerry;

use spacer_model::LossMode;

/// One pair of a scene as the loss sees it: the two label ids and the strength.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossPair {
    /// Label id of the preferred (cheaper) terrain.
    pub preferred_label: u32,
    /// Label id of the other terrain.
    pub other_label: u32,
    /// Strength in [0, 1].
    pub strength: f32,
}

/// The supervision of one scene (or of the crop of it that was decoded).
#[derive(Debug, Clone)]
pub struct SceneTarget<'a> {
    /// Target costmap, row-major, `width * height`.
    pub costmap: &'a [f32],
    /// Label map, row-major, `width * height`.
    pub labels: &'a [u32],
    /// The context's pairs.
    pub pairs: &'a [LossPair],
}

/// The loss and its two terms.
#[derive(Debug, Clone)]
pub struct LossParts {
    /// `L1 + lambda L2` (or one term, per the mode), a scalar.
    pub total: Tensor,
    /// The preference term, summed over pairs, mean over scenes.
    pub l1: Tensor,
    /// The reconstruction term, mean over pixels and scenes.
    pub l2: Tensor,
    /// Pairs that entered L1 (both masks present in the decoded area).
    pub n_pairs: usize,
    /// The auxiliary latent term, unweighted (`None` when it is off or has no targets).
    pub latent: Option<Tensor>,
    /// The auxiliary normalised-MAE term, unweighted (`None` when it is off); see
    /// [`normalised_mae`].
    pub normalised: Option<Tensor>,
}

/// Huber loss `L_delta(x - y)` elementwise (PyTorch's `HuberLoss(reduction='none')`).
pub fn huber(x: &Tensor, y: &Tensor, delta: f64) -> Result<Tensor> {
    let a = (x - y)?.abs()?;
    let quad = a.clamp(0.0, delta)?;
    let lin = (&a - &quad)?;
    (quad.sqr()? * 0.5)? + (lin * delta)?
}

/// Loss settings.
#[derive(Debug, Clone, Copy)]
pub struct LossConfig {
    /// Which terms.
    pub mode: LossMode,
    /// Weight of L2.
    pub lambda: f64,
    /// Huber delta.
    pub delta: f64,
    /// The Bradley-Terry model of the dataset (target gap `logit((alpha + 1) / 2) / beta`).
    pub bradley_terry: BradleyTerry,
    /// Weight of the auxiliary latent term (0: the paper's loss); see
    /// [`spacer_model::TrainConfig::latent_weight`].
    pub latent_weight: f64,
    /// Weight of the auxiliary normalised-MAE term (0: the paper's loss); see
    /// [`spacer_model::TrainConfig::normalised_weight`].
    pub normalised_weight: f64,
}

/// The paper's evaluation metric as a loss: the mean absolute error between the target and the
/// prediction after the paper's min/max normalisation, per scene, averaged over the batch.
/// `pred` and `target` are `(b, h, w)`. The normalisation's range is the prediction's own lowest
/// and highest pixel (gradients reach them through candle's min/max), so the term pulls stray
/// extremes in, which plain L2 barely sees. A target without contrast (one cost) maps every pixel
/// to that cost and gives 0.
pub fn normalised_mae(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let (b, h, w) = pred.dims3()?;
    let p = pred.reshape((b, h * w))?;
    let t = target.reshape((b, h * w))?;
    let (pmin, pmax) = (p.min_keepdim(1)?, p.max_keepdim(1)?);
    let (tmin, tmax) = (t.min_keepdim(1)?.detach(), t.max_keepdim(1)?.detach());
    // The 1e-4 keeps a flat prediction's gradient finite; it moves a 0.5-wide range by 0.02 %.
    let scale = (tmax - &tmin)?.div(&((pmax - &pmin)? + 1e-4)?)?;
    let norm = p
        .broadcast_sub(&pmin)?
        .broadcast_mul(&scale)?
        .broadcast_add(&tmin)?;
    (norm - t)?.abs()?.mean_all()
}

/// Computes the loss of predicted costmaps `pred (b, h, w)` against `targets` (one per scene,
/// each `h * w`).
pub fn spacer_loss(pred: &Tensor, targets: &[SceneTarget], cfg: &LossConfig) -> Result<LossParts> {
    let (b, h, w) = pred.dims3()?;
    let hw = h * w;
    if targets.len() != b {
        candle_core::bail!("loss: {} targets for a batch of {b}", targets.len())
    }
    let dev: &Device = pred.device();
    // L2: mean Huber over every pixel of the batch.
    let mut flat_target = Vec::with_capacity(b * hw);
    for t in targets {
        if t.costmap.len() != hw || t.labels.len() != hw {
            candle_core::bail!(
                "loss: target of {} pixels and labels of {} for a {h}x{w} prediction",
                t.costmap.len(),
                t.labels.len()
            )
        }
        flat_target.extend_from_slice(t.costmap);
    }
    let target = Tensor::from_vec(flat_target, (b, h, w), dev)?;
    let l2 = huber(pred, &target, cfg.delta)?.mean_all()?;

    // L1: one row per pair over the whole batch, `+1/|s_other|` on the other mask and
    // `-1/|s_pref|` on the preferred one, so the row times the flattened prediction is the gap.
    let mut rows: Vec<f32> = Vec::new();
    let mut target_gaps = Vec::new();
    for (i, t) in targets.iter().enumerate() {
        for p in t.pairs {
            let n_pref = t.labels.iter().filter(|&&l| l == p.preferred_label).count();
            let n_other = t.labels.iter().filter(|&&l| l == p.other_label).count();
            if n_pref == 0 || n_other == 0 || p.preferred_label == p.other_label {
                continue;
            }
            let mut row = vec![0f32; b * hw];
            let (wp, wo) = (1.0 / n_pref as f32, 1.0 / n_other as f32);
            for (j, &l) in t.labels.iter().enumerate() {
                if l == p.preferred_label {
                    row[i * hw + j] = -wp;
                } else if l == p.other_label {
                    row[i * hw + j] = wo;
                }
            }
            rows.extend_from_slice(&row);
            target_gaps.push(cfg.bradley_terry.gap_from_strength(p.strength));
        }
    }
    let n_pairs = target_gaps.len();
    let l1 = if n_pairs == 0 {
        pred.sum_all()?.affine(0.0, 0.0)?
    } else {
        let m = Tensor::from_vec(rows, (n_pairs, b * hw), dev)?;
        let gaps = m.matmul(&pred.reshape((b * hw, 1))?)?.squeeze(1)?;
        let tg = Tensor::from_vec(target_gaps, n_pairs, dev)?;
        (huber(&gaps, &tg, cfg.delta)?.sum_all()? / b as f64)?
    };
    let mut total = match cfg.mode {
        LossMode::Both => (&l1 + (&l2 * cfg.lambda)?)?,
        LossMode::L1Only => l1.clone(),
        LossMode::L2Only => l2.clone(),
    };
    let normalised = if cfg.normalised_weight > 0.0 {
        let n = normalised_mae(pred, &target)?;
        total = (&total + (&n * cfg.normalised_weight)?)?;
        Some(n)
    } else {
        None
    };
    Ok(LossParts {
        total,
        l1,
        l2,
        n_pairs,
        latent: None,
        normalised,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huber_matches_the_definition() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::new(&[0.0f32, 0.5, 2.0, -3.0], &dev)?;
        let y = Tensor::zeros(4, candle_core::DType::F32, &dev)?;
        let v = huber(&x, &y, 1.0)?.to_vec1::<f32>()?;
        // PyTorch: torch.nn.HuberLoss(reduction='none')(x, 0) = [0, 0.125, 1.5, 2.5]
        assert_eq!(v, vec![0.0, 0.125, 1.5, 2.5]);
        Ok(())
    }

    #[test]
    fn loss_is_zero_when_gaps_and_pixels_match() -> Result<()> {
        let dev = Device::Cpu;
        let bt = BradleyTerry::new(5.0).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        // Two terrains, costs 0.2 and 0.6: strength from the forward model.
        let labels = vec![0u32, 0, 1, 1];
        let costmap = vec![0.2f32, 0.2, 0.6, 0.6];
        let strength = bt.strength_from_gap(0.4);
        let pairs = [LossPair {
            preferred_label: 0,
            other_label: 1,
            strength,
        }];
        let pred = Tensor::from_vec(costmap.clone(), (1, 2, 2), &dev)?;
        let t = SceneTarget {
            costmap: &costmap,
            labels: &labels,
            pairs: &pairs,
        };
        let cfg = LossConfig {
            mode: LossMode::Both,
            lambda: 1.0,
            delta: 1.0,
            bradley_terry: bt,
            latent_weight: 0.0,
            normalised_weight: 0.0,
        };
        let parts = spacer_loss(&pred, std::slice::from_ref(&t), &cfg)?;
        assert!(parts.total.to_scalar::<f32>()?.abs() < 1e-6);
        assert_eq!(parts.n_pairs, 1);
        // A flat prediction has gap 0: L1 = Huber(0 - 0.4) = 0.08.
        let flat = Tensor::from_vec(vec![0.4f32; 4], (1, 2, 2), &dev)?;
        let parts = spacer_loss(&flat, &[t], &cfg)?;
        assert!((parts.l1.to_scalar::<f32>()? - 0.08).abs() < 1e-5);
        // L2 = mean(0.5 * 0.2^2) = 0.02.
        assert!((parts.l2.to_scalar::<f32>()? - 0.02).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn normalised_mae_is_the_metric_and_reaches_the_stray_pixel() -> Result<()> {
        let dev = Device::Cpu;
        let truth = vec![0.2f32, 0.2, 0.6, 0.6, 0.6, 0.2];
        let target = Tensor::from_vec(truth.clone(), (1, 2, 3), &dev)?;
        // Any increasing affine map of the truth normalises back onto it.
        let affine: Vec<f32> = truth.iter().map(|&c| 2.5 * c - 0.3).collect();
        let pred = Tensor::from_vec(affine, (1, 2, 3), &dev)?;
        assert!(normalised_mae(&pred, &target)?.to_scalar::<f32>()? < 1e-4);
        // One overshooting pixel: the term equals crate::metrics' normalised MAE.
        let stray = vec![0.2f32, 0.2, 0.6, 1.0, 0.6, 0.2];
        let pred = candle_core::Var::from_vec(stray.clone(), (1, 2, 3), &dev)?;
        let n = normalised_mae(pred.as_tensor(), &target)?;
        let want = spacer_model::mae(&spacer_model::normalize_min_max(&stray, &truth), &truth);
        assert!(
            (f64::from(n.to_scalar::<f32>()?) - want).abs() < 1e-4,
            "{n} vs {want}"
        );
        // Its gradient lowers the stray pixel (the range's maximum).
        let g = n
            .backward()?
            .get(&pred)
            .expect("gradient")
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert!(g[3] > 0.0, "gradient {g:?}");
        // A target without contrast scores 0 whatever the prediction.
        let flat = Tensor::from_vec(vec![0.4f32; 6], (1, 2, 3), &dev)?;
        assert!(
            normalised_mae(pred.as_tensor(), &flat)?
                .to_scalar::<f32>()?
                .abs()
                < 1e-6
        );
        Ok(())
    }

    #[test]
    fn normalised_term_adds_its_weight_times_itself() -> Result<()> {
        let dev = Device::Cpu;
        let bt = BradleyTerry::new(5.0).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let labels = vec![0u32, 0, 1, 1];
        let costmap = vec![0.2f32, 0.2, 0.6, 0.6];
        let pairs = [LossPair {
            preferred_label: 0,
            other_label: 1,
            strength: 0.5,
        }];
        let t = SceneTarget {
            costmap: &costmap,
            labels: &labels,
            pairs: &pairs,
        };
        let pred = Tensor::from_vec(vec![0.1f32, 0.3, 0.5, 0.9], (1, 2, 2), &dev)?;
        let mut cfg = LossConfig {
            mode: LossMode::Both,
            lambda: 1.0,
            delta: 1.0,
            bradley_terry: bt,
            latent_weight: 0.0,
            normalised_weight: 0.0,
        };
        let paper = spacer_loss(&pred, std::slice::from_ref(&t), &cfg)?;
        assert!(paper.normalised.is_none());
        cfg.normalised_weight = 0.7;
        let with = spacer_loss(&pred, &[t], &cfg)?;
        let n = with.normalised.expect("term on").to_scalar::<f32>()?;
        assert!(n > 0.0);
        let added = with.total.to_scalar::<f32>()? - paper.total.to_scalar::<f32>()?;
        assert!((added - 0.7 * n).abs() < 1e-6, "added {added}, term {n}");
        Ok(())
    }
}
