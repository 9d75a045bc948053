//! The training loop: deterministic batches from `(seed, step)`, AdamW with warmup and cosine decay, gradient accumulation, random latent crops for the frozen decoder, JSONL log, validation and atomic, exactly resumable checkpoints.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spacer_prefs::BradleyTerry;

use crate::checkpoint::{read_train_state, write_checkpoint, CheckpointContents, TrainState};
use crate::latent_cache::LatentSet;
use crate::log::{append_jsonl, read_jsonl, write_jsonl, LogRecord, REAL_VAL_KIND};
use crate::loss::{spacer_loss, LossConfig, LossParts, SceneTarget};
use crate::optim::{AdamW, AdamWParams, GradAccumulator};
use crate::{Error, Result};
use spacer_model::ContextBatch;
use spacer_model::ParamStore;
use spacer_model::RefineConfig;
use spacer_model::SpacerNet;
use spacer_model::{
    read_config, read_json, read_weights, CheckpointConfig, CHECKPOINT_VERSION, STATE_FILE,
};
use spacer_model::{EvalMetrics, MetricAccumulator};
use spacer_model::{HeadKind, TrainConfig};
use spacer_nn::TinyAutoencoder;

/// The JSONL log file of a run.
pub const LOG_FILE: &str = "log.jsonl";
/// The loss-curve plot of a run.
pub const CURVE_FILE: &str = "loss_curve.png";
/// The folder of a run's checkpoint with the best real validation.
pub const BEST_DIR: &str = "best";
/// Scenes decoded at once during validation.
pub(crate) const EVAL_BATCH: usize = 8;
/// Micro-batches used to calibrate lambda at initialisation.
const CALIBRATION_BATCHES: usize = 4;

/// How a training call runs.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Output directory (checkpoints, log, plot).
    pub out_dir: PathBuf,
    /// Continue from the newest checkpoint in `out_dir`.
    pub resume: bool,
    /// Stop (after checkpointing) once this many steps are done in total, before `cfg.steps`
    /// (to simulate an interruption; `None`: run to the end).
    pub stop_at: Option<u64>,
    /// Show a progress bar.
    pub progress: bool,
    /// Cache key of the training latents (recorded in the state).
    pub data_key: String,
}

/// What a training call did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Steps done in total.
    pub steps: u64,
    /// Trainable parameters.
    pub n_params: usize,
    /// The L2 weight used.
    pub lambda: f64,
    /// Mean seconds per optimiser step in this call.
    pub secs_per_step: f64,
    /// All log records of the run (including those before a resume).
    pub log: Vec<LogRecord>,
    /// The final checkpoint directory (`None` when stopped early).
    pub final_checkpoint: Option<PathBuf>,
    /// The step and score of the best real validation so far, kept in `<out>/best/` (`None`
    /// without a real validation).
    pub best: Option<(u64, f64)>,
}

/// A validation of a saved checkpoint on real labelled images, called with its folder: the
/// score it is chosen by (lower is better) and figures logged beside it.
pub type CheckpointValidation<'a> = dyn FnMut(&Path) -> Result<crate::Validation> + 'a;

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The RNG of micro-batch `micro` of step `step`: a pure function of the seed and the position.
pub(crate) fn step_rng(seed: u64, step: u64, micro: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix(
        seed ^ splitmix(step.wrapping_mul(1024) + micro as u64),
    ))
}

/// Deterministic batch order: epoch `e` is a shuffle of all scenes seeded by `(seed, e)`.
#[derive(Debug)]
pub(crate) struct BatchOrder {
    seed: u64,
    n: usize,
    cached: Option<(u64, Vec<usize>)>,
}

impl BatchOrder {
    /// Order over `n` scenes.
    pub(crate) fn new(seed: u64, n: usize) -> Self {
        Self {
            seed,
            n,
            cached: None,
        }
    }

    /// The scene at global position `pos` (epoch `pos / n`, slot `pos % n`).
    pub(crate) fn scene(&mut self, pos: u64) -> usize {
        let n = self.n.max(1) as u64;
        let epoch = pos / n;
        let slot = (pos % n) as usize;
        match &self.cached {
            Some((e, perm)) if *e == epoch => perm[slot],
            _ => {
                let mut perm: Vec<usize> = (0..self.n).collect();
                let mut rng = ChaCha8Rng::seed_from_u64(splitmix(self.seed ^ 0xba7c_0000) ^ epoch);
                perm.shuffle(&mut rng);
                let s = perm[slot];
                self.cached = Some((epoch, perm));
                s
            }
        }
    }
}

/// Builds the padded context batch of `scene_ids`.
pub(crate) fn context_batch(
    set: &LatentSet,
    scene_ids: &[usize],
    device: &Device,
) -> Result<ContextBatch> {
    let mut scenes = Vec::with_capacity(scene_ids.len());
    for &i in scene_ids {
        let rec = &set.scenes[i];
        let mut pairs = Vec::with_capacity(rec.pairs.len());
        for p in &rec.pairs {
            pairs.push((
                set.patch_latents.get(p.preferred_patch)?,
                set.patch_latents.get(p.other_patch)?,
                p.target.strength,
            ));
        }
        scenes.push(pairs);
    }
    Ok(ContextBatch::from_pairs(&scenes, device)?)
}

fn index_tensor(ids: &[usize], device: &Device) -> Result<Tensor> {
    let v: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
    Ok(Tensor::from_vec(v, ids.len(), device)?)
}

/// A crop of a row-major `width`-wide map.
fn crop_map<T: Copy>(map: &[T], width: usize, x0: usize, y0: usize, side: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(side * side);
    for y in y0..y0 + side {
        out.extend_from_slice(&map[y * width + x0..y * width + x0 + side]);
    }
    out
}

/// Predicted costmaps `(b, H, W)` and the loss of a micro-batch; `crop`: decode only a
/// `k x k` latent window at the given latent offsets (one per scene).
pub fn batch_loss(
    net: &SpacerNet,
    vae: Option<&TinyAutoencoder>,
    set: &LatentSet,
    scene_ids: &[usize],
    crop: Option<(usize, &[(usize, usize)])>,
    loss_cfg: &LossConfig,
) -> Result<(Tensor, LossParts)> {
    let dev = set.image_latents.device().clone();
    let latents = set
        .image_latents
        .index_select(&index_tensor(scene_ids, &dev)?, 0)?;
    let ctx = context_batch(set, scene_ids, &dev)?;
    let out = net.output_latents(&latents, &ctx)?;
    let out_full = out.clone();
    let (_, lh, lw, _) = out.dims4()?;
    let (decoded_in, windows): (Tensor, Vec<(usize, usize, usize)>) = match crop {
        Some((k, offsets)) if k < lh || k < lw => {
            let k = k.min(lh).min(lw);
            let mut parts = Vec::with_capacity(scene_ids.len());
            let mut windows = Vec::with_capacity(scene_ids.len());
            for (b, &(oy, ox)) in offsets.iter().enumerate().take(scene_ids.len()) {
                parts.push(out.get(b)?.narrow(0, oy, k)?.narrow(1, ox, k)?);
                windows.push((8 * ox, 8 * oy, 8 * k));
            }
            (Tensor::stack(&parts, 0)?, windows)
        }
        _ => (out, vec![(0, 0, 8 * lh.max(lw)); scene_ids.len()]),
    };
    let pred = net.costmap_from_latents(&decoded_in, vae)?;
    let (_, ph, pw) = pred.dims3()?;
    let mut costmaps = Vec::with_capacity(scene_ids.len());
    let mut labels = Vec::with_capacity(scene_ids.len());
    for (&i, &(x0, y0, side)) in scene_ids.iter().zip(&windows) {
        let rec = &set.scenes[i];
        let width = rec.size.0 as usize;
        if (rec.size.0 as usize) < x0 + pw.min(side) || (rec.size.1 as usize) < y0 + ph.min(side) {
            return Err(Error::Input(format!(
                "scene {} is {:?} pixels but its latents decode to {pw}x{ph}",
                rec.index, rec.size
            )));
        }
        if ph == rec.size.1 as usize && pw == width {
            costmaps.push(rec.costmap.clone());
            labels.push(rec.labels.clone());
        } else {
            costmaps.push(crop_map(&rec.costmap, width, x0, y0, ph));
            labels.push(crop_map(&rec.labels, width, x0, y0, ph));
        }
    }
    let pair_targets: Vec<Vec<crate::loss::LossPair>> = scene_ids
        .iter()
        .map(|&i| set.scenes[i].pairs.iter().map(|p| p.target).collect())
        .collect();
    let targets: Vec<SceneTarget> = (0..scene_ids.len())
        .map(|b| SceneTarget {
            costmap: &costmaps[b],
            labels: &labels[b],
            pairs: &pair_targets[b],
        })
        .collect();
    let mut parts = spacer_loss(&pred, &targets, loss_cfg)?;
    if let (true, Some(z)) = (loss_cfg.latent_weight > 0.0, set.target_latents.as_ref()) {
        let target = z.index_select(&index_tensor(scene_ids, &dev)?, 0)?;
        let lz = crate::loss::huber(&out_full, &target, loss_cfg.delta)?.mean_all()?;
        parts.total = (&parts.total + (&lz * loss_cfg.latent_weight)?)?;
        parts.latent = Some(lz);
    }
    Ok((pred, parts))
}

/// Evaluates `net` on the first `n` scenes of `set` (whole costmaps, no crop): mean losses and
/// the metrics after min/max normalisation.
pub fn evaluate(
    net: &SpacerNet,
    vae: Option<&TinyAutoencoder>,
    set: &LatentSet,
    n: usize,
    loss_cfg: &LossConfig,
) -> Result<(f64, f64, f64, EvalMetrics)> {
    let (loss, l1, l2, metrics, _) = evaluate_inner(net, vae, set, n, loss_cfg, None, None)?;
    Ok((loss, l1, l2, metrics))
}

/// [`evaluate`], and with `refine` also the metrics of the same costmaps after
/// [`spacer_model::refine_costmap`] (from the cached image latents and each scene's context).
pub(crate) fn evaluate_inner(
    net: &SpacerNet,
    vae: Option<&TinyAutoencoder>,
    set: &LatentSet,
    n: usize,
    loss_cfg: &LossConfig,
    refine: Option<&RefineConfig>,
    images: Option<&spacer_synth::Dataset>,
) -> Result<(f64, f64, f64, EvalMetrics, Option<EvalMetrics>)> {
    let n = n.min(set.scenes.len());
    let bt = match refine {
        Some(_) => Some(BradleyTerry::new(set.beta)?),
        None => None,
    };
    let mut acc = MetricAccumulator::default();
    let mut refined = MetricAccumulator::default();
    let (mut loss, mut l1, mut l2) = (0f64, 0f64, 0f64);
    let mut batches = 0usize;
    let ids: Vec<usize> = (0..n).collect();
    for chunk in ids.chunks(EVAL_BATCH) {
        let (pred, parts) = batch_loss(net, vae, set, chunk, None, loss_cfg)?;
        let w = chunk.len() as f64;
        loss += f64::from(parts.total.to_scalar::<f32>()?) * w;
        l1 += f64::from(parts.l1.to_scalar::<f32>()?) * w;
        l2 += f64::from(parts.l2.to_scalar::<f32>()?) * w;
        batches += chunk.len();
        let preds = pred
            .to_dtype(DType::F32)?
            .flatten_from(1)?
            .to_vec2::<f32>()?;
        for (&i, pred) in chunk.iter().zip(preds) {
            let rec = &set.scenes[i];
            let pairs = rec.metric_pairs();
            acc.add_scene(&pred, &rec.costmap, &rec.labels, &pairs);
            if let (Some(cfg), Some(bt)) = (refine, &bt) {
                let costmap = spacer_model::Costmap::new(rec.size.0, rec.size.1, pred)?;
                let latents = set.image_latents.get(i)?.unsqueeze(0)?;
                let out = match (cfg.colour, images) {
                    (Some(_), Some(ds)) => {
                        let image = ds.get(rec.index)?.image;
                        spacer_model::refine_costmap_guided(
                            vae,
                            &image,
                            &latents,
                            &costmap,
                            &rec.context,
                            bt,
                            cfg,
                        )?
                    }
                    _ => spacer_model::refine_costmap(
                        vae,
                        &latents,
                        &costmap,
                        &rec.context,
                        bt,
                        cfg,
                    )?,
                };
                refined.add_scene(out.costs(), &rec.costmap, &rec.labels, &pairs);
            }
        }
    }
    let d = batches.max(1) as f64;
    Ok((
        loss / d,
        l1 / d,
        l2 / d,
        acc.finish(),
        refine.map(|_| refined.finish()),
    ))
}

pub(crate) fn loss_config(cfg: &TrainConfig, beta: f32, lambda: f64) -> Result<LossConfig> {
    Ok(LossConfig {
        mode: cfg.loss,
        lambda,
        delta: cfg.huber_delta,
        bradley_terry: BradleyTerry::new(beta).map_err(Error::Scale)?,
        latent_weight: cfg.latent_weight,
        normalised_weight: cfg.normalised_weight,
    })
}

/// Scene ids of a micro-batch and the latent crop offset `(y, x)` of each.
type MicroBatch = (Vec<usize>, Vec<(usize, usize)>);

fn micro_batch(
    cfg: &TrainConfig,
    order: &mut BatchOrder,
    set: &LatentSet,
    step: u64,
    micro: usize,
) -> Result<MicroBatch> {
    let pos0 = (step * cfg.grad_accum as u64 + micro as u64) * cfg.batch_size as u64;
    let ids: Vec<usize> = (0..cfg.batch_size as u64)
        .map(|j| order.scene(pos0 + j))
        .collect();
    let (_, lh, lw, _) = set.image_latents.dims4()?;
    let mut rng = step_rng(cfg.seed, step, micro);
    let offsets = match cfg.decode_crop {
        Some(k) if k < lh || k < lw => {
            let k = k.min(lh).min(lw);
            ids.iter()
                .map(|_| (rng.gen_range(0..=lh - k), rng.gen_range(0..=lw - k)))
                .collect()
        }
        _ => vec![(0, 0); ids.len()],
    };
    Ok((ids, offsets))
}

/// The training data's Bradley-Terry scale: the config's override or the dataset's.
pub(crate) fn training_beta(cfg: &TrainConfig, set: &LatentSet) -> f32 {
    cfg.beta.unwrap_or(set.beta)
}

fn calibrate_lambda(
    cfg: &TrainConfig,
    net: &SpacerNet,
    vae: Option<&TinyAutoencoder>,
    set: &LatentSet,
) -> Result<f64> {
    if let Some(l) = cfg.lambda {
        return Ok(l);
    }
    let beta = training_beta(cfg, set);
    let loss_cfg = loss_config(cfg, beta, 1.0)?;
    let mut order = BatchOrder::new(cfg.seed, set.scenes.len());
    let (mut l1, mut l2) = (0f64, 0f64);
    for m in 0..CALIBRATION_BATCHES {
        let (ids, offsets) = micro_batch(cfg, &mut order, set, 0, m)?;
        let crop = cfg.decode_crop.map(|k| (k, offsets.as_slice()));
        let (_, parts) = batch_loss(net, vae, set, &ids, crop, &loss_cfg)?;
        l1 += f64::from(parts.l1.to_scalar::<f32>()?);
        l2 += f64::from(parts.l2.to_scalar::<f32>()?);
    }
    if l2.is_nan() || l1.is_nan() || l2 <= 0.0 || l1 <= 0.0 {
        return Ok(1.0);
    }
    let lambda = l1 / (cfg.l1_over_l2 * l2);
    tracing::info!(
        l1 = l1 / 4.0,
        l2 = l2 / 4.0,
        lambda,
        "calibrated lambda at initialisation"
    );
    Ok(lambda)
}

fn checkpoint_dir(out: &Path, step: u64) -> PathBuf {
    out.join("checkpoints").join(format!("step-{step:07}"))
}

/// The newest complete checkpoint under `out/checkpoints`.
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    let dir = out.join("checkpoints");
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in std::fs::read_dir(&dir).ok()?.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(num) = name.strip_prefix("step-") else {
            continue;
        };
        let Ok(step) = num.parse::<u64>() else {
            continue;
        };
        let path = entry.path();
        if path.join(STATE_FILE).is_file() && best.as_ref().is_none_or(|(s, _)| step > *s) {
            best = Some((step, path));
        }
    }
    best.map(|(_, p)| p)
}

fn prune_checkpoints(out: &Path, keep: usize) {
    let dir = out.join("checkpoints");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    let mut steps: Vec<(u64, PathBuf)> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let step = name.strip_prefix("step-")?.parse::<u64>().ok()?;
            Some((step, e.path()))
        })
        .collect();
    steps.sort();
    let n = steps.len();
    for (_, p) in steps.into_iter().take(n.saturating_sub(keep)) {
        if let Err(e) = std::fs::remove_dir_all(&p) {
            tracing::warn!(path = %p.display(), "cannot prune old checkpoint: {e}");
        }
    }
}

/// Builds the network of `cfg` with seeded initial weights.
///
/// With the decoder head and `vae` given, the UNet starts at a uniform grey costmap (see
/// [`TrainConfig::out_init_scale`]), so that the first steps do not spend themselves undoing a
/// random decoded image; the light head starts with a bias of 0.5 (mid cost) likewise.
pub fn init_network(
    cfg: &TrainConfig,
    vae: Option<&TinyAutoencoder>,
    device: &Device,
) -> Result<(ParamStore, SpacerNet)> {
    let store = ParamStore::new(cfg.seed);
    let net = SpacerNet::new(store.var_builder(device), &cfg.model)?;
    match (cfg.model.head, vae) {
        (HeadKind::Decoder, Some(vae)) => start_at_grey(&store, vae, cfg.out_init_scale, device)?,
        (HeadKind::Light, _) => {
            for (name, var) in store.named() {
                if name == "light_head.conv2.bias" {
                    var.set(&var.as_tensor().ones_like()?.affine(0.5, 0.0)?)?;
                }
            }
        }
        (HeadKind::Decoder, None) => {}
    }
    Ok((store, net))
}

/// Overwrites the freshly initialised weights in `store` with those of the checkpoint `dir`,
/// whose model config must equal `model`; returns the checkpoint's lambda when it has a training
/// state.
fn warm_start(
    store: &ParamStore,
    dir: &Path,
    model: &spacer_model::ModelConfig,
    device: &Device,
) -> Result<Option<f64>> {
    let source = read_config(dir)?;
    if &source.model != model {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: "its model config differs from the training config's `model`; copy the \
                     checkpoint's config.json `model` section into the training config"
                .into(),
        });
    }
    store.assign(&read_weights(dir, device)?)?;
    let state_path = dir.join(STATE_FILE);
    let lambda = if state_path.is_file() {
        Some(read_json::<TrainState>(&state_path)?.lambda)
    } else {
        None
    };
    tracing::info!(checkpoint = %dir.display(), ?lambda, "warm start");
    Ok(lambda)
}

/// Sets the UNet's output convolution to emit the latent of a 0.5 grey image (its bias) plus
/// `scale` times its random initial response.
fn start_at_grey(
    store: &ParamStore,
    vae: &TinyAutoencoder,
    scale: f64,
    device: &Device,
) -> Result<()> {
    let grey = Tensor::full(0.5f32, (1, 64, 64, 3), device)?;
    let latent = vae.encode(&grey)?.mean((0, 1, 2))?;
    for (name, var) in store.named() {
        if name == "unet.conv_out.bias" {
            var.set(&latent.reshape(var.dims())?)?;
        } else if name == "unet.conv_out.weight" {
            var.set(&(var.as_tensor() * scale)?)?;
        }
    }
    Ok(())
}

/// Trains (or resumes training of) a SPACER network on `train`, validating on `val`.
///
/// `vae` is the frozen autoencoder (needed by the decoder head). Writes `log.jsonl`, checkpoints
/// under `checkpoints/`, the final checkpoint `final/` and `loss_curve.png` into
/// `opts.out_dir`.
pub fn train(
    cfg: &TrainConfig,
    train_set: &LatentSet,
    val_set: Option<&LatentSet>,
    vae: Option<&TinyAutoencoder>,
    opts: &TrainOptions,
) -> Result<TrainReport> {
    train_selected(cfg, train_set, val_set, vae, opts, None)
}

/// [`train`], with `select` scoring the checkpoint of every validation step (saved first), and
/// of step 0 in a fresh run, on real labelled images: each score is logged as a
/// [`REAL_VAL_KIND`] record (its `loss` the score, its `real` the figures), and the checkpoint
/// of the lowest so far is kept in `<out>/best/`. A resumed run takes the best so far from its
/// log.
pub fn train_selected(
    cfg: &TrainConfig,
    train_set: &LatentSet,
    val_set: Option<&LatentSet>,
    vae: Option<&TinyAutoencoder>,
    opts: &TrainOptions,
    select: Option<&mut CheckpointValidation<'_>>,
) -> Result<TrainReport> {
    // The frozen layers dispatch on the calling thread, so this covers the whole run.
    spacer_nn::with_frozen_precision(cfg.frozen_precision, || {
        train_with_precision_set(cfg, train_set, val_set, vae, opts, select)
    })
}

fn train_with_precision_set(
    cfg: &TrainConfig,
    train_set: &LatentSet,
    val_set: Option<&LatentSet>,
    vae: Option<&TinyAutoencoder>,
    opts: &TrainOptions,
    select: Option<&mut CheckpointValidation<'_>>,
) -> Result<TrainReport> {
    check_train_inputs(cfg, train_set, vae)?;
    let device = train_set.image_latents.device().clone();
    let out = &opts.out_dir;
    std::fs::create_dir_all(out).map_err(|e| Error::io("create", out, e))?;
    let (store, net) = init_network(cfg, vae, &device)?;
    let n_params = store.n_params();
    tracing::info!(n_params, "SPACER network built");
    let vars = store.named();
    let mut opt = optimiser(cfg, &vars)?;
    let log_path = out.join(LOG_FILE);
    let beta = training_beta(cfg, train_set);
    let (mut step, lambda, mut log) =
        start_or_resume(cfg, opts, train_set, vae, &store, &net, &mut opt)?;
    let loss_cfg = loss_config(cfg, beta, lambda)?;
    let ck_config = CheckpointConfig {
        version: CHECKPOINT_VERSION,
        model: cfg.model.clone(),
        beta,
        train: cfg.clone(),
    };
    let save = |dir: &Path, step: u64, opt: &AdamW| -> Result<()> {
        let state = TrainState {
            step,
            lambda,
            seed: cfg.seed,
            data_key: opts.data_key.clone(),
        };
        let opt_state = opt.state_tensors();
        write_checkpoint(
            dir,
            &CheckpointContents {
                config: &ck_config,
                weights: &store.tensors(),
                optimizer: Some(&opt_state),
                state: &state,
            },
        )
    };

    let end = opts.stop_at.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = progress_bar(cfg, opts, step);
    let inputs = StepInputs {
        cfg,
        net: &net,
        vae,
        train_set,
        vars: &vars,
        loss_cfg: &loss_cfg,
    };
    let mut order = BatchOrder::new(cfg.seed, train_set.scenes.len());
    let mut selection = select.map(|select| RealSelection {
        select,
        best: best_real_validation(&log),
    });
    // Whether it ran, and so wrote the checkpoint of `step`.
    let mut real_validation = |step: u64, opt: &AdamW, log: &mut Vec<LogRecord>| {
        selection.as_mut().map_or(Ok(false), |s| {
            s.validate(step, out, &|dir: &Path| save(dir, step, opt), log)
                .map(|()| true)
        })
    };
    if step == 0 {
        // The starting weights (a warm start's checkpoint) are a candidate too.
        real_validation(0, &opt, &mut log)?;
    }
    let started = Instant::now();
    let first_step = step;
    while step < end {
        let rec = inputs.train_step(&mut order, &mut opt, step)?;
        step += 1;
        append_jsonl(&log_path, &rec)?;
        if step % cfg.log_every.max(1) == 0 {
            log_train_step(&rec);
        }
        bar.set_message(format!("loss {:.4}", rec.loss));
        bar.inc(1);
        log.push(rec);
        let is_last = step == cfg.steps;
        let validates = (cfg.val_every > 0 && step % cfg.val_every == 0) || is_last;
        if let (Some(val), true) = (val_set, validates) {
            let rec = inputs.validation(val, step)?;
            append_jsonl(&log_path, &rec)?;
            log.push(rec);
        }
        let saved = validates && real_validation(step, &opt, &mut log)?;
        if (cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0) || step == end {
            if !saved {
                save(&checkpoint_dir(out, step), step, &opt)?;
            }
            prune_checkpoints(out, 2);
        }
    }
    bar.finish_and_clear();
    let secs_per_step = started.elapsed().as_secs_f64() / (step - first_step).max(1) as f64;
    let final_checkpoint = if step == cfg.steps {
        let dir = out.join("final");
        save(&dir, step, &opt)?;
        crate::plot::write_loss_curve(&log, &out.join(CURVE_FILE))?;
        Some(dir)
    } else {
        None
    };
    Ok(TrainReport {
        steps: step,
        n_params,
        lambda,
        secs_per_step,
        log,
        final_checkpoint,
        best: selection.and_then(|s| s.best),
    })
}

/// The real validation of a run (see [`train_selected`]): the caller's scorer and the best
/// step and score so far.
struct RealSelection<'s, 'a> {
    select: &'s mut CheckpointValidation<'a>,
    best: Option<(u64, f64)>,
}

impl RealSelection<'_, '_> {
    /// Writes the checkpoint of `step` with `save`, scores it, logs the score in `out`'s log and
    /// writes the checkpoint again into `out/best/` when it is the lowest so far.
    fn validate(
        &mut self,
        step: u64,
        out: &Path,
        save: &dyn Fn(&Path) -> Result<()>,
        log: &mut Vec<LogRecord>,
    ) -> Result<()> {
        let dir = checkpoint_dir(out, step);
        save(&dir)?;
        let t = Instant::now();
        let v = (self.select)(&dir)?;
        let score = v.score;
        let rec = LogRecord::real_validation(step, score, v.metrics, t.elapsed().as_secs_f64());
        tracing::info!(step, score, "real validation");
        append_jsonl(&out.join(LOG_FILE), &rec)?;
        log.push(rec);
        if self.best.is_none_or(|(_, b)| score < b) {
            save(&out.join(BEST_DIR))?;
            self.best = Some((step, score));
        }
        Ok(())
    }
}

/// The run's AdamW over `vars`, with the config's moments and weight decay.
fn optimiser(cfg: &TrainConfig, vars: &[(String, candle_core::Var)]) -> Result<AdamW> {
    AdamW::new(
        vars.to_vec(),
        AdamWParams {
            beta1: cfg.adam_beta1,
            beta2: cfg.adam_beta2,
            eps: 1e-8,
            weight_decay: cfg.weight_decay,
        },
    )
}

/// The step and score of the lowest real validation in a run's log.
fn best_real_validation(log: &[LogRecord]) -> Option<(u64, f64)> {
    log.iter()
        .filter(|r| r.kind == REAL_VAL_KIND)
        .map(|r| (r.step, r.loss))
        .fold(None, |best, (step, score)| match best {
            Some((_, b)) if b <= score => best,
            _ => Some((step, score)),
        })
}

/// Checks what a training run needs before it starts: a valid config, the autoencoder for the
/// decoder head, a non-empty training set, and its target latents for the latent loss.
fn check_train_inputs(
    cfg: &TrainConfig,
    train_set: &LatentSet,
    vae: Option<&TinyAutoencoder>,
) -> Result<()> {
    cfg.validate()?;
    if cfg.model.head == HeadKind::Decoder && vae.is_none() {
        return Err(Error::Config(
            "the decoder head needs the frozen taef2 autoencoder; pass its weights".into(),
        ));
    }
    if train_set.scenes.is_empty() {
        return Err(Error::UnusableDataset("the training set is empty".into()));
    }
    if cfg.latent_weight > 0.0 && train_set.target_latents.is_none() {
        return Err(Error::Config(
            "latent_weight > 0 needs the training set's target latents; \
             fill them with attach_target_latents first"
                .into(),
        ));
    }
    Ok(())
}

/// The step, lambda and log a run starts from: the latest checkpoint's with `opts.resume`
/// (its optimiser state restored into `opt`, the log cut at its step), else step 0 with the
/// network warm-started from `cfg.init_from` (when given), lambda from the config, the warm
/// start or a calibration, and an empty log.
fn start_or_resume(
    cfg: &TrainConfig,
    opts: &TrainOptions,
    train_set: &LatentSet,
    vae: Option<&TinyAutoencoder>,
    store: &ParamStore,
    net: &SpacerNet,
    opt: &mut AdamW,
) -> Result<(u64, f64, Vec<LogRecord>)> {
    let device = train_set.image_latents.device();
    let out = &opts.out_dir;
    let log_path = out.join(LOG_FILE);
    match (opts.resume, latest_checkpoint(out)) {
        (true, Some(dir)) => {
            let (state, tensors) = read_train_state(&dir, device)?;
            if state.seed != cfg.seed {
                return Err(Error::Checkpoint {
                    path: dir,
                    reason: format!(
                        "was trained with seed {}, the config says {}; resume with the same config",
                        state.seed, cfg.seed
                    ),
                });
            }
            opt.restore(&tensors, state.step)?;
            let mut log = read_jsonl::<LogRecord>(&log_path)?;
            log.retain(|r| r.step <= state.step);
            write_jsonl(&log_path, &log)?;
            tracing::info!(step = state.step, checkpoint = %dir.display(), "resuming");
            Ok((state.step, state.lambda, log))
        }
        _ => {
            let inherited = match &cfg.init_from {
                Some(dir) => warm_start(store, dir, &cfg.model, device)?,
                None => None,
            };
            let lambda = match (cfg.lambda, inherited) {
                (None, Some(l)) => l,
                _ => calibrate_lambda(cfg, net, vae, train_set)?,
            };
            write_jsonl::<LogRecord>(&log_path, &[])?;
            Ok((0, lambda, Vec::new()))
        }
    }
}

/// The run's progress bar at `step` of `cfg.steps` (hidden without `opts.progress`).
fn progress_bar(cfg: &TrainConfig, opts: &TrainOptions, step: u64) -> indicatif::ProgressBar {
    if opts.progress {
        let b = indicatif::ProgressBar::new(cfg.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "train {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(step);
        b
    } else {
        indicatif::ProgressBar::hidden()
    }
}

/// Logs a training step's record.
fn log_train_step(rec: &LogRecord) {
    tracing::info!(
        step = rec.step,
        loss = rec.loss,
        l1 = rec.l1,
        l2 = rec.l2,
        lr = rec.lr,
        secs = rec.secs,
        "train"
    );
}

/// What every optimiser step and validation of a training run reads.
struct StepInputs<'a> {
    cfg: &'a TrainConfig,
    net: &'a SpacerNet,
    vae: Option<&'a TinyAutoencoder>,
    train_set: &'a LatentSet,
    /// The trainable variables, in the optimiser's order.
    vars: &'a [(String, candle_core::Var)],
    loss_cfg: &'a LossConfig,
}

impl StepInputs<'_> {
    /// One optimiser step after `step` (`cfg.grad_accum` micro-batches, clipped mean
    /// gradients); returns its log record (at `step + 1`). Errors when the loss diverges.
    fn train_step(&self, order: &mut BatchOrder, opt: &mut AdamW, step: u64) -> Result<LogRecord> {
        let cfg = self.cfg;
        let t0 = Instant::now();
        let lr = cfg.lr_at(step);
        let mut acc = GradAccumulator::new(self.vars.len());
        let (mut l_sum, mut l1_sum, mut l2_sum) = (0f64, 0f64, 0f64);
        let mut lz_sum: Option<f64> = None;
        let mut ln_sum: Option<f64> = None;
        for m in 0..cfg.grad_accum {
            let (ids, offsets) = micro_batch(cfg, order, self.train_set, step, m)?;
            let crop = cfg.decode_crop.map(|k| (k, offsets.as_slice()));
            let (_, parts) = batch_loss(
                self.net,
                self.vae,
                self.train_set,
                &ids,
                crop,
                self.loss_cfg,
            )?;
            let grads = parts.total.backward()?;
            acc.add(self.vars, &grads)?;
            l_sum += f64::from(parts.total.to_scalar::<f32>()?);
            l1_sum += f64::from(parts.l1.to_scalar::<f32>()?);
            l2_sum += f64::from(parts.l2.to_scalar::<f32>()?);
            if let Some(lz) = &parts.latent {
                *lz_sum.get_or_insert(0.0) += f64::from(lz.to_scalar::<f32>()?);
            }
            if let Some(ln) = &parts.normalised {
                *ln_sum.get_or_insert(0.0) += f64::from(ln.to_scalar::<f32>()?);
            }
        }
        let k = cfg.grad_accum as f64;
        let (grads, grad_norm) = acc.finish(1.0 / k, cfg.grad_clip)?;
        opt.step(&grads, lr)?;
        let step = step + 1;
        let rec = LogRecord {
            kind: "train".into(),
            step,
            lr: Some(lr),
            loss: l_sum / k,
            l1: l1_sum / k,
            l2: l2_sum / k,
            latent: lz_sum.map(|v| v / k),
            normalised: ln_sum.map(|v| v / k),
            grad_norm: Some(grad_norm),
            secs: t0.elapsed().as_secs_f64(),
            metrics: None,
            real: Default::default(),
        };
        if !rec.loss.is_finite() {
            return Err(Error::Diverged {
                step,
                loss: rec.loss,
            });
        }
        Ok(rec)
    }

    /// The validation at `step`: the loss and the costmap metrics on the first
    /// `cfg.val_scenes` scenes of `val`.
    fn validation(&self, val: &LatentSet, step: u64) -> Result<LogRecord> {
        let t = Instant::now();
        let (loss, l1, l2, metrics) =
            evaluate(self.net, self.vae, val, self.cfg.val_scenes, self.loss_cfg)?;
        let rec = LogRecord {
            kind: "val".into(),
            step,
            lr: None,
            loss,
            l1,
            l2,
            latent: None,
            normalised: None,
            grad_norm: None,
            secs: t.elapsed().as_secs_f64(),
            metrics: Some(metrics),
            real: Default::default(),
        };
        tracing::info!(
            step,
            loss,
            l1,
            l2,
            mae = metrics.mae,
            pair_accuracy = metrics.pair_accuracy,
            spearman = metrics.spearman,
            "validation"
        );
        Ok(rec)
    }
}

/// A training job over dataset folders (what `cargo xtask train` runs).
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// Training dataset folder (spacer-synth layout).
    pub data: PathBuf,
    /// Validation dataset folder.
    pub val: Option<PathBuf>,
    /// The run's config.
    pub config: TrainConfig,
    /// Output folder.
    pub out: PathBuf,
    /// Latent cache folder (`None`: `out/cache`).
    pub cache: Option<PathBuf>,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Stop after this many steps in total (simulates an interruption).
    pub stop_at: Option<u64>,
    /// Show progress bars.
    pub progress: bool,
}

/// Opens the datasets, builds or loads their latents, and trains.
pub fn train_on_datasets(job: &TrainJob, vae: &TinyAutoencoder) -> Result<TrainReport> {
    train_on_datasets_selected(job, vae, None)
}

/// [`train_on_datasets`] with a real validation of each validation step's checkpoint (see
/// [`train_selected`]).
pub fn train_on_datasets_selected(
    job: &TrainJob,
    vae: &TinyAutoencoder,
    select: Option<&mut CheckpointValidation<'_>>,
) -> Result<TrainReport> {
    job.config.validate()?;
    let device = Device::Cpu;
    let cache = job.cache.clone().unwrap_or_else(|| job.out.join("cache"));
    std::fs::create_dir_all(&job.out).map_err(|e| Error::io("create", &job.out, e))?;
    let cfg_path = job.out.join("train_config.json");
    let cfg_json = serde_json::to_vec_pretty(&job.config).map_err(|source| Error::Json {
        path: cfg_path.clone(),
        source,
    })?;
    spacer_io::write_atomic(&cfg_path, &cfg_json)?;
    let ds = spacer_synth::Dataset::open(&job.data)?;
    let patch_px = job.config.model.patch_px;
    let n_train = job
        .config
        .max_train_scenes
        .map_or(ds.len(), |m| m.min(ds.len()));
    let key = crate::latent_cache::dataset_key(&ds, n_train, patch_px)?;
    let t = Instant::now();
    let mut train_set = crate::latent_cache::load_or_build(
        &ds,
        job.config.max_train_scenes,
        patch_px,
        vae,
        &cache,
        &device,
    )?;
    if job.config.latent_weight > 0.0 {
        crate::latent_cache::attach_target_latents(&mut train_set, vae, Some(&cache))?;
    }
    tracing::info!(
        scenes = train_set.scenes.len(),
        secs = t.elapsed().as_secs_f64(),
        "training latents ready"
    );
    let val_set = match &job.val {
        Some(dir) => {
            let vds = spacer_synth::Dataset::open(dir)?;
            let t = Instant::now();
            let set = crate::latent_cache::load_or_build(
                &vds,
                Some(job.config.val_scenes),
                patch_px,
                vae,
                &cache,
                &device,
            )?;
            tracing::info!(
                scenes = set.scenes.len(),
                secs = t.elapsed().as_secs_f64(),
                "validation latents ready"
            );
            Some(set)
        }
        None => None,
    };
    let opts = TrainOptions {
        out_dir: job.out.clone(),
        resume: job.resume,
        stop_at: job.stop_at,
        progress: job.progress,
        data_key: key,
    };
    train_selected(
        &job.config,
        &train_set,
        val_set.as_ref(),
        Some(vae),
        &opts,
        select,
    )
}
