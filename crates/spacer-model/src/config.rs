//! Versioned, serde configs of the model (`ModelConfig`) and of a training run (`TrainConfig`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Version of the on-disk model config format. Version 2 made the context layout
/// [`ContextLayout::Side`] with [`ModelConfig::latent_matching`] the default; version 1 files
/// (which predate both fields, or left them at their version-1 defaults) are read with
/// [`migrate_model_configs`].
pub(crate) const MODEL_CONFIG_VERSION: u32 = 2;
/// Version of the on-disk training config format.
pub(crate) const TRAIN_CONFIG_VERSION: u32 = 1;

/// What turns the UNet's output latents into a costmap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadKind {
    /// The paper's design: the frozen taef2 decoder, then the mean of its three channels.
    Decoder,
    /// Decoder-free ablation: a small trainable conv head on the output latents and a nearest
    /// upsampling by 8.
    Light,
}

/// How the context encoder lays out the tokens of one scaled preference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextLayout {
    /// The paper's tuple as one token per patch position:
    /// `proj([F_I(t1), F_I(t2), alpha v_strong + (1 - alpha) v_weak])`.
    Pair,
    /// Experimental: each side of the pair gets its own tokens,
    /// `proj([F_I(t), strength embedding]) + side embedding` (preferred / other), so that one
    /// attention head can tell which side a pixel resembles. See docs/MODEL.md.
    Side,
}

/// Sizes of the SPACER network (context encoder and latent UNet).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Format version: this build writes the current one and migrates version 1 on reading.
    #[serde(default = "default_model_version")]
    pub version: u32,
    /// Channels of the frozen autoencoder's latents (32 for taef2).
    #[serde(default = "default_latent_channels")]
    pub latent_channels: usize,
    /// Channels of each UNet level, from the finest (1/8 of the image) to the coarsest; each
    /// further level halves the resolution.
    #[serde(default = "default_channels")]
    pub channels: Vec<usize>,
    /// Whether each level also has self-attention (cross-attention is on every level).
    #[serde(default = "default_self_attention")]
    pub self_attention: Vec<bool>,
    /// Groups of every group norm; must divide every level's channel count.
    #[serde(default = "default_groups")]
    pub groups: usize,
    /// Width of the context tokens.
    #[serde(default = "default_context_dim")]
    pub context_dim: usize,
    /// Width of the strength embeddings `v_strong`, `v_weak`.
    #[serde(default = "default_strength_dim")]
    pub strength_dim: usize,
    /// Attention heads (must divide every level's channels).
    #[serde(default = "default_heads")]
    pub heads: usize,
    /// Side of a context patch in pixels (patches are resized to it before encoding).
    #[serde(default = "default_patch_px")]
    pub patch_px: u32,
    /// The costmap head.
    #[serde(default = "default_head")]
    pub head: HeadKind,
    /// Channels of the light head's hidden layer (used by [`HeadKind::Light`] only).
    #[serde(default = "default_light_channels")]
    pub light_head_channels: usize,
    /// Token layout of the context encoder (default [`ContextLayout::Side`], which latent
    /// matching needs; [`ContextLayout::Pair`] is the paper's tuple read literally).
    #[serde(default = "default_context_layout")]
    pub context_layout: ContextLayout,
    /// Latent matching in the cross-attention (needs [`ContextLayout::Side`]): every block adds
    /// `s_h * cos(z(x) - mu, z(t) - mu)` to its attention scores, the cosine between the frozen
    /// encoder's latent at pixel `x` (average-pooled to the block's level) and the mean latent of
    /// token `t`'s patch, both centred on the image's mean latent `mu`; `s_h` is a learned scale
    /// per head (starts at 10). See docs/MODEL.md, "Latent matching".
    #[serde(default = "default_latent_matching")]
    pub latent_matching: bool,
}

/// Initial value of the learned per-head scale of [`ModelConfig::latent_matching`].
pub(crate) const MATCH_SCALE_INIT: f64 = 10.0;

fn default_context_layout() -> ContextLayout {
    ContextLayout::Side
}
fn default_latent_matching() -> bool {
    true
}

/// Upgrades every model config inside a parsed JSON document (the value of any `"model"` key,
/// at any depth) from version 1 to the current version: a missing `context_layout` meant
/// `"pair"` and a missing `latent_matching` meant `false` there. Later versions are left as
/// they are (and rejected by [`ModelConfig::validate`] if unknown).
pub(crate) fn migrate_model_configs(value: &mut serde_json::Value) {
    let serde_json::Value::Object(map) = value else {
        return;
    };
    if let Some(serde_json::Value::Object(model)) = map.get_mut("model") {
        if model.get("version").and_then(serde_json::Value::as_u64) == Some(1) {
            model
                .entry("context_layout")
                .or_insert_with(|| "pair".into());
            model
                .entry("latent_matching")
                .or_insert_with(|| false.into());
            model.insert("version".into(), MODEL_CONFIG_VERSION.into());
        }
    }
    for child in map.values_mut() {
        migrate_model_configs(child);
    }
}

/// Parses a JSON document holding model configs, migrating old ones
/// ([`migrate_model_configs`]).
pub(crate) fn from_json_migrating<T: serde::de::DeserializeOwned>(
    text: &str,
) -> serde_json::Result<T> {
    let mut value: serde_json::Value = serde_json::from_str(text)?;
    migrate_model_configs(&mut value);
    serde_json::from_value(value)
}

fn default_model_version() -> u32 {
    MODEL_CONFIG_VERSION
}
fn default_latent_channels() -> usize {
    32
}
fn default_channels() -> Vec<usize> {
    vec![96, 192, 192]
}
fn default_self_attention() -> Vec<bool> {
    vec![false, true, true]
}
fn default_groups() -> usize {
    32
}
fn default_context_dim() -> usize {
    256
}
fn default_strength_dim() -> usize {
    64
}
fn default_heads() -> usize {
    4
}
fn default_patch_px() -> u32 {
    32
}
fn default_head() -> HeadKind {
    HeadKind::Decoder
}
fn default_light_channels() -> usize {
    64
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            version: MODEL_CONFIG_VERSION,
            latent_channels: default_latent_channels(),
            channels: default_channels(),
            self_attention: default_self_attention(),
            groups: default_groups(),
            context_dim: default_context_dim(),
            strength_dim: default_strength_dim(),
            heads: default_heads(),
            patch_px: default_patch_px(),
            head: default_head(),
            light_head_channels: default_light_channels(),
            context_layout: default_context_layout(),
            latent_matching: default_latent_matching(),
        }
    }
}

impl ModelConfig {
    /// The pixel side an image must be a multiple of: 8 for the autoencoder times 2 per
    /// downsampling level.
    pub(crate) fn image_multiple(&self) -> u32 {
        8 << (self.channels.len().saturating_sub(1))
    }

    /// Checks every field; the message names the bad one.
    pub(crate) fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::Config(msg));
        if self.version != MODEL_CONFIG_VERSION {
            return bad(format!(
                "model config version {} is not supported (expected {MODEL_CONFIG_VERSION})",
                self.version
            ));
        }
        if self.channels.is_empty() || self.channels.len() > 4 {
            return bad(format!(
                "channels must list 1 to 4 levels, got {}",
                self.channels.len()
            ));
        }
        if self.self_attention.len() != self.channels.len() {
            return bad(format!(
                "self_attention has {} entries but channels has {} levels",
                self.self_attention.len(),
                self.channels.len()
            ));
        }
        if self.groups == 0 || self.heads == 0 {
            return bad("groups and heads must be at least 1".into());
        }
        for &c in &self.channels {
            if c == 0 || c % self.groups != 0 || c % self.heads != 0 {
                return bad(format!(
                    "level channels {c} must be a positive multiple of groups {} and heads {}",
                    self.groups, self.heads
                ));
            }
        }
        if self.latent_channels == 0 || self.context_dim == 0 || self.strength_dim == 0 {
            return bad("latent_channels, context_dim and strength_dim must be at least 1".into());
        }
        if self.patch_px < 8 || !self.patch_px.is_multiple_of(8) {
            return bad(format!(
                "patch_px must be a positive multiple of 8, got {}",
                self.patch_px
            ));
        }
        if self.light_head_channels == 0 {
            return bad("light_head_channels must be at least 1".into());
        }
        if self.latent_matching && self.context_layout != ContextLayout::Side {
            return bad(
                "latent_matching needs context_layout \"side\" (a token must show one patch); \
                 set both, or turn latent_matching off"
                    .into(),
            );
        }
        Ok(())
    }
}

/// Which terms of the loss are used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossMode {
    /// `L1 + lambda * L2` (the paper's choice).
    Both,
    /// Preference loss only.
    L1Only,
    /// Pixel-wise reconstruction only.
    L2Only,
}

/// A training run: model, optimiser, schedule, loss and bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Format version: this build reads and writes only the current one.
    #[serde(default = "default_train_version")]
    pub version: u32,
    /// The network.
    #[serde(default)]
    pub model: ModelConfig,
    /// Seed of initialisation, batch order and crops.
    #[serde(default)]
    pub seed: u64,
    /// Optimiser steps.
    #[serde(default = "default_steps")]
    pub steps: u64,
    /// Scenes per micro-batch.
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Micro-batches whose gradients are summed (averaged) per optimiser step.
    #[serde(default = "default_accum")]
    pub grad_accum: usize,
    /// Peak learning rate (after warmup).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Linear warmup steps from 0 to `lr`.
    #[serde(default = "default_warmup")]
    pub warmup_steps: u64,
    /// Final learning rate as a fraction of `lr` at the end of the cosine decay.
    #[serde(default = "default_min_lr_frac")]
    pub min_lr_fraction: f64,
    /// AdamW weight decay.
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
    /// AdamW beta1.
    #[serde(default = "default_beta1")]
    pub adam_beta1: f64,
    /// AdamW beta2.
    #[serde(default = "default_beta2")]
    pub adam_beta2: f64,
    /// Gradients are clipped to this global L2 norm (0 = off).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    /// Loss terms.
    #[serde(default = "default_loss_mode")]
    pub loss: LossMode,
    /// Weight of L2; `None`: calibrated at initialisation so that L1 is `l1_over_l2` times
    /// lambda * L2 (the paper's "L1 is 5x L2").
    #[serde(default)]
    pub lambda: Option<f64>,
    /// Target ratio L1 / (lambda L2) at initialisation when `lambda` is calibrated.
    #[serde(default = "default_ratio")]
    pub l1_over_l2: f64,
    /// Huber delta of both loss terms (PyTorch's default 1).
    #[serde(default = "default_delta")]
    pub huber_delta: f64,
    /// Bradley-Terry scale; `None`: taken from the dataset's config.
    #[serde(default)]
    pub beta: Option<f32>,
    /// Decode only a random `k x k` latent crop per scene (`None`: the whole latent).
    #[serde(default = "default_crop")]
    pub decode_crop: Option<usize>,
    /// Use at most this many training scenes (`None`: all); limits the latent cache time.
    #[serde(default)]
    pub max_train_scenes: Option<usize>,
    /// Validation scenes used during training (the first ones of the validation set).
    #[serde(default = "default_val_scenes")]
    pub val_scenes: usize,
    /// Validate every this many steps (0 = only at the end).
    #[serde(default = "default_val_every")]
    pub val_every: u64,
    /// Checkpoint every this many steps (0 = only at the end).
    #[serde(default = "default_ckpt_every")]
    pub checkpoint_every: u64,
    /// Log the losses every this many steps.
    #[serde(default = "default_log_every")]
    pub log_every: u64,
    /// Start the decoder head at a uniform grey costmap: the UNet's output convolution gets the
    /// frozen encoder's latent of a 0.5 grey image as its bias and its random weights scaled by
    /// this factor (1 = plain random initialisation). See docs/MODEL.md, "Initialisation".
    #[serde(default = "default_out_init_scale")]
    pub out_init_scale: f64,
    /// Warm start: take the initial weights from this checkpoint directory (its model config
    /// must equal `model`) instead of the seeded initialisation, with a fresh optimizer and
    /// learning-rate schedule. With `lambda` unset, the checkpoint's lambda is kept. Ignored when
    /// resuming (the resumed checkpoint already holds the weights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
    /// Precision of the frozen autoencoder's convolutions during training and validation:
    /// `"f32"` (default) or `"bf16"` (AMX or AVX-512 BF16 products with f32 accumulation where
    /// the CPU has them; docs/KERNELS.md, "bf16"). The trainable layers stay f32.
    #[serde(default)]
    pub frozen_precision: spacer_nn::FrozenPrecision,
    /// Weight of an auxiliary term that is not in the paper (0, the default, trains the paper's
    /// loss exactly): the mean Huber distance between the UNet's output latents and the frozen
    /// encoder's latents of the target costmap drawn as a grey image. It keeps the decoder's
    /// input on the encoder's manifold, where the decoder paints no dot grid and no overshoot.
    /// See docs/MODEL.md, "The latent term". Needs the decoder head.
    #[serde(default)]
    pub latent_weight: f64,
    /// Weight of an auxiliary term that is not in the paper (0, the default, trains the paper's
    /// loss exactly): the paper's evaluation metric itself, the MAE between the target and the
    /// decoded costmap after min/max normalisation (`spacer_model::normalised_mae`), over the
    /// decoded crop. It pulls in the stray extreme pixels that set the normalisation's range.
    /// See docs/MODEL.md, "The normalised term".
    #[serde(default)]
    pub normalised_weight: f64,
}

fn default_out_init_scale() -> f64 {
    0.1
}
fn default_train_version() -> u32 {
    TRAIN_CONFIG_VERSION
}
fn default_steps() -> u64 {
    1000
}
fn default_batch() -> usize {
    8
}
fn default_accum() -> usize {
    1
}
fn default_lr() -> f64 {
    3e-4
}
fn default_warmup() -> u64 {
    50
}
fn default_min_lr_frac() -> f64 {
    0.05
}
fn default_wd() -> f64 {
    0.01
}
fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_clip() -> f64 {
    1.0
}
fn default_loss_mode() -> LossMode {
    LossMode::Both
}
fn default_ratio() -> f64 {
    5.0
}
fn default_delta() -> f64 {
    1.0
}
fn default_crop() -> Option<usize> {
    Some(8)
}
fn default_val_scenes() -> usize {
    64
}
fn default_val_every() -> u64 {
    200
}
fn default_ckpt_every() -> u64 {
    100
}
fn default_log_every() -> u64 {
    10
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            version: TRAIN_CONFIG_VERSION,
            model: ModelConfig::default(),
            seed: 0,
            steps: default_steps(),
            batch_size: default_batch(),
            grad_accum: default_accum(),
            lr: default_lr(),
            warmup_steps: default_warmup(),
            min_lr_fraction: default_min_lr_frac(),
            weight_decay: default_wd(),
            adam_beta1: default_beta1(),
            adam_beta2: default_beta2(),
            grad_clip: default_clip(),
            loss: default_loss_mode(),
            lambda: None,
            l1_over_l2: default_ratio(),
            huber_delta: default_delta(),
            beta: None,
            decode_crop: default_crop(),
            max_train_scenes: None,
            val_scenes: default_val_scenes(),
            val_every: default_val_every(),
            checkpoint_every: default_ckpt_every(),
            log_every: default_log_every(),
            out_init_scale: default_out_init_scale(),
            init_from: None,
            frozen_precision: spacer_nn::FrozenPrecision::F32,
            latent_weight: 0.0,
            normalised_weight: 0.0,
        }
    }
}

impl TrainConfig {
    /// Reads a config from a JSON file and validates it.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
        let cfg: Self = from_json_migrating(&text).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every field; the message names the bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(Error::Config(msg));
        if self.version != TRAIN_CONFIG_VERSION {
            return bad(format!(
                "train config version {} is not supported (expected {TRAIN_CONFIG_VERSION})",
                self.version
            ));
        }
        self.model.validate()?;
        if self.steps == 0 || self.batch_size == 0 || self.grad_accum == 0 {
            return bad("steps, batch_size and grad_accum must be at least 1".into());
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("lr must be finite and > 0, got {}", self.lr));
        }
        if !(self.out_init_scale.is_finite() && self.out_init_scale >= 0.0) {
            return bad(format!(
                "out_init_scale must be finite and >= 0, got {}",
                self.out_init_scale
            ));
        }
        if !(0.0..=1.0).contains(&self.min_lr_fraction) {
            return bad("min_lr_fraction must be in [0, 1]".into());
        }
        if !(self.huber_delta.is_finite() && self.huber_delta > 0.0) {
            return bad("huber_delta must be finite and > 0".into());
        }
        if let Some(l) = self.lambda {
            if !(l.is_finite() && l >= 0.0) {
                return bad(format!("lambda must be finite and >= 0, got {l}"));
            }
        }
        if let Some(b) = self.beta {
            if !(b.is_finite() && b > 0.0) {
                return bad(format!("beta must be finite and > 0, got {b}"));
            }
        }
        if let Some(k) = self.decode_crop {
            if k == 0 {
                return bad("decode_crop must be at least 1 latent pixel".into());
            }
        }
        if !(self.l1_over_l2.is_finite() && self.l1_over_l2 > 0.0) {
            return bad("l1_over_l2 must be finite and > 0".into());
        }
        if !(self.latent_weight.is_finite() && self.latent_weight >= 0.0) {
            return bad(format!(
                "latent_weight must be finite and >= 0, got {}",
                self.latent_weight
            ));
        }
        if !(self.normalised_weight.is_finite() && self.normalised_weight >= 0.0) {
            return bad(format!(
                "normalised_weight must be finite and >= 0, got {}",
                self.normalised_weight
            ));
        }
        if self.latent_weight > 0.0 && self.model.head != HeadKind::Decoder {
            return bad(
                "latent_weight > 0 needs head \"decoder\": the light head has no decoder latents; \
                 set latent_weight to 0"
                    .into(),
            );
        }
        Ok(())
    }

    /// Learning rate at optimiser step `step` (0-based): linear warmup, then cosine decay to
    /// `min_lr_fraction * lr` at `steps`.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let t = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let min = self.lr * self.min_lr_fraction;
        min + (self.lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip() {
        let cfg = TrainConfig::default();
        cfg.validate().expect("default config is valid");
        let json = serde_json::to_string(&cfg).expect("serialise");
        let back: TrainConfig = serde_json::from_str(&json).expect("parse");
        assert_eq!(back, cfg);
    }

    #[test]
    fn schedule_warms_up_then_decays() {
        let cfg = TrainConfig {
            steps: 100,
            warmup_steps: 10,
            ..TrainConfig::default()
        };
        assert!(cfg.lr_at(0) < cfg.lr_at(5));
        assert!((cfg.lr_at(9) - cfg.lr).abs() < 1e-12);
        assert!(cfg.lr_at(50) < cfg.lr_at(10));
        assert!((cfg.lr_at(100) - cfg.lr * cfg.min_lr_fraction).abs() < 1e-12);
    }

    #[test]
    fn a_version_1_model_config_reads_as_the_pair_layout_without_matching() {
        let old = r#"{"version": 1, "model": {"version": 1, "head": "light"}, "seed": 3}"#;
        let cfg: TrainConfig = from_json_migrating(old).expect("a version 1 config parses");
        assert_eq!(cfg.model.version, MODEL_CONFIG_VERSION);
        assert_eq!(cfg.model.context_layout, ContextLayout::Pair);
        assert!(!cfg.model.latent_matching);
        assert_eq!(cfg.model.head, HeadKind::Light);
        // Fields a version 1 file does name are kept.
        let named =
            r#"{"model": {"version": 1, "context_layout": "side", "latent_matching": true}}"#;
        let cfg: TrainConfig = from_json_migrating(named).expect("parses");
        assert_eq!(cfg.model.context_layout, ContextLayout::Side);
        assert!(cfg.model.latent_matching);
        // A current file without the fields gets the current defaults.
        let new: TrainConfig =
            from_json_migrating(r#"{"model": {"head": "light"}}"#).expect("parses");
        assert_eq!(new.model.context_layout, ContextLayout::Side);
        assert!(new.model.latent_matching);
    }

    #[test]
    fn latent_matching_needs_the_side_layout() {
        let cfg = ModelConfig {
            context_layout: ContextLayout::Pair,
            ..ModelConfig::default()
        };
        let err = cfg.validate().expect_err("pair tokens show two patches");
        assert!(err.to_string().contains("latent_matching"), "{err}");
        let off = ModelConfig {
            latent_matching: false,
            ..cfg
        };
        off.validate()
            .expect("the pair layout without matching is valid");
    }

    #[test]
    fn bad_channels_are_named() {
        let cfg = ModelConfig {
            channels: vec![100],
            self_attention: vec![false],
            ..ModelConfig::default()
        };
        let err = cfg.validate().expect_err("100 is not a multiple of 32");
        assert!(err.to_string().contains("100"));
    }

    #[test]
    fn auxiliary_weights_must_be_finite_and_non_negative() {
        for w in [-0.5, f64::NAN, f64::INFINITY] {
            let cfg = TrainConfig {
                normalised_weight: w,
                ..TrainConfig::default()
            };
            let err = cfg.validate().expect_err("a bad weight is refused");
            assert!(err.to_string().contains("normalised_weight"), "{err}");
        }
        let cfg = TrainConfig {
            normalised_weight: 3.0,
            ..TrainConfig::default()
        };
        assert!(cfg.validate().is_ok());
        // Old configs without the field read as the paper's loss.
        let text = serde_json::to_string(&TrainConfig::default()).expect("json");
        let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");
        v.as_object_mut()
            .expect("object")
            .remove("normalised_weight");
        let back: TrainConfig = serde_json::from_value(v).expect("reads without the field");
        assert_eq!(back.normalised_weight, 0.0);
    }
}
