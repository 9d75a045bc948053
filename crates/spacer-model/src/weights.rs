//! Where the frozen autoencoder's weights come from: a directory flag, `SPACER_VAE_DIR`, the user cache, then a checksum-verified download.

use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::autoencoder::TaesdVariant;
use crate::{Error, Result};

/// Environment variable naming a directory that holds the autoencoder files.
pub const VAE_DIR_ENV: &str = "SPACER_VAE_DIR";
/// Environment variable that, set to `1`, forbids the download step (offline machines, CI).
pub const NO_DOWNLOAD_ENV: &str = "SPACER_NO_DOWNLOAD";

/// Upstream commit the taef2 files and checksums come from (madebyollin/taesd).
const TAESD_COMMIT: &str = "5cccb12dc72074a4be35680c3b108548a7c69978";

/// sha256 of the upstream files, by file name (from `../shared/models/taef2/SOURCE.md`).
const KNOWN_SHA256: &[(&str, &str)] = &[
    (
        "taef2_encoder.pth",
        "10a4e1021e89d7551eaf161352da8dbd0b1aa83872ae28b150c1df1ce2f147b6",
    ),
    (
        "taef2_decoder.pth",
        "0a44a31e1ae59eb9dbf9359d24942fd3ef5928162c1800d97a28c61d51be0ab5",
    ),
];

/// Resolved paths of an autoencoder's encoder and decoder weight files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VaeWeights {
    variant: TaesdVariant,
    encoder: PathBuf,
    decoder: PathBuf,
}

impl VaeWeights {
    /// Resolves the taef2 weights: `flag`, then `SPACER_VAE_DIR`, then the cache directory, then
    /// a download into the cache (see [`VaeSearch`]).
    pub fn resolve(flag: Option<&Path>) -> Result<Self> {
        VaeSearch::from_env(flag).resolve(TaesdVariant::Taef2)
    }

    /// The weights of `variant` in `dir` (`<stem>_encoder.pth` or `.safetensors`, same for the
    /// decoder), checksum-verified where the checksum is known. Never downloads.
    pub fn from_dir(dir: &Path, variant: TaesdVariant) -> Result<Self> {
        let find = |part: &str| -> Result<PathBuf> {
            for ext in ["pth", "safetensors"] {
                let p = dir.join(format!("{}_{part}.{ext}", variant.file_stem()));
                if p.is_file() {
                    return Ok(p);
                }
            }
            Err(missing(dir, variant))
        };
        let w = Self {
            variant,
            encoder: find("encoder")?,
            decoder: find("decoder")?,
        };
        verify(&w.encoder)?;
        verify(&w.decoder)?;
        Ok(w)
    }

    /// The variant these files belong to.
    pub fn variant(&self) -> TaesdVariant {
        self.variant
    }

    /// The encoder file.
    pub fn encoder(&self) -> &Path {
        &self.encoder
    }

    /// The decoder file.
    pub fn decoder(&self) -> &Path {
        &self.decoder
    }
}

/// The places [`VaeWeights::resolve`] looks, in order; build one by hand to control the search
/// (tests point `cache_dir` at a temporary directory and switch `download` off).
#[derive(Debug, Clone)]
pub struct VaeSearch {
    /// An explicit directory (`--vae DIR`); when set, it must hold the files.
    pub flag: Option<PathBuf>,
    /// `SPACER_VAE_DIR`; when set, it must hold the files.
    pub env_dir: Option<PathBuf>,
    /// The per-user cache (`$XDG_CACHE_HOME/spacer/taef2` or `~/.cache/spacer/taef2`).
    pub cache_dir: Option<PathBuf>,
    /// Whether to download missing files into `cache_dir` (off when `SPACER_NO_DOWNLOAD=1`).
    pub download: bool,
}

impl VaeSearch {
    /// The search the command-line tools use: `flag`, `SPACER_VAE_DIR`, the user cache, download.
    pub fn from_env(flag: Option<&Path>) -> Self {
        let env_dir = std::env::var_os(VAE_DIR_ENV)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from);
        let cache_root = std::env::var_os("XDG_CACHE_HOME")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")));
        Self {
            flag: flag.map(Path::to_path_buf),
            env_dir,
            cache_dir: cache_root.map(|r| r.join("spacer").join("taef2")),
            download: std::env::var(NO_DOWNLOAD_ENV).map_or(true, |v| v != "1"),
        }
    }

    /// Finds (or downloads) the weights of `variant`.
    pub fn resolve(&self, variant: TaesdVariant) -> Result<VaeWeights> {
        if let Some(dir) = &self.flag {
            return VaeWeights::from_dir(dir, variant);
        }
        if let Some(dir) = &self.env_dir {
            return VaeWeights::from_dir(dir, variant);
        }
        let Some(cache) = &self.cache_dir else {
            return Err(missing(Path::new("~/.cache/spacer/taef2"), variant));
        };
        if let Ok(w) = VaeWeights::from_dir(cache, variant) {
            return Ok(w);
        }
        if !self.download {
            return Err(missing(cache, variant));
        }
        for part in ["encoder", "decoder"] {
            let name = format!("{}_{part}.pth", variant.file_stem());
            if known_sha256(&name).is_none() {
                return Err(missing(cache, variant));
            }
            download(&name, cache)?;
        }
        VaeWeights::from_dir(cache, variant)
    }
}

/// The error for "the files are not there", saying where to put them.
fn missing(dir: &Path, variant: TaesdVariant) -> Error {
    let stem = variant.file_stem();
    Error::Checkpoint {
        path: dir.to_path_buf(),
        reason: format!(
            "the {stem} autoencoder weights are missing: put {stem}_encoder.pth and \
             {stem}_decoder.pth (from https://github.com/madebyollin/taesd) in this directory, \
             or point --vae / {VAE_DIR_ENV} at a directory holding them, or run \
             `cargo xtask fetch-weights` with internet access"
        ),
    }
}

fn known_sha256(file_name: &str) -> Option<&'static str> {
    KNOWN_SHA256
        .iter()
        .find(|(n, _)| *n == file_name)
        .map(|(_, s)| *s)
}

/// sha256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io("open", path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io("read", path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Checks `path` against the known upstream checksum of its file name, if there is one.
fn verify(path: &Path) -> Result<()> {
    match path.file_name().and_then(|n| n.to_str()) {
        Some(name) => verify_as(path, name),
        None => Ok(()),
    }
}

/// Checks the file at `path` against the known checksum of the upstream file `name`, if any.
fn verify_as(path: &Path, name: &str) -> Result<()> {
    let Some(expected) = known_sha256(name) else {
        return Ok(());
    };
    let got = sha256_file(path)?;
    if got != expected {
        return Err(Error::Checkpoint {
            path: path.to_path_buf(),
            reason: format!(
                "sha256 of {name} is {got}, expected {expected}: the file is corrupt or a \
                 different version; delete it and run `cargo xtask fetch-weights`"
            ),
        });
    }
    Ok(())
}

/// Downloads `name` from upstream into `dir` with `curl`, verifies it, and renames it into place.
fn download(name: &str, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io("create", dir, e))?;
    let dest = dir.join(name);
    let part = dir.join(format!(".{name}.part-{}", std::process::id()));
    let urls = [
        format!("https://github.com/madebyollin/taesd/raw/{TAESD_COMMIT}/{name}"),
        format!("https://github.com/madebyollin/taesd/raw/main/{name}"),
    ];
    let mut last_err = String::new();
    for url in &urls {
        tracing::info!(%url, dest = %dest.display(), "downloading autoencoder weights");
        let status = std::process::Command::new("curl")
            .args([
                "--fail",
                "--location",
                "--silent",
                "--show-error",
                "--retry",
                "2",
            ])
            .arg("--output")
            .arg(&part)
            .arg(url)
            .status();
        match status {
            Ok(s) if s.success() => match verify_as(&part, name) {
                Ok(()) => {
                    return std::fs::rename(&part, &dest)
                        .map_err(|e| Error::io("rename", &dest, e));
                }
                Err(e) => last_err = e.to_string(),
            },
            Ok(s) => last_err = format!("curl exited with {s} for {url}"),
            Err(e) => last_err = format!("cannot run curl ({e})"),
        }
        let _ = std::fs::remove_file(&part);
    }
    let _ = std::fs::remove_file(&part);
    Err(Error::Checkpoint {
        path: dir.to_path_buf(),
        reason: format!(
            "cannot download {name}: {last_err}; without internet, put {name} in this directory"
        ),
    })
}
