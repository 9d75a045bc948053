//! Paths of the test material: the shared folder when it is there, else the copies committed
//! with the repository.

use std::path::PathBuf;

/// The workspace root.
pub(crate) fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The folder named by the environment variable `var`, else `shared` in the shared material
/// (`SPACER_SHARED`, else `shared` beside the workspace) when it is there, else the committed
/// copy `fixture` (relative to the workspace root).
fn shared_or_fixture(var: &str, shared: &str, fixture: &str) -> PathBuf {
    if let Some(dir) = std::env::var_os(var).filter(|v| !v.is_empty()) {
        return PathBuf::from(dir);
    }
    let root = std::env::var_os("SPACER_SHARED")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared"));
    let dir = root.join(shared);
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
