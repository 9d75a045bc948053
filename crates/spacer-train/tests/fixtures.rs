//! Shared fixtures of the training tests: shared-material paths (or the committed copies), the frozen autoencoder, tiny synthetic datasets and tiny configs.

use std::path::{Path, PathBuf};

use spacer_model::{HeadKind, ModelConfig, TrainConfig};
use spacer_nn::{TinyAutoencoder, VaeWeights};
use spacer_synth::{SynthConfig, TextureBank, WriteOptions};

/// The workspace root.
pub(crate) fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The shared material: `SPACER_SHARED`, else `shared` beside the workspace.
pub(crate) fn shared_root() -> PathBuf {
    std::env::var_os("SPACER_SHARED")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared"))
}

/// The folder named by the environment variable `var`, else `shared` in the shared material
/// when it is there, else the committed copy `fixture` (relative to the workspace root).
pub(crate) fn shared_or_fixture(var: &str, shared: &str, fixture: &str) -> PathBuf {
    if let Some(dir) = std::env::var_os(var).filter(|v| !v.is_empty()) {
        return PathBuf::from(dir);
    }
    let dir = shared_root().join(shared);
    if dir.is_dir() {
        dir
    } else {
        workspace_root().join(fixture)
    }
}

/// The taef2 folder: `SPACER_VAE_DIR`, the shared copy, else the repository's.
pub(crate) fn vae_dir() -> PathBuf {
    shared_or_fixture("SPACER_VAE_DIR", "models/taef2", spacer_nn::REPO_VAE_DIR)
}

/// The texture photos (`train/`, `test/`): `SPACER_TEXTURES`, the shared bank, else the
/// fixtures' eight.
pub(crate) fn textures_dir() -> PathBuf {
    shared_or_fixture("SPACER_TEXTURES", "textures", "data/fixtures/textures")
}

/// The taef2 weights of [`vae_dir`].
pub(crate) fn vae_weights() -> VaeWeights {
    VaeWeights::resolve(Some(&vae_dir())).expect("taef2 weights")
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
