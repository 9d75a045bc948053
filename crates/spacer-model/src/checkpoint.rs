//! Checkpoint directories: f16 weights (`model.safetensors`), the config (`config.json`), the optimizer state with f32 master weights (`optimizer.safetensors`) and the step (`state.json`), each directory written atomically.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{ModelConfig, TrainConfig};
use crate::latent_cache::{save_safetensors_atomic, write_atomic};
use crate::{Error, Result};

/// Version of the checkpoint layout.
pub const CHECKPOINT_VERSION: u32 = 1;
/// Weights file (float16).
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Config file.
pub const CONFIG_FILE: &str = "config.json";
/// Optimizer state file (float32 master weights and AdamW moments).
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Training state file.
pub const STATE_FILE: &str = "state.json";

/// `config.json` of a checkpoint: what inference needs to rebuild the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// Layout version, [`CHECKPOINT_VERSION`].
    pub version: u32,
    /// The network.
    pub model: ModelConfig,
    /// Bradley-Terry scale of the training data (strength `2 sigmoid(beta gap) - 1`).
    pub beta: f32,
    /// The training run that produced the weights.
    pub train: TrainConfig,
}

/// `state.json`: where training stands. All randomness of a step is a pure function of
/// `(seed, step)`, so the step is the whole RNG state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimiser steps done.
    pub step: u64,
    /// The L2 weight in use (calibrated at initialisation when the config leaves it open).
    pub lambda: f64,
    /// Seed of the run (the RNG of step `s` is `ChaCha8Rng` seeded by `(seed, s)`).
    pub seed: u64,
    /// Cache key of the training latents.
    pub data_key: String,
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
    crate::config::from_json_migrating(&text).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn json_bytes<T: Serialize>(value: &T, path: &Path) -> Result<Vec<u8>> {
    let mut v = serde_json::to_vec_pretty(value).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    v.push(b'\n');
    Ok(v)
}

/// Reads `config.json` of a checkpoint and checks its version and model config.
pub fn read_config(dir: &Path) -> Result<CheckpointConfig> {
    let path = dir.join(CONFIG_FILE);
    if !path.is_file() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!(
                "no {CONFIG_FILE}; point at a directory written by `cargo xtask train`"
            ),
        });
    }
    let cfg: CheckpointConfig = read_json(&path)?;
    if cfg.version != CHECKPOINT_VERSION {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!(
                "layout version {} is not supported (expected {CHECKPOINT_VERSION})",
                cfg.version
            ),
        });
    }
    cfg.model.validate()?;
    Ok(cfg)
}

/// Reads the f16 weights of a checkpoint as f32 tensors.
pub fn read_weights(dir: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let path = dir.join(WEIGHTS_FILE);
    if !path.is_file() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!("no {WEIGHTS_FILE}"),
        });
    }
    let raw = candle_core::safetensors::load(&path, device)?;
    raw.into_iter()
        .map(|(k, v)| Ok((k, v.to_dtype(DType::F32)?)))
        .collect()
}

/// Reads the training state and optimizer tensors of a checkpoint.
pub fn read_train_state(
    dir: &Path,
    device: &Device,
) -> Result<(TrainState, HashMap<String, Tensor>)> {
    let state: TrainState = read_json(&dir.join(STATE_FILE))?;
    let path = dir.join(OPTIMIZER_FILE);
    if !path.is_file() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!(
                "no {OPTIMIZER_FILE}; this checkpoint holds weights only and cannot be resumed"
            ),
        });
    }
    let opt = candle_core::safetensors::load(&path, device)?;
    Ok((state, opt))
}

/// Everything a checkpoint holds.
#[derive(Debug)]
pub struct CheckpointContents<'a> {
    /// Config.
    pub config: &'a CheckpointConfig,
    /// Trainable weights by name (f32; stored as f16).
    pub weights: &'a std::collections::BTreeMap<String, Tensor>,
    /// Optimizer tensors (`None`: weights-only checkpoint).
    pub optimizer: Option<&'a HashMap<String, Tensor>>,
    /// Training state.
    pub state: &'a TrainState,
}

/// Writes a checkpoint directory atomically: everything goes into `<dir>.tmp`, which is then
/// renamed to `dir` (an existing `dir` is first moved aside and removed).
pub fn write_checkpoint(dir: &Path, c: &CheckpointContents) -> Result<()> {
    let tmp = sibling(dir, ".tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io("remove", &tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io("create", &tmp, e))?;
    let mut half = HashMap::new();
    for (k, v) in c.weights {
        half.insert(k.clone(), v.to_dtype(DType::F16)?);
    }
    save_safetensors_atomic(&half, &tmp.join(WEIGHTS_FILE))?;
    let cfg_path = tmp.join(CONFIG_FILE);
    write_atomic(&cfg_path, &json_bytes(c.config, &cfg_path)?)?;
    if let Some(opt) = c.optimizer {
        save_safetensors_atomic(opt, &tmp.join(OPTIMIZER_FILE))?;
    }
    let st_path = tmp.join(STATE_FILE);
    write_atomic(&st_path, &json_bytes(c.state, &st_path)?)?;
    if dir.exists() {
        let old = sibling(dir, ".old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io("remove", &old, e))?;
        }
        std::fs::rename(dir, &old).map_err(|e| Error::io("rename", dir, e))?;
        std::fs::rename(&tmp, dir).map_err(|e| Error::io("rename", &tmp, e))?;
        std::fs::remove_dir_all(&old).map_err(|e| Error::io("remove", &old, e))?;
    } else {
        std::fs::rename(&tmp, dir).map_err(|e| Error::io("rename", &tmp, e))?;
    }
    Ok(())
}

fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    dir.with_file_name(format!("{name}{suffix}"))
}
