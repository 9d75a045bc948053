//! `log.jsonl`, one JSON record per line, appended as training goes: the paper trainer's
//! [`LogRecord`]s and the anchored trainer's records alike.

use std::io::Write;
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use spacer_model::EvalMetrics;

use crate::{Error, Result};

/// One line of `log.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRecord {
    /// `"train"`, `"val"` (held-out synthetic scenes) or `"real_val"` (real labelled
    /// images; `loss` is then the selection score, `l1` and `l2` are 0).
    pub kind: String,
    /// Optimiser steps done when the record was written.
    pub step: u64,
    /// Learning rate of the step (train records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// `L1 + lambda L2` (or the single term in use).
    pub loss: f64,
    /// Preference term.
    pub l1: f64,
    /// Reconstruction term.
    pub l2: f64,
    /// The auxiliary latent term, unweighted (train records of runs with `latent_weight > 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent: Option<f64>,
    /// The auxiliary normalised-MAE term, unweighted (train records of runs with
    /// `normalised_weight > 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalised: Option<f64>,
    /// Global gradient norm before clipping (train records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f64>,
    /// Seconds the step (or the validation pass) took.
    pub secs: f64,
    /// Validation metrics (val records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metrics: Option<EvalMetrics>,
    /// The real validation's figures by name (real_val records).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub real: std::collections::BTreeMap<String, f64>,
}

/// The log kind of a validation on real labelled images.
pub const REAL_VAL_KIND: &str = "real_val";

impl LogRecord {
    /// The record of a real validation at `step` that scored `score` and `real` and took `secs`.
    pub(crate) fn real_validation(
        step: u64,
        score: f64,
        real: std::collections::BTreeMap<String, f64>,
        secs: f64,
    ) -> Self {
        Self {
            kind: REAL_VAL_KIND.into(),
            step,
            lr: None,
            loss: score,
            l1: 0.0,
            l2: 0.0,
            latent: None,
            normalised: None,
            grad_norm: None,
            secs,
            metrics: None,
            real,
        }
    }
}

/// Reads every record of a JSON-lines log (an absent file is an empty log).
///
/// A last line that does not parse is what a run killed mid-append leaves behind: it is skipped
/// with a warning, so that the run can resume. A bad line anywhere else is an error naming it.
pub(crate) fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .collect();
    let mut out = Vec::with_capacity(lines.len());
    for (k, &(number, line)) in lines.iter().enumerate() {
        match serde_json::from_str(line) {
            Ok(record) => out.push(record),
            Err(source) if k + 1 == lines.len() && !text.ends_with('\n') => {
                tracing::warn!(
                    path = %path.display(),
                    line = number + 1,
                    %source,
                    "skipping the torn last line of the log (a run stopped mid-write)"
                );
            }
            Err(source) => {
                return Err(Error::LogLine {
                    path: path.to_path_buf(),
                    line: number + 1,
                    source,
                })
            }
        }
    }
    Ok(out)
}

/// Rewrites a JSON-lines log with `records`, atomically.
pub(crate) fn write_jsonl<T: Serialize>(path: &Path, records: &[T]) -> Result<()> {
    let mut bytes = Vec::new();
    for r in records {
        let line = serde_json::to_string(r).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })?;
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
    }
    Ok(spacer_io::write_atomic(path, &bytes)?)
}

/// Appends one record as a line.
pub(crate) fn append_jsonl<T: Serialize>(path: &Path, record: &T) -> Result<()> {
    let line = serde_json::to_string(record).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::io("open", path, e))?;
    writeln!(f, "{line}").map_err(|e| Error::io("append to", path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_torn_last_line_is_skipped_and_a_torn_middle_line_is_an_error() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("log.jsonl");
        std::fs::write(&path, "[1]\n[2]\n[3, 4").expect("write");
        let got: Vec<Vec<u32>> = read_jsonl(&path).expect("torn tail skipped");
        assert_eq!(got, vec![vec![1], vec![2]]);
        std::fs::write(&path, "[1]\n[2\n[3]\n").expect("write");
        let err = read_jsonl::<Vec<u32>>(&path).expect_err("torn middle line");
        assert!(err.to_string().contains("line 2"), "{err}");
    }
}
