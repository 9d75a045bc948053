//! The crate's error type: kernels, the frozen autoencoder and its weight files.

use std::path::PathBuf;

/// Errors of spacer-nn.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A tensor operation failed (shape mismatch, missing weight, ...).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("cannot {action} {}: {source}", path.display())]
    Io {
        /// What was being done ("read", "write", "rename", ...).
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A configuration value (an autoencoder variant's name, a thread count) is invalid.
    #[error("invalid config: {0}")]
    Config(String),
    /// The frozen autoencoder's weight files are in none of the places searched.
    #[error(
        "the {stem} autoencoder weights are missing: put {stem}_encoder.pth and \
         {stem}_decoder.pth (from https://github.com/madebyollin/taesd) in {} or set \
         SPACER_VAE_DIR to a folder holding them (a clone of the repository has them in \
         data/models/taef2)",
        dir.display()
    )]
    WeightsMissing {
        /// The folder they were expected in.
        dir: PathBuf,
        /// The variant's file stem (`taef2`).
        stem: &'static str,
    },
    /// A weights file does not have the checksum of the upstream file.
    #[error(
        "the autoencoder weights file {} is truncated or corrupt: its sha256 is {found}, \
         expected {expected}; replace it with the upstream file (delete it and run \
         `cargo xtask fetch-weights`)",
        path.display()
    )]
    WeightsCorrupt {
        /// The file.
        path: PathBuf,
        /// sha256 of the upstream file, lowercase hex.
        expected: String,
        /// sha256 of the file found, lowercase hex.
        found: String,
    },
    /// The weights could not be downloaded.
    #[error(
        "could not download the autoencoder weights from {url} ({source}); put \
         {stem}_encoder.pth and {stem}_decoder.pth in {} or set SPACER_VAE_DIR",
        dir.display()
    )]
    WeightsDownload {
        /// The address tried first.
        url: String,
        /// The folder the files were to go to.
        dir: PathBuf,
        /// The variant's file stem (`taef2`).
        stem: &'static str,
        /// Why the download failed.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A weights file cannot be read, or its tensors do not fit the autoencoder.
    #[error("cannot load the autoencoder weights {}: {reason} ({source})", path.display())]
    WeightsLoad {
        /// The file (or its folder, when the pair does not fit).
        path: PathBuf,
        /// What was wrong and what to do.
        reason: String,
        /// The underlying error (boxed: it is large, and this error is rare).
        #[source]
        source: Box<candle_core::Error>,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Whether this is about the frozen autoencoder's weights (missing, corrupt, not
    /// downloadable, unreadable).
    pub fn is_autoencoder_weights(&self) -> bool {
        matches!(
            self,
            Self::WeightsMissing { .. }
                | Self::WeightsCorrupt { .. }
                | Self::WeightsDownload { .. }
                | Self::WeightsLoad { .. }
        )
    }

    /// An I/O error on `path`.
    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
        source: std::io::Error,
    ) -> Self {
        Self::Io {
            action,
            path: path.into(),
            source,
        }
    }
}
