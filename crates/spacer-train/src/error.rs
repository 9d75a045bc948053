//! The crate's error type: the training data, the run, its checkpoints and logs.

use std::path::PathBuf;

/// Errors of spacer-train.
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
    /// A line of a JSON-lines log does not parse.
    #[error("bad record on line {line} of {}: {source}; fix or delete that line", path.display())]
    LogLine {
        /// The log.
        path: std::path::PathBuf,
        /// The 1-based line number.
        line: usize,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A configuration value is invalid.
    #[error("invalid config: {0}")]
    Config(String),
    /// The Bradley-Terry scale of a training config is invalid.
    #[error("invalid config: {0}")]
    Scale(#[source] spacer_prefs::Error),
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
    /// The model failed (building the network, reading a checkpoint, inference).
    #[error(transparent)]
    Model(#[from] spacer_model::Error),
    /// The synthetic dataset could not be generated or read.
    #[error("synthetic dataset: {0}")]
    Dataset(#[from] spacer_synth::Error),
    /// A synthetic dataset was read but cannot be trained on (empty, scenes without terrain
    /// ids, mixed sizes).
    #[error("unusable training data: {0}")]
    UnusableDataset(String),
    /// The loss stopped being a finite number.
    #[error(
        "the training loss diverged at step {step} (loss {loss}); lower the learning rate or \
         resume from an earlier checkpoint"
    )]
    Diverged {
        /// The optimiser step.
        step: u64,
        /// The loss value (NaN or infinite).
        loss: f64,
    },
    /// An input (image, context, dataset sample) cannot be used.
    #[error("invalid input: {0}")]
    Input(String),
    /// A preference context is invalid.
    #[error("preference context: {0}")]
    Prefs(#[from] spacer_prefs::Error),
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
