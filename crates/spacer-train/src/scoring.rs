//! Scoring on held-out synthetic scenes: a checkpoint's metrics, the floors the frozen decoder
//! and the context oracle set, the nearest-patch reference, and multi-view inference.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use spacer_model::{
    EvalMetrics, HeadKind, MetricAccumulator, RefineConfig, Spacer, SpacerNet, View,
};
use spacer_nn::TinyAutoencoder;
use spacer_prefs::BradleyTerry;
use spacer_synth::Dataset;

use crate::latent_cache::{LatentSet, SceneRecord};
use crate::train::{evaluate_inner, loss_config, EVAL_BATCH};
use crate::Result;
/// What `cargo xtask score` measures: the checkpoint's metrics and, for the decoder head, the frozen
/// decoder's own floor on the same scenes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckpointEval {
    /// The checkpoint's metrics (whole costmaps, the paper's min/max normalisation).
    pub metrics: EvalMetrics,
    /// The same metrics for the true costmap drawn grey, encoded and decoded by the frozen
    /// autoencoder ([`decoder_floor`]); `None` for the light head.
    pub decoder_floor: Option<EvalMetrics>,
    /// The context-only oracle's metrics ([`context_oracle_floor`]): the levels that the
    /// context alone implies, painted exactly. `None` in files written before it existed.
    #[serde(default)]
    pub context_oracle: Option<EvalMetrics>,
    /// The same oracle drawn grey, encoded and decoded by the frozen autoencoder; `None` for
    /// the light head and in older files.
    #[serde(default)]
    pub context_oracle_decoded: Option<EvalMetrics>,
    /// The checkpoint's metrics after the context refinement ([`spacer_model::refine_costmap`]) with
    /// the settings it was asked for; `None` when it was not asked for, and in older files.
    #[serde(default)]
    pub refined: Option<EvalMetrics>,
    /// The nearest-patch baseline's metrics on the same scenes ([`nearest_patch_reference`]):
    /// the context's levels painted by latent similarity, without the network. `None` in older
    /// files.
    #[serde(default)]
    pub nearest_patch: Option<EvalMetrics>,
}

/// The metrics of a perfect UNet for the decoder head: every scene's target costmap drawn as a
/// grey image, encoded by the frozen encoder and decoded again (mean of the three channels), then
/// scored like a prediction. No model whose costmap comes out of this decoder can be expected to
/// beat it by much: what it loses is the decoder's own blur and overshoot at region borders,
/// which the min/max normalisation turns into a range error.
pub fn decoder_floor(set: &LatentSet, vae: &TinyAutoencoder, n: usize) -> Result<EvalMetrics> {
    let n = n.min(set.scenes.len());
    let z = match &set.target_latents {
        Some(z) => z.narrow(0, 0, n)?,
        None => crate::latent_cache::encode_target_costmaps(
            &set.scenes[..n],
            vae,
            set.image_latents.device(),
        )?,
    };
    score_decoded(&set.scenes[..n], &z, vae)
}

/// Scores the decoded costmaps of latents `z` (one per scene of `scenes`, in order) against
/// those scenes' truth.
fn score_decoded(scenes: &[SceneRecord], z: &Tensor, vae: &TinyAutoencoder) -> Result<EvalMetrics> {
    let mut acc = MetricAccumulator::default();
    for start in (0..scenes.len()).step_by(EVAL_BATCH) {
        let len = EVAL_BATCH.min(scenes.len() - start);
        let decoded = vae.decode(&z.narrow(0, start, len)?)?;
        let preds = decoded
            .to_dtype(DType::F32)?
            .mean(3)?
            .flatten_from(1)?
            .to_vec2::<f32>()?;
        for (b, pred) in preds.iter().enumerate() {
            let rec = &scenes[start + b];
            acc.add_scene(pred, &rec.costmap, &rec.labels, &rec.metric_pairs());
        }
    }
    Ok(acc.finish())
}

/// The context-only oracle ([`spacer_model::context_oracle`]) on the first `n` scenes of `set`: each
/// scene's costmap as the costs its context alone implies, scored like a prediction, painted
/// exactly and, with `vae`, also drawn grey, encoded and decoded by the frozen autoencoder
/// (what a perfect UNet that knows only the context could output through the decoder).
pub fn context_oracle_floor(
    set: &LatentSet,
    vae: Option<&TinyAutoencoder>,
    n: usize,
) -> Result<(EvalMetrics, Option<EvalMetrics>)> {
    let n = n.min(set.scenes.len());
    let mut acc = MetricAccumulator::default();
    let mut oracle = Vec::with_capacity(n);
    for rec in &set.scenes[..n] {
        let pairs = rec.metric_pairs();
        let costs = spacer_model::context_oracle(&rec.labels, &pairs, set.beta)?;
        acc.add_scene(&costs, &rec.costmap, &rec.labels, &pairs);
        oracle.push(SceneRecord {
            costmap: costs,
            ..rec.clone()
        });
    }
    let decoded = match vae {
        Some(vae) => {
            let z = crate::latent_cache::encode_target_costmaps(
                &oracle,
                vae,
                set.image_latents.device(),
            )?;
            // Scored against the truth, not against the oracle's own costmap.
            Some(score_decoded(&set.scenes[..n], &z, vae)?)
        }
        None => None,
    };
    Ok((acc.finish(), decoded))
}

/// The nearest-patch baseline ([`spacer_model::nearest_patch_costmap_from_latents`]) scored like a
/// prediction on the first `n` scenes: the reference for what the context and the frozen
/// latents give without the network.
pub fn nearest_patch_reference(
    set: &LatentSet,
    vae: &TinyAutoencoder,
    n: usize,
) -> Result<EvalMetrics> {
    let n = n.min(set.scenes.len());
    let bt = BradleyTerry::new(set.beta)?;
    let mut acc = MetricAccumulator::default();
    for (i, rec) in set.scenes[..n].iter().enumerate() {
        let latents = set.image_latents.get(i)?.unsqueeze(0)?;
        let costmap = spacer_model::nearest_patch_costmap_from_latents(
            vae,
            &latents,
            rec.size,
            &rec.context,
            &bt,
        )?;
        acc.add_scene(
            costmap.costs(),
            &rec.costmap,
            &rec.labels,
            &rec.metric_pairs(),
        );
    }
    Ok(acc.finish())
}

/// Evaluates a checkpoint on the first `n` scenes of a dataset folder (whole costmaps, the
/// paper's min/max normalisation), and the frozen decoder's floor on the same scenes; with
/// `refine`, also its costmaps after the context refinement.
pub fn evaluate_checkpoint(
    checkpoint: &Path,
    data: &Path,
    n: usize,
    cache: &Path,
    vae: &TinyAutoencoder,
    refine: Option<&RefineConfig>,
) -> Result<CheckpointEval> {
    let device = Device::Cpu;
    let ck = spacer_model::read_config(checkpoint)?;
    let weights = spacer_model::read_weights(checkpoint, &device)?;
    let vb = candle_nn::VarBuilder::from_tensors(weights, DType::F32, &device);
    let net = SpacerNet::new(vb, &ck.model)?;
    let ds = spacer_synth::Dataset::open(data)?;
    let mut set =
        crate::latent_cache::load_or_build(&ds, Some(n), ck.model.patch_px, vae, cache, &device)?;
    let loss_cfg = loss_config(&ck.train, ck.beta, ck.train.lambda.unwrap_or(1.0))?;
    let decoder = match ck.model.head {
        HeadKind::Decoder => Some(vae),
        HeadKind::Light => None,
    };
    let (_, _, _, metrics, refined) =
        evaluate_inner(&net, decoder, &set, n, &loss_cfg, refine, Some(&ds))?;
    let decoder_floor = match decoder {
        Some(vae) => {
            crate::latent_cache::attach_target_latents(&mut set, vae, Some(cache))?;
            Some(decoder_floor(&set, vae, n)?)
        }
        None => None,
    };
    let (context_oracle, context_oracle_decoded) = context_oracle_floor(&set, decoder, n)?;
    let nearest_patch = Some(nearest_patch_reference(&set, vae, n)?);
    Ok(CheckpointEval {
        metrics,
        decoder_floor,
        context_oracle: Some(context_oracle),
        context_oracle_decoded,
        refined,
        nearest_patch,
    })
}

/// Scores [`Spacer::costmap_views`] on the first `n` scenes of a synthetic dataset, read from
/// its images (not from a latent cache), with the same metrics as the validation pass.
pub fn evaluate_views(
    spacer: &Spacer,
    dataset: &Dataset,
    n: usize,
    views: &[View],
) -> Result<EvalMetrics> {
    let mut acc = MetricAccumulator::default();
    for i in 0..n.min(dataset.len()) {
        let s = dataset.get(i)?;
        let c = spacer.costmap_views(&s.image, &s.context, views)?;
        let rec = crate::latent_cache::scene_record(i, &s, 0);
        acc.add_scene(c.costs(), &rec.costmap, &rec.labels, &rec.metric_pairs());
    }
    Ok(acc.finish())
}
