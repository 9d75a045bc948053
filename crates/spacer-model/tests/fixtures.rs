//! Shared fixtures of the model tests: shared-material paths (or the committed copies), the frozen autoencoder, tiny synthetic datasets and tiny configs.

use std::path::PathBuf;

use spacer_model::{HeadKind, ModelConfig};
use spacer_nn::{TinyAutoencoder, VaeWeights};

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

/// Whether [`textures_dir`] is the shared bank rather than the fixtures (some measured
/// margins hold only on the shared bank's scenes).
pub(crate) fn textures_are_shared() -> bool {
    textures_dir() != workspace_root().join("data/fixtures/textures")
}

/// The taef2 weights of [`vae_dir`].
pub(crate) fn vae_weights() -> VaeWeights {
    VaeWeights::resolve(Some(&vae_dir())).expect("taef2 weights")
}

/// The frozen taef2 autoencoder.
pub(crate) fn vae() -> TinyAutoencoder {
    spacer_model::load_taef2(&vae_weights()).expect("taef2 loads")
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
