//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while generating, writing or reading synthetic data.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// A file or folder could not be read or written.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A texture photo could not be decoded.
    #[error("cannot decode texture {}: {source}; use a readable PNG or JPEG file", path.display())]
    TextureDecode {
        /// The texture file.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A texture photo is too small to crop from.
    #[error(
        "texture {} is only {width} x {height} pixels; give an image of at least {min_side_px} pixels a side",
        path.display()
    )]
    TextureTooSmall {
        /// The texture file.
        path: PathBuf,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The smallest side accepted.
        min_side_px: u32,
    },
    /// A texture folder holds no images.
    #[error("texture folder {} holds no .png/.jpg/.jpeg files; point --textures at a folder of terrain photos (e.g. $SPACER_TEXTURES/train) or leave it out to use the procedural bank", path.display())]
    NoTextures {
        /// The folder.
        path: PathBuf,
    },
    /// A configuration value is out of range.
    #[error("invalid synthesis config: {field} {reason}")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The bank has too few terrain kinds for the configured number of regions.
    #[error("the texture bank has {available} terrain kinds but a scene needs at least {needed}; add textures of other kinds or lower k_min")]
    TooFewKinds {
        /// Kinds in the bank.
        available: usize,
        /// Kinds needed.
        needed: usize,
    },
    /// A scene could not be built within the attempt budget.
    #[error("scene {index} could not be generated after {attempts} attempts: {reason}")]
    SceneFailed {
        /// The sample index.
        index: u64,
        /// Attempts made.
        attempts: u32,
        /// The last reason.
        reason: String,
    },
    /// An image could not be encoded or written.
    #[error("cannot encode image {}: {source}", path.display())]
    ImageEncode {
        /// The target file.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A JSON file could not be parsed or does not have the expected shape.
    #[error("cannot parse {}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A preference context was rejected by spacer-prefs.
    #[error("preference context {}: {source}", path.display())]
    Context {
        /// The context file (or the sample it belongs to).
        path: PathBuf,
        /// The underlying error.
        source: spacer_prefs::Error,
    },
    /// The output folder already holds a different dataset.
    #[error("{} already holds a dataset made with a different {what}; use a new --out folder or delete this one", path.display())]
    ManifestMismatch {
        /// The dataset folder.
        path: PathBuf,
        /// What differs.
        what: String,
    },
    /// The manifest is of an unknown format or version.
    #[error("{} is not a spacer-synth dataset manifest of version {supported} ({found})", path.display())]
    UnsupportedManifest {
        /// The manifest file.
        path: PathBuf,
        /// What was found.
        found: String,
        /// The version this build reads.
        supported: u32,
    },
    /// The dataset has not been fully written.
    #[error("dataset {} is incomplete: {missing} of {count} samples are missing (first: sample {first_missing}); rerun `cargo xtask synth` with the same arguments to resume", path.display())]
    Incomplete {
        /// The dataset folder.
        path: PathBuf,
        /// Missing samples.
        missing: usize,
        /// Samples in the manifest.
        count: usize,
        /// The first missing sample index.
        first_missing: usize,
    },
    /// A sample index past the end.
    #[error("sample {index} is out of range: the dataset has {len} samples")]
    OutOfRange {
        /// The index asked for.
        index: usize,
        /// The dataset length.
        len: usize,
    },
    /// A sample on disk is corrupt or inconsistent.
    #[error("sample {index} is corrupt ({}): {reason}; regenerate it by deleting its files and rerunning `cargo xtask synth`", path.display())]
    CorruptSample {
        /// The sample index.
        index: usize,
        /// The offending file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A sample's file on disk cannot be read or parsed.
    #[error("sample {index} is corrupt ({}): {source}; regenerate it by deleting its files and rerunning `cargo xtask synth`", path.display())]
    CorruptFile {
        /// The sample index.
        index: usize,
        /// The offending file.
        path: PathBuf,
        /// Why it cannot be read: the reader's or spacer-prefs' error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
