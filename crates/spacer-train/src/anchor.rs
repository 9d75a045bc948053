//! Training the context-anchored metric on synthetic scenes: the scenes are drawn with
//! spacer-synth, degraded the way real surveys differ (blur, noise, JPEG), encoded once by the
//! frozen encoder, and reduced to sampled pixels with their true terrain; the metric is then
//! fitted by AdamW on a per-pixel cross-entropy plus the expected-cost error, with a
//! caller-supplied validation (real labelled images) choosing the checkpoint kept.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use spacer_prefs::BradleyTerry;
use spacer_synth::{generate_scene, SynthConfig, TextureBank};

use spacer_io::write_atomic;
use spacer_model::{read_json, AnchorConfig, AnchorNet, AnchorSample, EvalMetrics};
use spacer_nn::TinyAutoencoder;

use crate::optim::{AdamW, AdamWParams};
use crate::{Error, Result};

/// Version of [`AnchorTrainConfig`].
pub const ANCHOR_TRAIN_CONFIG_VERSION: u32 = 1;

/// Degradations applied to a synthetic scene before it is encoded, each drawn per scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Degrade {
    /// Largest Gaussian blur sigma in pixels (drawn uniformly from 0).
    pub blur_sigma_max: f32,
    /// Largest standard deviation of additive Gaussian noise, on [0, 1] intensities.
    pub noise_max: f32,
    /// Share of scenes that go through a JPEG round trip.
    pub jpeg_share: f32,
    /// Lowest JPEG quality drawn (up to 95).
    pub jpeg_quality_min: u8,
}

impl Default for Degrade {
    fn default() -> Self {
        Self {
            blur_sigma_max: 1.2,
            noise_max: 0.03,
            jpeg_share: 0.5,
            jpeg_quality_min: 40,
        }
    }
}

/// A training run of the anchored metric (`train_config.json` beside its checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorTrainConfig {
    /// Format version, [`ANCHOR_TRAIN_CONFIG_VERSION`].
    pub version: u32,
    /// The network and its initial metric.
    pub anchor: AnchorConfig,
    /// The synthetic scenes.
    pub synth: SynthConfig,
    /// The degradations of each scene.
    pub degrade: Degrade,
    /// Scenes drawn (each once).
    pub scenes: usize,
    /// Pixels sampled per scene.
    pub pixels_per_scene: usize,
    /// Optimiser steps.
    pub steps: u64,
    /// Scenes per step.
    pub batch_scenes: usize,
    /// AdamW learning rate.
    pub lr: f64,
    /// Weight of the per-pixel cross-entropy of the terrain assignment.
    pub ce_weight: f64,
    /// Weight of the per-pixel absolute error of the expected cost.
    pub cost_weight: f64,
    /// Validate (and checkpoint) every this many steps.
    pub val_every: u64,
    /// Seed of the scenes, their degradations and the batches.
    pub seed: u64,
    /// The per-patch kernel widths' power in the loss (`spread_power` of
    /// [`AnchorConfig`], which inference uses): 0 trains without widths, as the metric
    /// of a config without this field was trained.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub loss_spread_power: f32,
    /// An anchored checkpoint whose metric a fresh run starts from, instead of the diagonal
    /// one of `anchor.init_scales` (its features must be `anchor`'s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
}

impl Default for AnchorTrainConfig {
    fn default() -> Self {
        let mut synth = SynthConfig {
            size_px: 192,
            ..SynthConfig::default()
        };
        synth.augment.scale_min = 0.5;
        synth.augment.scale_max = 3.0;
        synth.augment.brightness_jitter = 0.2;
        synth.augment.contrast_jitter = 0.2;
        synth.augment.channel_jitter = 0.08;
        Self {
            version: ANCHOR_TRAIN_CONFIG_VERSION,
            anchor: AnchorConfig::default(),
            synth,
            degrade: Degrade::default(),
            scenes: 1200,
            pixels_per_scene: 1024,
            steps: 3000,
            batch_scenes: 8,
            lr: 0.02,
            ce_weight: 1.0,
            cost_weight: 4.0,
            val_every: 250,
            seed: 0,
            loss_spread_power: 0.0,
            init_from: None,
        }
    }
}

impl AnchorTrainConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.version != ANCHOR_TRAIN_CONFIG_VERSION {
            return Err(Error::Config(format!(
                "anchor train config version {} is not supported (expected {ANCHOR_TRAIN_CONFIG_VERSION})",
                self.version
            )));
        }
        self.anchor.validate()?;
        self.synth.validate()?;
        let positive = [
            ("scenes", self.scenes),
            ("pixels_per_scene", self.pixels_per_scene),
            ("batch_scenes", self.batch_scenes),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(Error::Config(format!("{name} must be at least 1")));
            }
        }
        if !(self.loss_spread_power.is_finite() && (0.0..=2.0).contains(&self.loss_spread_power)) {
            return Err(Error::Config(format!(
                "loss_spread_power {} must be in [0, 2], as an anchor config's spread_power",
                self.loss_spread_power
            )));
        }
        if self.val_every == 0 {
            return Err(Error::Config("val_every must be at least 1".into()));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::Config(format!(
                "lr {} must be finite and > 0",
                self.lr
            )));
        }
        if !(self.ce_weight >= 0.0 && self.cost_weight >= 0.0)
            || self.ce_weight + self.cost_weight <= 0.0
        {
            return Err(Error::Config(
                "ce_weight and cost_weight must be >= 0 and not both 0".into(),
            ));
        }
        let d = &self.degrade;
        if !(0.0..=1.0).contains(&d.jpeg_share)
            || d.jpeg_quality_min > 95
            || d.jpeg_quality_min == 0
        {
            return Err(Error::Config(format!(
                "degrade: jpeg_share {} must be in [0, 1] and jpeg_quality_min {} in 1..=95",
                d.jpeg_share, d.jpeg_quality_min
            )));
        }
        if !(d.blur_sigma_max >= 0.0 && d.noise_max >= 0.0) {
            return Err(Error::Config("degrade: blur and noise must be >= 0".into()));
        }
        Ok(())
    }
}

/// Whether a value is 0 (so that a config without per-patch widths in its loss keeps the
/// layout it had before the field).
fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

/// The training scenes of a config, reduced to [`AnchorSample`]s (scenes whose context leaves
/// too few pixels are skipped). Deterministic in the config.
pub fn build_anchor_samples(
    vae: &TinyAutoencoder,
    bank: &TextureBank,
    cfg: &AnchorTrainConfig,
    mut on_scene: impl FnMut(usize),
) -> Result<Vec<AnchorSample>> {
    cfg.validate()?;
    let bt = BradleyTerry::new(cfg.synth.beta)?;
    let mut out = Vec::with_capacity(cfg.scenes);
    for i in 0..cfg.scenes {
        let scene = generate_scene(bank, &cfg.synth, cfg.seed, i as u64)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_a1c4);
        rng.set_stream(i as u64);
        let image = degrade(&scene.image, &cfg.degrade, &mut rng)?;
        on_scene(i);
        let labels: Vec<u32> = scene
            .labels
            .labels()
            .iter()
            .map(|&l| u32::from(l))
            .collect();
        let (w, h) = image.dimensions();
        let sample = AnchorSample::from_scene(
            vae,
            &image,
            &scene.context,
            &labels,
            &bt,
            &cfg.anchor.features,
            cfg.anchor.mirrors_latents(w, h),
            cfg.loss_spread_power != 0.0,
            cfg.pixels_per_scene,
            &mut rng,
        )?;
        out.extend(sample);
    }
    Ok(out)
}

/// Blur, noise and a JPEG round trip, as drawn for this scene.
fn degrade(image: &RgbImage, d: &Degrade, rng: &mut ChaCha8Rng) -> Result<RgbImage> {
    let sigma = rng.gen_range(0.0..=d.blur_sigma_max.max(0.0));
    let noise = rng.gen_range(0.0..=d.noise_max.max(0.0));
    let jpeg = rng.gen::<f32>() < d.jpeg_share;
    let quality = rng.gen_range(d.jpeg_quality_min..=95u8.max(d.jpeg_quality_min));
    let mut img = if sigma > 0.05 {
        image::imageops::blur(image, sigma)
    } else {
        image.clone()
    };
    if noise > 0.0 {
        let normal = |rng: &mut ChaCha8Rng| -> f32 {
            // Box-Muller.
            let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
            let u2: f32 = rng.gen();
            (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        };
        for v in img.iter_mut() {
            let x = f32::from(*v) / 255.0 + noise * normal(rng);
            *v = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    if jpeg {
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
            .encode_image(&img)
            .map_err(|e| Error::Input(format!("jpeg round trip: {e}")))?;
        img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
            .map_err(|e| Error::Input(format!("jpeg round trip: {e}")))?
            .to_rgb8();
    }
    Ok(img)
}

/// What a validation of a network found: the score the checkpoint is chosen by (lower is
/// better) and any further figures to log beside it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Validation {
    /// The selection score.
    pub score: f64,
    /// Further figures by name (logged, not used for the choice).
    pub metrics: std::collections::BTreeMap<String, f64>,
}

impl From<f64> for Validation {
    fn from(score: f64) -> Self {
        Self {
            score,
            metrics: Default::default(),
        }
    }
}

/// One line of `log.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorLogRecord {
    /// Steps done.
    pub step: u64,
    /// Mean training loss since the previous record.
    pub loss: f64,
    /// Mean cross-entropy since the previous record.
    pub ce: f64,
    /// Mean expected-cost error since the previous record.
    pub cost_err: f64,
    /// The validation score at this step (lower is better), where one was taken.
    pub val: Option<f64>,
    /// The validation's further figures at this step.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub metrics: std::collections::BTreeMap<String, f64>,
}

/// `state.json` of a training run: the step, the best validation so far and its step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct AnchorTrainState {
    step: u64,
    best_val: Option<f64>,
    best_step: Option<u64>,
}

/// What a training run produced.
#[derive(Debug, Clone)]
pub struct AnchorTrainReport {
    /// The kept network (best validation; the last step without a validation).
    pub best: AnchorNet,
    /// Its validation score.
    pub best_val: Option<f64>,
    /// Its step.
    pub best_step: u64,
    /// Every log record of this run, in order.
    pub log: Vec<AnchorLogRecord>,
}

/// Subfolder of the run directory with the last state (resumable).
pub const ANCHOR_LAST_DIR: &str = "last";
/// Subfolder of the run directory with the best-validated network.
pub const ANCHOR_BEST_DIR: &str = "best";

/// Trains the metric on `samples`. `validate` scores a network (lower is better; it is called
/// at step 0, every `val_every` steps and at the end) and the best-scoring one is kept in
/// `out/best`; `out/last` holds the latest state, from which a rerun resumes exactly.
pub fn train_anchor(
    samples: &[AnchorSample],
    cfg: &AnchorTrainConfig,
    out: &Path,
    validate: &mut dyn FnMut(&AnchorNet) -> Result<Validation>,
) -> Result<AnchorTrainReport> {
    check_anchor_run(samples, cfg, out)?;
    let last = out.join(ANCHOR_LAST_DIR);
    let best_dir = out.join(ANCHOR_BEST_DIR);
    let (net, mut state, opt_state) = anchor_start(cfg, &last)?;
    let var = net.metric_var()?;
    let mut opt = AdamW::new(
        vec![("metric".to_string(), var.clone())],
        AdamWParams {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        },
    )?;
    if let Some(s) = &opt_state {
        opt.restore(s, state.step)?;
    }
    let mut best = if state.best_step.is_some() {
        AnchorNet::load(&best_dir)?
    } else {
        net.clone()
    };
    let mut log = Vec::new();
    let log_path = out.join("log.jsonl");
    let mut sums = (0f64, 0f64, 0f64, 0u64);
    let snapshot =
        |var: &candle_core::Var| AnchorNet::from_parts(cfg.anchor.clone(), var.as_tensor().copy()?);
    if state.step == 0 {
        let Validation { score: v, metrics } = validate(&net)?;
        state.best_val = Some(v);
        state.best_step = Some(0);
        best = net.clone();
        best.save(&best_dir)?;
        let rec = AnchorLogRecord {
            step: 0,
            loss: f64::NAN,
            ce: f64::NAN,
            cost_err: f64::NAN,
            val: Some(v),
            metrics,
        };
        crate::log::append_jsonl(&log_path, &rec)?;
        log.push(rec);
    }
    while state.step < cfg.steps {
        let (loss_value, ce, cost_err) = anchor_step(samples, cfg, &var, &mut opt, state.step)?;
        state.step += 1;
        sums.0 += loss_value;
        sums.1 += ce;
        sums.2 += cost_err;
        sums.3 += 1;
        if state.step % cfg.val_every == 0 || state.step == cfg.steps {
            let current = snapshot(&var)?;
            let Validation { score: v, metrics } = validate(&current)?;
            if state.best_val.is_none_or(|b| v < b) {
                state.best_val = Some(v);
                state.best_step = Some(state.step);
                best = current.clone();
                best.save(&best_dir)?;
            }
            let n = sums.3.max(1) as f64;
            let rec = AnchorLogRecord {
                step: state.step,
                loss: sums.0 / n,
                ce: sums.1 / n,
                cost_err: sums.2 / n,
                val: Some(v),
                metrics,
            };
            tracing::info!(
                step = rec.step,
                loss = rec.loss,
                ce = rec.ce,
                cost_err = rec.cost_err,
                val = v,
                "anchored metric"
            );
            crate::log::append_jsonl(&log_path, &rec)?;
            log.push(rec);
            sums = (0.0, 0.0, 0.0, 0);
            save_last(&last, &current, &opt, &state)?;
        }
    }
    Ok(AnchorTrainReport {
        best,
        best_val: state.best_val,
        best_step: state.best_step.unwrap_or(0),
        log,
    })
}

/// Checks an anchored-metric run's inputs (a valid config, usable scenes whose features fit
/// the config's layout) and writes its config to `out/train_config.json`.
fn check_anchor_run(samples: &[AnchorSample], cfg: &AnchorTrainConfig, out: &Path) -> Result<()> {
    cfg.validate()?;
    if samples.is_empty() {
        return Err(Error::Input(
            "no usable training scenes: every scene's context named fewer than two terrains; \
             raise the scene count or the context size"
                .into(),
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io("create", out, e))?;
    let cfg_path = out.join("train_config.json");
    let mut cfg_bytes = serde_json::to_vec_pretty(cfg).map_err(|source| Error::Json {
        path: cfg_path.clone(),
        source,
    })?;
    cfg_bytes.push(b'\n');
    write_atomic(&cfg_path, &cfg_bytes)?;

    let dim = cfg.anchor.layout().dim();
    if let Some(s) = samples.iter().find(|s| s.dim() != dim) {
        return Err(Error::Config(format!(
            "the training scenes have {}-value features but the config's layout has {dim}; \
             build the samples with the same feature config",
            s.dim()
        )));
    }
    Ok(())
}

/// The saved state of the optimiser, by tensor name.
type OptimizerState = std::collections::HashMap<String, Tensor>;

/// The metric, the state and the optimiser state a run starts from: the last checkpoint's in
/// `last` when there is one, else a fresh metric at step 0.
fn anchor_start(
    cfg: &AnchorTrainConfig,
    last: &Path,
) -> Result<(AnchorNet, AnchorTrainState, Option<OptimizerState>)> {
    Ok(
        match read_json::<AnchorTrainState>(&last.join("state.json")) {
            Ok(state) => {
                let net = AnchorNet::load(last)?;
                let opt = candle_core::safetensors::load(
                    last.join("optimizer.safetensors"),
                    &Device::Cpu,
                )?;
                tracing::info!(step = state.step, "resuming the anchored metric");
                (net, state, Some(opt))
            }
            Err(_) => (
                initial_metric(cfg)?,
                AnchorTrainState {
                    step: 0,
                    best_val: None,
                    best_step: None,
                },
                None,
            ),
        },
    )
}

/// A fresh run's metric: the diagonal one of the config, or that of `init_from`'s checkpoint.
fn initial_metric(cfg: &AnchorTrainConfig) -> Result<AnchorNet> {
    let Some(dir) = &cfg.init_from else {
        return Ok(AnchorNet::init(cfg.anchor.clone())?);
    };
    let start = AnchorNet::load(dir)?;
    let (theirs, ours) = (&start.config().features, &cfg.anchor.features);
    // How the extra scales follow an image's size is an inference setting, as the sharpness
    // is: the metric's layout and what each of its columns reads do not depend on it.
    let layout_of = |f: &spacer_model::FeatureConfig| spacer_model::FeatureConfig {
        extra_scales_by_side: None,
        ..f.clone()
    };
    if layout_of(theirs) != layout_of(ours) || start.config().latent_dim != cfg.anchor.latent_dim {
        return Err(Error::Config(format!(
            "init_from {}: its features ({theirs:?}, {} latent channels) are not the run's \
             ({ours:?}, {}); start from a checkpoint with the run's features",
            dir.display(),
            start.config().latent_dim,
            cfg.anchor.latent_dim
        )));
    }
    tracing::info!(from = %dir.display(), "starting from a checkpoint's metric");
    Ok(AnchorNet::from_parts(
        cfg.anchor.clone(),
        start.metric().clone(),
    )?)
}

/// One optimiser step after `step` on `cfg.batch_scenes` seeded scenes; returns the loss and
/// the mean cross-entropy and cost error of its scenes. Errors when the loss diverges.
fn anchor_step(
    samples: &[AnchorSample],
    cfg: &AnchorTrainConfig,
    var: &candle_core::Var,
    opt: &mut AdamW,
    step: u64,
) -> Result<(f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0ba7_c4e5);
    rng.set_stream(step);
    let mut total: Option<Tensor> = None;
    let (mut ce_sum, mut cost_sum) = (0f64, 0f64);
    for _ in 0..cfg.batch_scenes {
        let s = &samples[rng.gen_range(0..samples.len())];
        let (l, ce, c) = s.loss(
            var.as_tensor(),
            cfg.ce_weight,
            cfg.cost_weight,
            cfg.loss_spread_power,
        )?;
        ce_sum += f64::from(ce.to_scalar::<f32>()?);
        cost_sum += f64::from(c.to_scalar::<f32>()?);
        total = Some(match total {
            Some(t) => (t + l)?,
            None => l,
        });
    }
    let Some(total) = total else {
        return Err(Error::Config("batch_scenes must be at least 1".into()));
    };
    let loss = (total / cfg.batch_scenes as f64)?;
    let loss_value = f64::from(loss.to_scalar::<f32>()?);
    if !loss_value.is_finite() {
        return Err(Error::Config(format!(
            "the anchored metric's loss diverged at step {step} ({loss_value}); lower lr"
        )));
    }
    let grads = loss.backward()?;
    opt.step(&[grads.get(var.as_tensor()).cloned()], cfg.lr)?;
    Ok((
        loss_value,
        ce_sum / cfg.batch_scenes as f64,
        cost_sum / cfg.batch_scenes as f64,
    ))
}

/// The latest network, optimiser and state, written to `<dir>.tmp` and renamed to `dir`.
fn save_last(dir: &Path, net: &AnchorNet, opt: &AdamW, state: &AnchorTrainState) -> Result<()> {
    spacer_io::write_dir_atomic(dir, |tmp| -> Result<()> {
        net.save(tmp)?;
        spacer_model::save_safetensors_atomic(
            &opt.state_tensors(),
            &tmp.join("optimizer.safetensors"),
        )?;
        let path = tmp.join("state.json");
        let bytes = serde_json::to_vec_pretty(state).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        Ok(write_atomic(&path, &bytes)?)
    })
}

/// Scores a network on the first `n` scenes of a synthetic dataset folder (written by
/// `cargo xtask synth`, e.g. from the test textures): pair-ordering accuracy, Spearman
/// correlation of strength and gap, and the costmap MAE after the paper's normalisation, as
/// [`crate::evaluate_checkpoint`] scores the paper's network.
pub fn evaluate_anchor(
    net: &AnchorNet,
    vae: &TinyAutoencoder,
    data: &Path,
    n: usize,
) -> Result<EvalMetrics> {
    let ds = spacer_synth::Dataset::open(data)?;
    let bt = BradleyTerry::new(ds.manifest().config.beta)?;
    let mut acc = spacer_model::MetricAccumulator::default();
    for i in 0..n.min(ds.len()) {
        let s = ds.get(i)?;
        let costmap = net.costmap(vae, &s.image, &s.context, &bt)?;
        let labels: Vec<u32> = s.labels.iter().map(|&l| u32::from(l)).collect();
        let pairs: Vec<(u32, u32, f32)> = s
            .context
            .iter()
            .filter_map(|p| Some((p.preferred_terrain?, p.other_terrain?, p.strength)))
            .collect();
        acc.add_scene(costmap.costs(), &s.costmap, &labels, &pairs);
    }
    Ok(acc.finish())
}
