//! The crate's error type.

use std::path::{Path, PathBuf};

/// Everything that can go wrong while evaluating.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// A file or directory could not be read or written.
    #[error("cannot access {path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("cannot read or write image {path}: {source}")]
    Image {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// An evaluation set is malformed (missing legend, label without image, bad sizes, ...).
    #[error("bad evaluation set at {path}: {reason}")]
    BadDataset {
        /// The set's directory or offending file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// No evaluation data where it was looked for.
    #[error(
        "no evaluation sets found in {path}: pass --eval-dir DIR or set SPACER_EVAL_DIR to a \
         directory whose subfolders each hold images/, labels/, legend.tsv and preferences.json \
         (docs/EVAL.md)"
    )]
    NoEvalData {
        /// The directory searched.
        path: PathBuf,
    },
    /// A set has no `preferences.json`.
    #[error("{}", missing_help(path))]
    MissingPreferences {
        /// The file that should exist.
        path: PathBuf,
    },
    /// A set's `preferences.json` is invalid.
    #[error("invalid {path}: field `{field}`: {reason}")]
    Preferences {
        /// The file.
        path: PathBuf,
        /// The offending field (`orderings.P1`, `version`, ...).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The configuration asks for something impossible.
    #[error("invalid evaluation configuration: {0}")]
    Config(String),
    /// A preference setting could not be turned into costs.
    #[error("preference setting {setting}: {reason}")]
    Setting {
        /// Which setting.
        setting: String,
        /// What went wrong.
        reason: String,
    },
    /// A costmap method failed.
    #[error("method {method} failed on {image}: {source}")]
    Method {
        /// The method's name.
        method: String,
        /// The image it ran on.
        image: String,
        /// What went wrong.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A preference setting's class costs could not be inferred.
    #[error("preference setting {setting}: {source}")]
    SettingCosts {
        /// Which setting.
        setting: String,
        /// What went wrong.
        source: Box<Error>,
    },
    /// spacer-prefs refused a context or a scale.
    #[error("{what}: {source}")]
    Prefs {
        /// What was being checked.
        what: &'static str,
        /// The underlying error.
        source: spacer_prefs::Error,
    },
    /// A costmap model of spacer-model failed.
    #[error("{what}: {source}")]
    Model {
        /// What was being done.
        what: &'static str,
        /// The underlying error.
        source: spacer_model::Error,
    },
    /// The frozen autoencoder's weights could not be found, verified, downloaded or loaded.
    #[error("frozen autoencoder: {source}")]
    Autoencoder {
        /// The underlying error (missing, corrupt, not downloadable or unreadable files).
        source: spacer_nn::Error,
    },
    /// The synthetic dataset or one of its samples could not be read.
    #[error("{what}: {source}{hint}")]
    Synth {
        /// What was being read (`synthetic sample 3`, ...).
        what: String,
        /// What to do about it (empty, or starting with `; `).
        hint: &'static str,
        /// The underlying error (boxed: it is large).
        source: Box<spacer_synth::Error>,
    },
    /// The planner failed.
    #[error("planning failed: {0}")]
    Plan(#[from] spacer_plan::Error),
    /// A tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// JSON (de)serialisation failed.
    #[error("json error in {path}: {source}")]
    Json {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// The message of a set without `preferences.json`: what to write and where.
fn missing_help(path: &Path) -> String {
    format!(
        "{} is missing: write the set's preference settings there (format: docs/EVAL.md, \
         section `preferences.json`), e.g. {{\"version\": 1, \"ignore\": [], \
         \"crop_top_class\": null, \"orderings\": {{\"P1\": [\"cheapest class\", \"...\", \
         \"dearest class\"]}}, \"environments\": []}}",
        path.display()
    )
}
