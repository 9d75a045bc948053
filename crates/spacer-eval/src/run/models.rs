//! The run's models, loaded once: the frozen autoencoder, the paper's network (whose scale
//! sets the ground truth), the context-anchored network and the segmentation baseline.

use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use spacer_model::Spacer;
use spacer_nn::{TaesdVariant, TinyAutoencoder, VaeWeights};
use spacer_prefs::BradleyTerry;

use super::config::EvalConfig;
use super::shared::derive_seed;
use crate::error::{Error, Result};
use crate::methods::MethodId;
use crate::question::Question;
use crate::segmentation::SegmentationBaseline;

/// The frozen autoencoder and the methods' models, loaded once per run.
pub(super) struct Models {
    pub(super) weights: VaeWeights,
    pub(super) vae: TinyAutoencoder,
    pub(super) spacer: Option<Spacer>,
    pub(super) seg: Option<SegmentationBaseline>,
    pub(super) anchor: Option<spacer_model::AnchorNet>,
    /// The checkpoint's model of strengths (or the synthetic data's).
    pub(super) bt: BradleyTerry,
    /// The checkpoint directory's name, when the paper's network loaded.
    pub(super) checkpoint_name: Option<String>,
    /// The methods asked for that cannot run, and why.
    pub(super) missing: Vec<(MethodId, String)>,
    /// Seconds spent loading or training the segmentation baseline.
    pub(super) seg_training_s: f64,
}

/// Loads the frozen autoencoder, the paper's network (whose beta sets the ground truth), the
/// segmentation baseline (when one of its variants is asked for by a question that runs
/// methods) and the context-anchored network.
pub(super) fn load_models(cfg: &EvalConfig, requested: &[MethodId]) -> Result<Models> {
    let asks = |q: Question| cfg.questions.contains(&q);
    let device = Device::Cpu;
    let weights =
        VaeWeights::resolve(cfg.vae.as_deref()).map_err(|source| Error::Autoencoder { source })?;
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &device)
        .map_err(|source| Error::Autoencoder { source })?;
    let mut missing: Vec<(MethodId, String)> = Vec::new();
    // Loaded even when no SPACER method is asked for: its beta sets the ground truth, so that
    // every run on a checkpoint measures against the same costs.
    let (spacer, spacer_missing) = load_spacer(cfg.checkpoint.as_deref(), &weights);
    if let Some(reason) = spacer_missing {
        for m in requested.iter().filter(|m| m.needs_spacer()) {
            missing.push((*m, reason.clone()));
        }
    }
    let checkpoint_name = spacer.as_ref().and_then(|_| {
        cfg.checkpoint
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().to_string())
    });
    let beta = match &spacer {
        Some(s) => s.config().beta,
        None => synth_beta(&cfg.synth_data),
    };
    let bt = BradleyTerry::new(beta).map_err(|source| Error::Prefs {
        what: "the run's Bradley-Terry scale (the checkpoint's beta, else the synthetic data's)",
        source,
    })?;

    let t_seg = Instant::now();
    let seg_wanted = requested.iter().any(|m| m.needs_segmentation())
        && [Question::Q1, Question::Q2, Question::Runtimes]
            .into_iter()
            .any(asks);
    let seg = match seg_wanted.then(|| load_seg(&vae, cfg)) {
        None => None,
        Some(Ok(s)) => Some(s),
        Some(Err(e)) => {
            tracing::warn!("segmentation baseline unavailable: {e}");
            for m in requested.iter().filter(|m| m.needs_segmentation()) {
                missing.push((*m, e.to_string()));
            }
            None
        }
    };
    let seg_training_s = t_seg.elapsed().as_secs_f64();
    let anchor = load_anchor(cfg.anchor.as_deref());
    Ok(Models {
        weights,
        vae,
        spacer,
        seg,
        anchor,
        bt,
        checkpoint_name,
        missing,
        seg_training_s,
    })
}

/// The context-anchored checkpoint, if it loads (a warning says why not).
fn load_anchor(dir: Option<&Path>) -> Option<spacer_model::AnchorNet> {
    let dir = dir?;
    match spacer_model::AnchorNet::load(dir) {
        Ok(net) => Some(net),
        Err(e) => {
            tracing::warn!("no context-anchored checkpoint: {e}");
            None
        }
    }
}

/// The SPACER checkpoint, or why there is none.
fn load_spacer(
    checkpoint: Option<&Path>,
    weights: &VaeWeights,
) -> (Option<Spacer>, Option<String>) {
    let reason = match checkpoint {
        None => "no checkpoint given".to_string(),
        Some(dir) if !dir.join("config.json").is_file() => {
            format!("no checkpoint at {} (config.json missing)", dir.display())
        }
        Some(dir) => match Spacer::load(dir, weights) {
            Ok(s) => return (Some(s), None),
            Err(e) => format!("checkpoint {} cannot be loaded: {e}", dir.display()),
        },
    };
    tracing::warn!("no SPACER checkpoint: {reason}");
    (None, Some(reason))
}

/// The Bradley-Terry scale of the synthetic data (its manifest, else the generator's default).
fn synth_beta(dir: &Path) -> f32 {
    spacer_synth::read_manifest(dir)
        .map(|m| m.config.beta)
        .unwrap_or_else(|_| spacer_synth::SynthConfig::default().beta)
}

fn load_seg(vae: &TinyAutoencoder, cfg: &EvalConfig) -> Result<SegmentationBaseline> {
    let manifest = spacer_synth::read_manifest(&cfg.synth_data).map_err(|source| Error::Synth {
        what: format!("no synthetic training set at {}", cfg.synth_data.display()),
        hint: "; generate it with `cargo xtask synth` or pass --synth-data DIR",
        source: Box::new(source),
    })?;
    let key = format!(
        "seg-{:016x}",
        derive_seed(
            cfg.seg.seed,
            &format!(
                "{}/{}/{}/{}/{}/{}/{}",
                manifest.seed,
                manifest.count,
                cfg.seg.max_scenes,
                cfg.seg.steps,
                cfg.seg.batch,
                cfg.seg.hidden,
                cfg.seg.lr
            )
        )
    );
    SegmentationBaseline::load_or_train(vae, &cfg.synth_data, &cfg.cache_dir.join(key), &cfg.seg)
}
