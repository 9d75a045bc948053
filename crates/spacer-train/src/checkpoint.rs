//! Writing training checkpoints (weights, config, optimiser state, training state) and reading
//! back what a resumed run needs.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use spacer_model::{
    read_json, save_safetensors_atomic, CheckpointConfig, CONFIG_FILE, OPTIMIZER_FILE, STATE_FILE,
    WEIGHTS_FILE,
};

use crate::{Error, Result};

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

fn json_bytes<T: Serialize>(value: &T, path: &Path) -> Result<Vec<u8>> {
    let mut v = serde_json::to_vec_pretty(value).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    v.push(b'\n');
    Ok(v)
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

/// Writes a checkpoint directory atomically: everything goes into `<dir>.tmp`, which then
/// takes `dir`'s place ([`spacer_io::write_dir_atomic`]).
pub fn write_checkpoint(dir: &Path, c: &CheckpointContents) -> Result<()> {
    spacer_io::write_dir_atomic(dir, |tmp| -> Result<()> {
        let mut half = HashMap::new();
        for (k, v) in c.weights {
            half.insert(k.clone(), v.to_dtype(DType::F16)?);
        }
        save_safetensors_atomic(&half, &tmp.join(WEIGHTS_FILE))?;
        let cfg_path = tmp.join(CONFIG_FILE);
        spacer_io::write_atomic(&cfg_path, &json_bytes(c.config, &cfg_path)?)?;
        if let Some(opt) = c.optimizer {
            save_safetensors_atomic(opt, &tmp.join(OPTIMIZER_FILE))?;
        }
        let st_path = tmp.join(STATE_FILE);
        spacer_io::write_atomic(&st_path, &json_bytes(c.state, &st_path)?)?;
        Ok(())
    })
}
