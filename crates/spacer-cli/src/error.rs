//! The error type of the `spacer` operator tool's library.

use std::path::PathBuf;

/// Everything that can go wrong in the operator tool's library.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// Reading or writing a file failed.
    #[error("cannot {action} {path}: {source}")]
    Io {
        /// What was being done (`read`, `write`, `create`, ...).
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("{what}: {source}")]
    Image {
        /// Which image and what was being done.
        what: String,
        /// The underlying error.
        source: image::ImageError,
    },
    /// An image is larger than this tool accepts.
    #[error("image is {width} x {height} pixels, more than the {max_side} pixels a side (and {max_pixels} pixels in all) this tool accepts; downscale it first")]
    ImageTooLarge {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Largest accepted side.
        max_side: u32,
        /// Largest accepted pixel count.
        max_pixels: u64,
    },
    /// A preference context is invalid.
    #[error("preference context: {source}")]
    Prefs {
        /// The underlying error.
        #[from]
        source: spacer_prefs::Error,
    },
    /// An argument or request field is invalid.
    #[error("{field}: {reason}")]
    Invalid {
        /// The argument or field.
        field: String,
        /// What is wrong and what to do.
        reason: String,
    },
    /// The frozen autoencoder's weights could not be found, verified, downloaded or loaded
    /// (its message and source are those of the underlying error, which names the weights).
    #[error(transparent)]
    Weights {
        /// The underlying error (missing, corrupt, not downloadable or unreadable files).
        source: spacer_nn::Error,
    },
    /// The costmap method could not run.
    #[error("costmap ({method}): {message}")]
    Costmap {
        /// The method that failed.
        method: &'static str,
        /// What went wrong.
        message: String,
    },
    /// The costmap model of a method failed (its network, encoder or settings).
    #[error("costmap ({method}): {source}")]
    Model {
        /// The method that failed.
        method: &'static str,
        /// The underlying error (boxed: it is large).
        source: Box<spacer_model::Error>,
    },
    /// A method's checkpoint could not be loaded.
    #[error("costmap ({method}): cannot load the checkpoint {path}: {source}")]
    Checkpoint {
        /// The method whose checkpoint it is.
        method: &'static str,
        /// The checkpoint's folder.
        path: PathBuf,
        /// The underlying error (boxed: it is large).
        source: Box<spacer_model::Error>,
    },
    /// The planner found no path.
    #[error("planning: {message}")]
    Plan {
        /// What went wrong.
        message: String,
    },
    /// The planner refused the grid or the endpoints it was asked to plan on.
    #[error("planning: {source}")]
    Planner {
        /// The underlying error.
        #[from]
        source: spacer_plan::Error,
    },
    /// spacer-plan refused an argument: the planner's settings, or a costmap's grid.
    #[error("{field}: {source}")]
    PlanSettings {
        /// The argument or field.
        field: &'static str,
        /// The underlying error.
        source: spacer_plan::Error,
    },
    /// A file's JSON could not be written.
    #[error("{what}: {source}")]
    Json {
        /// Which file.
        what: &'static str,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// `spacer serve` could not start its runtime, its socket or its thread.
    #[error("{field}: cannot {action}: {source}{hint}")]
    Serve {
        /// The argument or command the failure is about (`serve`, `--port`, `--bind`).
        field: &'static str,
        /// What could not be done.
        action: String,
        /// What to do about it (empty, or starting with `; `).
        hint: &'static str,
        /// The underlying error.
        source: std::io::Error,
    },
}

impl Error {
    /// An [`Error::Invalid`] for `field`.
    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Io`] for `path`.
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

/// Result with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
