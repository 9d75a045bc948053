//! The crate's error type: building the networks, reading checkpoints, inference.

use std::path::PathBuf;

/// Errors of spacer-model.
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
    /// A JSON file (config, state, log) could not be parsed or written.
    #[error("bad JSON in {}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A configuration value is invalid.
    #[error("invalid config: {0}")]
    Config(String),
    /// A SPACER checkpoint directory is incomplete or inconsistent.
    #[error("bad checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong and what to do.
        reason: String,
    },
    /// The frozen autoencoder or a kernel failed (its weights missing, corrupt or unreadable).
    #[error(transparent)]
    Nn(#[from] spacer_nn::Error),
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// An input (image, context, dataset sample) cannot be used.
    #[error("invalid input: {0}")]
    Input(String),
    /// A preference context is invalid.
    #[error("preference context: {0}")]
    Prefs(#[from] spacer_prefs::Error),
    /// A costmap's grid has no cell, or its costs do not fill it exactly.
    #[error("costmap: {}", size_problem(*width, *height, *len))]
    CostmapSize {
        /// Width in cells.
        width: u32,
        /// Height in cells.
        height: u32,
        /// How many costs were given.
        len: usize,
    },
    /// An image could not be decoded or encoded.
    #[error("image {}: {source}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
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

/// The message of [`Error::CostmapSize`]: what is wrong with the grid.
fn size_problem(width: u32, height: u32, len: usize) -> String {
    if width == 0 || height == 0 {
        format!("is {width} x {height} cells; a costmap needs at least one cell")
    } else {
        let cells = width as usize * height as usize;
        format!("holds {len} values for {width} x {height} = {cells} cells")
    }
}
