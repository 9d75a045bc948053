//! The error type of spacer-prefs: every failure names what is wrong and, for a pair, its index.

use std::path::PathBuf;

/// Everything that can go wrong when reading, validating or inverting a preference context.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// The text is not JSON, or its top level is not the expected object.
    #[error("preference context is not valid json: {source}")]
    Json {
        /// The parser's error (it carries line and column).
        #[source]
        source: serde_json::Error,
    },
    /// The top level of the document is not a JSON object.
    #[error(
        "preference context must be a json object with \"version\" and \"pairs\", found {found}"
    )]
    NotAnObject {
        /// The kind of JSON value found instead.
        found: &'static str,
    },
    /// A top-level field is missing.
    #[error("preference context has no \"{field}\" field; a version 1 file has \"version\": 1 and \"pairs\": [...]")]
    MissingField {
        /// The missing field.
        field: &'static str,
    },
    /// A top-level field is not known to this version of the format.
    #[error("preference context has an unknown top-level field \"{field}\"; version 1 allows only \"version\" and \"pairs\"")]
    UnknownField {
        /// The unknown field's name.
        field: String,
    },
    /// The `version` field holds a version this build cannot read.
    #[error(
        "preference context version {found} is not supported; this build reads version {supported}"
    )]
    UnsupportedVersion {
        /// The version found, as written in the file.
        found: String,
        /// The version this build reads.
        supported: u32,
    },
    /// The `pairs` field is not an array.
    #[error(
        "preference context field \"pairs\" must be an array of scaled preferences, found {found}"
    )]
    PairsNotArray {
        /// The kind of JSON value found instead.
        found: &'static str,
    },
    /// One pair does not have the shape of a scaled preference (missing, unknown or mistyped field).
    #[error("pair {index}: {source}")]
    PairShape {
        /// Index of the pair in the context (0-based).
        index: usize,
        /// The deserializer's error, which names the field.
        #[source]
        source: serde_json::Error,
    },
    /// One field of one pair has a value that is not allowed.
    #[error("pair {index}, field `{field}`: {reason}")]
    InvalidPair {
        /// Index of the pair in the context (0-based).
        index: usize,
        /// The offending field, e.g. `strength` or `preferred`.
        field: &'static str,
        /// What is wrong and what to do about it.
        reason: String,
    },
    /// The context has no pairs.
    #[error("preference context is empty; give at least one scaled preference")]
    EmptyContext,
    /// The context has more pairs than the model can attend over.
    #[error("preference context has {len} pairs, more than the maximum of {max}; drop or merge the least important pairs")]
    TooLong {
        /// Number of pairs given.
        len: usize,
        /// The maximum, [`crate::MAX_CONTEXT_PAIRS`].
        max: usize,
    },
    /// A Bradley-Terry parameter is not usable.
    #[error("invalid Bradley-Terry scale beta = {beta}; beta must be finite and > 0 (paper: 1)")]
    InvalidBeta {
        /// The rejected beta.
        beta: f32,
    },
    /// The context-level inverse needs a terrain id on both sides of every pair.
    #[error("pair {index}: `{field}` is missing; the context-level inverse needs a terrain id on both sides of every pair")]
    MissingTerrainId {
        /// Index of the pair in the context (0-based).
        index: usize,
        /// `preferred_terrain` or `other_terrain`.
        field: &'static str,
    },
    /// The context-level inverse was given no pairs.
    #[error("cannot infer costs from zero pairs")]
    NoPairs,
    /// The inverse's configuration is not usable.
    #[error("invalid inference config: {reason}")]
    InvalidConfig {
        /// What is wrong.
        reason: String,
    },
    /// The maximum-likelihood iteration did not converge.
    #[error("maximum-likelihood inverse did not converge in {iterations} iterations; raise max_iterations or use least squares")]
    NotConverged {
        /// Iterations run.
        iterations: usize,
    },
    /// Reading or writing a file failed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done, e.g. `cannot read`.
        action: &'static str,
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
