//! Where the frozen autoencoder's weights come from: a directory flag, `SPACER_VAE_DIR`, the repository's copy, the user cache, then a checksum-verified download.

use std::ffi::OsString;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use sha2::{Digest, Sha256};

use crate::{Error, Result};

/// Which member of the TAESD family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaesdVariant {
    /// Stable Diffusion 1/2/XL latent space: 4 channels.
    Taesd,
    /// Stable Diffusion 3 latent space: 16 channels.
    Taesd3,
    /// FLUX.1 latent space: 16 channels.
    Taef1,
    /// FLUX.2 latent space: 32 channels, mid blocks with the group-norm branch.
    Taef2,
}

impl TaesdVariant {
    /// Latent channels of this variant.
    pub fn latent_channels(self) -> usize {
        match self {
            Self::Taesd => 4,
            Self::Taesd3 | Self::Taef1 => 16,
            Self::Taef2 => 32,
        }
    }

    /// Whether the blocks at latent resolution carry the group-norm "pool" branch.
    pub fn midblock_group_norm(self) -> bool {
        matches!(self, Self::Taef2)
    }

    /// File-name stem used upstream (`taef2` -> `taef2_encoder.pth`).
    pub fn file_stem(self) -> &'static str {
        match self {
            Self::Taesd => "taesd",
            Self::Taesd3 => "taesd3",
            Self::Taef1 => "taef1",
            Self::Taef2 => "taef2",
        }
    }
}

impl std::str::FromStr for TaesdVariant {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "taesd" => Ok(Self::Taesd),
            "taesd3" => Ok(Self::Taesd3),
            "taef1" => Ok(Self::Taef1),
            "taef2" => Ok(Self::Taef2),
            other => Err(Error::Config(format!(
                "unknown autoencoder variant {other:?}; expected taesd, taesd3, taef1 or taef2"
            ))),
        }
    }
}

/// Environment variable naming a directory that holds the autoencoder files.
pub const VAE_DIR_ENV: &str = "SPACER_VAE_DIR";
/// Environment variable that, set to `1`, forbids the download step (offline machines, CI).
pub const NO_DOWNLOAD_ENV: &str = "SPACER_NO_DOWNLOAD";
/// Where a clone of the repository keeps the taef2 weights, relative to its root.
pub const REPO_VAE_DIR: &str = "data/models/taef2";

/// Upstream commit the taef2 files and checksums come from (madebyollin/taesd).
const TAESD_COMMIT: &str = "5cccb12dc72074a4be35680c3b108548a7c69978";

/// sha256 of the upstream files, by file name (`data/models/taef2/SOURCE.md`).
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

/// How long a download may wait for the connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a download may wait for the next bytes.
const READ_TIMEOUT: Duration = Duration::from_secs(60);
/// A download longer than this is not a weights file of this family (each is a few MB).
const MAX_DOWNLOAD_BYTES: u64 = 256 << 20;

/// Resolved paths of an autoencoder's encoder and decoder weight files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VaeWeights {
    variant: TaesdVariant,
    encoder: PathBuf,
    decoder: PathBuf,
}

impl VaeWeights {
    /// Resolves the taef2 weights: `flag`, then `SPACER_VAE_DIR`, then the repository's copy,
    /// then the cache directory, then a download into the cache (see [`VaeSearch`]).
    pub fn resolve(flag: Option<&Path>) -> Result<Self> {
        VaeSearch::from_env(flag).resolve(TaesdVariant::Taef2)
    }

    /// The weights of `variant` in `dir` (`<stem>_encoder.pth` or `.safetensors`, same for the
    /// decoder), checksum-verified where the checksum is known. Never downloads.
    pub fn from_dir(dir: &Path, variant: TaesdVariant) -> Result<Self> {
        let find = |part: &str| -> Result<PathBuf> {
            find_file(dir, variant, part).ok_or_else(|| missing(dir, variant))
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

/// `<stem>_<part>.pth` or `.safetensors` in `dir`, if there is one.
fn find_file(dir: &Path, variant: TaesdVariant, part: &str) -> Option<PathBuf> {
    ["pth", "safetensors"]
        .iter()
        .map(|ext| dir.join(format!("{}_{part}.{ext}", variant.file_stem())))
        .find(|p| p.is_file())
}

/// Whether `dir` holds both files of `variant` (verified or not).
fn holds(dir: &Path, variant: TaesdVariant) -> bool {
    find_file(dir, variant, "encoder").is_some() && find_file(dir, variant, "decoder").is_some()
}

/// The places [`VaeWeights::resolve`] looks, in order; build one by hand to control the search
/// (tests point the folders at temporary directories and switch `download` off).
#[derive(Debug, Clone)]
pub struct VaeSearch {
    /// An explicit directory (`--vae DIR`); when set, it must hold the files.
    pub flag: Option<PathBuf>,
    /// `SPACER_VAE_DIR`; when set, it must hold the files.
    pub env_dir: Option<PathBuf>,
    /// The repository's copy (see [`repo_vae_dir`]); used when it holds the variant's files.
    pub repo_dir: Option<PathBuf>,
    /// The per-user cache (`$XDG_CACHE_HOME/spacer/taef2` or `~/.cache/spacer/taef2`).
    pub cache_dir: Option<PathBuf>,
    /// Whether to download missing files into `cache_dir` (off when `SPACER_NO_DOWNLOAD=1`).
    pub download: bool,
    /// The addresses a file `NAME` is downloaded from, tried in order: each with `/NAME`
    /// appended (see [`default_download_urls`]).
    pub download_urls: Vec<String>,
}

impl VaeSearch {
    /// The search the command-line tools use: `flag`, `SPACER_VAE_DIR`, the repository's copy
    /// (from the current folder), the user cache, download.
    pub fn from_env(flag: Option<&Path>) -> Self {
        let cwd = std::env::current_dir().ok();
        Self::with_env(flag, |name| std::env::var_os(name), cwd.as_deref())
    }

    /// The same search with the environment read through `var` and the repository's copy
    /// looked for from `cwd` upwards (tests pass a fake environment instead of changing the
    /// process's).
    pub fn with_env(
        flag: Option<&Path>,
        var: impl Fn(&str) -> Option<OsString>,
        cwd: Option<&Path>,
    ) -> Self {
        let var = |name: &str| var(name).filter(|v| !v.is_empty());
        let cache_root = var("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| var("HOME").map(|h| PathBuf::from(h).join(".cache")));
        Self {
            flag: flag.map(Path::to_path_buf),
            env_dir: var(VAE_DIR_ENV).map(PathBuf::from),
            repo_dir: repo_vae_dir(cwd),
            cache_dir: cache_root.map(|r| r.join("spacer").join("taef2")),
            download: var(NO_DOWNLOAD_ENV).is_none_or(|v| v != "1"),
            download_urls: default_download_urls(),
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
        if let Some(dir) = self.repo_dir.as_deref().filter(|d| holds(d, variant)) {
            return VaeWeights::from_dir(dir, variant);
        }
        let Some(cache) = &self.cache_dir else {
            let dir = self
                .repo_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from("~/.cache/spacer/taef2"));
            return Err(missing(&dir, variant));
        };
        let cached = VaeWeights::from_dir(cache, variant);
        match cached {
            Ok(w) => return Ok(w),
            // A corrupt cached file is replaced by a fresh download, or reported as it is.
            Err(Error::WeightsCorrupt { .. }) if self.download => {}
            Err(e @ Error::WeightsCorrupt { .. }) => return Err(e),
            Err(e) if !self.download => return Err(e),
            Err(_) => {}
        }
        for part in ["encoder", "decoder"] {
            let name = format!("{}_{part}.pth", variant.file_stem());
            if known_sha256(&name).is_none() {
                // Without a known checksum nothing is downloaded.
                return Err(missing(cache, variant));
            }
            let have = cache.join(&name);
            if !(have.is_file() && verify(&have).is_ok()) {
                download(&name, cache, variant, &self.download_urls)?;
            }
        }
        VaeWeights::from_dir(cache, variant)
    }
}

/// The upstream addresses of the TAESD files: the pinned commit first, then the main branch.
pub fn default_download_urls() -> Vec<String> {
    vec![
        format!("https://github.com/madebyollin/taesd/raw/{TAESD_COMMIT}"),
        "https://github.com/madebyollin/taesd/raw/main".to_owned(),
    ]
}

/// The repository's copy of the taef2 weights: [`REPO_VAE_DIR`] in `start` or the nearest
/// folder above it that has one, else in the workspace this crate was built in.
pub fn repo_vae_dir(start: Option<&Path>) -> Option<PathBuf> {
    let from_start = start.and_then(|s| {
        s.ancestors()
            .map(|a| a.join(REPO_VAE_DIR))
            .find(|d| d.is_dir())
    });
    from_start.or_else(|| {
        // spacer-model lives in `crates/spacer-model` of the workspace.
        let built_in = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(REPO_VAE_DIR);
        built_in.is_dir().then_some(built_in)
    })
}

/// The error for "the files are not there", saying where to put them.
fn missing(dir: &Path, variant: TaesdVariant) -> Error {
    Error::WeightsMissing {
        dir: dir.to_path_buf(),
        stem: variant.file_stem(),
    }
}

pub(crate) fn known_sha256(file_name: &str) -> Option<&'static str> {
    KNOWN_SHA256
        .iter()
        .find(|(n, _)| *n == file_name)
        .map(|(_, s)| *s)
}

/// Lowercase hex of a digest.
fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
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
    Ok(hex(&hasher.finalize()))
}

/// Checks `path` against the known upstream checksum of its file name, if there is one.
fn verify(path: &Path) -> Result<()> {
    let Some(expected) = path
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(known_sha256)
    else {
        return Ok(());
    };
    let found = sha256_file(path)?;
    if found != expected {
        return Err(Error::WeightsCorrupt {
            path: path.to_path_buf(),
            expected: expected.to_owned(),
            found,
        });
    }
    Ok(())
}

/// Downloads `name` into `dir` from the first of `urls` that serves it with the known
/// checksum: into a temporary file in `dir`, renamed into place once verified.
fn download(name: &str, dir: &Path, variant: TaesdVariant, urls: &[String]) -> Result<()> {
    let Some(expected) = known_sha256(name) else {
        return Err(missing(dir, variant));
    };
    std::fs::create_dir_all(dir).map_err(|e| Error::io("create", dir, e))?;
    let dest = dir.join(name);
    let part = dir.join(format!(".{name}.part-{}", std::process::id()));
    let agent = ureq::AgentBuilder::new()
        .timeout_connect(CONNECT_TIMEOUT)
        .timeout_read(READ_TIMEOUT)
        .build();
    let mut first_failure: Option<(String, Box<dyn std::error::Error + Send + Sync>)> = None;
    for base in urls {
        let url = format!("{}/{name}", base.trim_end_matches('/'));
        tracing::info!(%url, dest = %dest.display(), "downloading autoencoder weights");
        match fetch_to(&agent, &url, &part) {
            Ok(found) if found == expected => {
                return std::fs::rename(&part, &dest).map_err(|e| Error::io("rename", &dest, e));
            }
            Ok(found) => {
                let why = format!(
                    "the file served is truncated or a different version: its sha256 is \
                     {found}, expected {expected}"
                );
                tracing::warn!(%url, "{why}");
                first_failure.get_or_insert((url, why.into()));
            }
            Err(e) => {
                tracing::warn!(%url, "download failed: {e}");
                first_failure.get_or_insert((url, e));
            }
        }
        let _ = std::fs::remove_file(&part);
    }
    let _ = std::fs::remove_file(&part);
    let (url, source) = first_failure.unwrap_or_else(|| {
        (
            "(no address)".to_owned(),
            "no download address is configured".into(),
        )
    });
    Err(Error::WeightsDownload {
        url,
        dir: dir.to_path_buf(),
        stem: variant.file_stem(),
        source,
    })
}

/// Streams `url` into `part` and returns the sha256 of what was written.
fn fetch_to(
    agent: &ureq::Agent,
    url: &str,
    part: &Path,
) -> std::result::Result<String, Box<dyn std::error::Error + Send + Sync>> {
    let response = agent.get(url).call()?;
    let mut body = response.into_reader().take(MAX_DOWNLOAD_BYTES + 1);
    let mut file = std::fs::File::create(part)
        .map_err(|e| format!("cannot create {}: {e}", part.display()))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut total = 0u64;
    loop {
        let n = body.read(&mut buf)?;
        if n == 0 {
            break;
        }
        total += n as u64;
        if total > MAX_DOWNLOAD_BYTES {
            return Err(format!("the file is larger than {MAX_DOWNLOAD_BYTES} bytes").into());
        }
        hasher.update(&buf[..n]);
        file.write_all(&buf[..n])
            .map_err(|e| format!("cannot write {}: {e}", part.display()))?;
    }
    file.sync_all()
        .map_err(|e| format!("cannot write {}: {e}", part.display()))?;
    Ok(hex(&hasher.finalize()))
}
