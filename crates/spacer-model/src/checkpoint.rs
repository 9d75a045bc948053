//! Checkpoint directories: f16 weights (`model.safetensors`), the config (`config.json`), the optimizer state with f32 master weights (`optimizer.safetensors`) and the step (`state.json`); this module reads what inference needs.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{ModelConfig, TrainConfig};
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

/// Reads a JSON file of a checkpoint (config, state, anchored config), migrating config
/// layouts of earlier versions.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
    crate::config::from_json_migrating(&text).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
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

/// Writes tensors to `path` as safetensors, atomically.
pub fn save_safetensors_atomic(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let bytes =
        safetensors::serialize(tensors.iter(), None).map_err(|source| Error::Checkpoint {
            path: path.to_path_buf(),
            reason: format!("cannot serialise its tensors: {source}"),
        })?;
    Ok(spacer_io::write_atomic(path, &bytes)?)
}
