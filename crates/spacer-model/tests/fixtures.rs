//! Shared fixtures of the model tests: shared-material paths, the frozen autoencoder, tiny synthetic datasets and tiny configs.

use std::path::{Path, PathBuf};

use spacer_model::{HeadKind, ModelConfig, TinyAutoencoder, TrainConfig, VaeWeights};
use spacer_synth::{SynthConfig, TextureBank, WriteOptions};

/// The workspace root.
pub(crate) fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `SPACER_VAE_DIR`, else `../shared/models/taef2` from the workspace root.
pub(crate) fn vae_dir() -> PathBuf {
    std::env::var_os("SPACER_VAE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared/models/taef2"))
}

/// `SPACER_TEXTURES`, else `../shared/textures` from the workspace root.
pub(crate) fn textures_dir() -> PathBuf {
    std::env::var_os("SPACER_TEXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared/textures"))
}

/// The taef2 weights from the shared folder.
pub(crate) fn vae_weights() -> VaeWeights {
    VaeWeights::resolve(Some(&vae_dir())).expect("taef2 weights in SPACER_VAE_DIR or ../shared")
}

/// The frozen taef2 autoencoder.
pub(crate) fn vae() -> TinyAutoencoder {
    spacer_model::load_taef2(&vae_weights()).expect("taef2 loads")
}

/// Writes a small synthetic dataset of `count` scenes of `size` pixels from the test textures.
pub(crate) fn tiny_dataset(dir: &Path, count: usize, size: u32, seed: u64) {
    let bank = TextureBank::from_dir(&textures_dir().join("test"), 2 * size).expect("texture bank");
    let cfg = SynthConfig {
        size_px: size,
        k_min: 2,
        k_max: 3,
        max_context_pairs: 3,
        patch_size_px: 16,
        ..SynthConfig::default()
    };
    let opts = WriteOptions {
        out: dir.to_path_buf(),
        count,
        seed,
        texture_source: textures_dir().join("test").display().to_string(),
        contact_sheet_samples: 0,
    };
    spacer_synth::write_dataset(&bank, &cfg, &opts, &|| {}).expect("dataset written");
}

/// A tiny network (two levels of 32 channels) for fast tests.
pub(crate) fn tiny_model(head: HeadKind) -> ModelConfig {
    ModelConfig {
        channels: vec![32, 32],
        self_attention: vec![false, true],
        groups: 8,
        context_dim: 32,
        strength_dim: 8,
        heads: 2,
        patch_px: 16,
        head,
        light_head_channels: 16,
        ..ModelConfig::default()
    }
}

/// A tiny training config.
pub(crate) fn tiny_train(head: HeadKind, steps: u64) -> TrainConfig {
    TrainConfig {
        model: tiny_model(head),
        seed: 11,
        steps,
        batch_size: 2,
        grad_accum: 2,
        lr: 1e-3,
        warmup_steps: 1,
        decode_crop: Some(2),
        val_scenes: 2,
        val_every: 2,
        checkpoint_every: 1,
        log_every: 1,
        ..TrainConfig::default()
    }
}
