//! Scaled preferences, the preference context, its validation and its versioned JSON format.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::{Error, Patch, Result};

/// The JSON format version this build reads and writes.
pub const CONTEXT_FORMAT_VERSION: u32 = 1;

/// The most pairs a context may hold.
///
/// The model encodes each pair into 16 latent tokens that the UNet's cross attention attends
/// over, so 16 pairs make 256 tokens: the largest context whose attention stays affordable on a
/// CPU at interactive rates (see `docs/PREFERENCES.md`).
pub const MAX_CONTEXT_PAIRS: usize = 16;

/// One scaled preference `(preferred, other, strength)`: the `preferred` terrain has the lower
/// cost, and `strength` in [0, 1] says how strongly (0: no preference, 1: the strongest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScaledPreference {
    /// The preferred terrain (lower cost).
    pub preferred: Patch,
    /// The other terrain (higher cost).
    pub other: Patch,
    /// Strength of the preference, in [0, 1].
    pub strength: f32,
    /// Label id of the preferred side's terrain, when known (synthetic data, evaluation, the
    /// context-level inverse [`crate::infer_costs`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preferred_terrain: Option<u32>,
    /// Label id of the other side's terrain, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub other_terrain: Option<u32>,
}

impl ScaledPreference {
    /// A scaled preference without terrain ids.
    pub fn new(preferred: Patch, other: Patch, strength: f32) -> Self {
        Self {
            preferred,
            other,
            strength,
            preferred_terrain: None,
            other_terrain: None,
        }
    }

    /// The same preference with terrain ids on both sides.
    pub fn with_terrains(mut self, preferred_terrain: u32, other_terrain: u32) -> Self {
        self.preferred_terrain = Some(preferred_terrain);
        self.other_terrain = Some(other_terrain);
        self
    }

    /// Checks this pair; `index` is its position, used in the error.
    pub fn validate(&self, index: usize, image_size: Option<(u32, u32)>) -> Result<()> {
        let invalid = |field: &'static str, reason: String| Error::InvalidPair {
            index,
            field,
            reason,
        };
        if !self.strength.is_finite() {
            return Err(invalid(
                "strength",
                format!(
                    "{} is not a finite number; give a strength in [0, 1]",
                    self.strength
                ),
            ));
        }
        if !(0.0..=1.0).contains(&self.strength) {
            return Err(invalid(
                "strength",
                format!(
                    "{} is outside [0, 1]; to express the opposite preference swap `preferred` and `other`",
                    self.strength
                ),
            ));
        }
        self.preferred
            .check(image_size)
            .map_err(|reason| invalid("preferred", reason))?;
        self.other
            .check(image_size)
            .map_err(|reason| invalid("other", reason))?;
        if self.preferred == self.other {
            return Err(invalid(
                "other",
                "is the same patch as `preferred`; a preference needs two different patches"
                    .to_owned(),
            ));
        }
        Ok(())
    }
}

/// An ordered, variable-length list of scaled preferences (1 to [`MAX_CONTEXT_PAIRS`] pairs).
///
/// The fields are public so that callers can build contexts directly; [`PreferenceContext::validate`]
/// checks one, and [`PreferenceContext::load`] / [`PreferenceContext::from_json_str`] only ever
/// return validated contexts.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PreferenceContext {
    /// The scaled preferences, in order.
    pub pairs: Vec<ScaledPreference>,
}

/// The on-disk shape, used for writing.
#[derive(Serialize)]
struct ContextFileRef<'a> {
    version: u32,
    pairs: &'a [ScaledPreference],
}

impl PreferenceContext {
    /// A context holding `pairs`, validated (without an image size).
    pub fn new(pairs: Vec<ScaledPreference>) -> Result<Self> {
        let context = Self { pairs };
        context.validate(None)?;
        Ok(context)
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// Whether the context has no pairs (never true for a validated context).
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// The pairs, in order.
    pub fn iter(&self) -> std::slice::Iter<'_, ScaledPreference> {
        self.pairs.iter()
    }

    /// Checks the whole context: 1 to [`MAX_CONTEXT_PAIRS`] pairs, each with a finite strength in
    /// [0, 1], two non-empty, different patches, and, when `image_size` (`(width, height)` in
    /// pixels) is given, rectangles inside the image. The first problem found is returned.
    pub fn validate(&self, image_size: Option<(u32, u32)>) -> Result<()> {
        if self.pairs.is_empty() {
            return Err(Error::EmptyContext);
        }
        if self.pairs.len() > MAX_CONTEXT_PAIRS {
            return Err(Error::TooLong {
                len: self.pairs.len(),
                max: MAX_CONTEXT_PAIRS,
            });
        }
        for (index, pair) in self.pairs.iter().enumerate() {
            pair.validate(index, image_size)?;
        }
        Ok(())
    }

    /// Parses and validates a version 1 JSON context. `image_size` (`(width, height)` in
    /// pixels), when known, bounds the rectangle patches.
    pub fn from_json_str(json: &str, image_size: Option<(u32, u32)>) -> Result<Self> {
        let value: Value = serde_json::from_str(json).map_err(|source| Error::Json { source })?;
        Self::from_json_value(value, image_size)
    }

    /// Validates a context given as an already parsed JSON value (see [`Self::from_json_str`]).
    pub fn from_json_value(value: Value, image_size: Option<(u32, u32)>) -> Result<Self> {
        let Value::Object(mut object) = value else {
            return Err(Error::NotAnObject {
                found: kind_of(&value),
            });
        };
        let version = object
            .remove("version")
            .ok_or(Error::MissingField { field: "version" })?;
        if version.as_u64() != Some(u64::from(CONTEXT_FORMAT_VERSION)) {
            return Err(Error::UnsupportedVersion {
                found: version.to_string(),
                supported: CONTEXT_FORMAT_VERSION,
            });
        }
        let pairs = object
            .remove("pairs")
            .ok_or(Error::MissingField { field: "pairs" })?;
        if let Some(field) = object.keys().next() {
            return Err(Error::UnknownField {
                field: field.clone(),
            });
        }
        let Value::Array(raw_pairs) = pairs else {
            return Err(Error::PairsNotArray {
                found: kind_of(&pairs),
            });
        };
        if raw_pairs.is_empty() {
            return Err(Error::EmptyContext);
        }
        if raw_pairs.len() > MAX_CONTEXT_PAIRS {
            return Err(Error::TooLong {
                len: raw_pairs.len(),
                max: MAX_CONTEXT_PAIRS,
            });
        }
        let pairs = raw_pairs
            .into_iter()
            .enumerate()
            .map(|(index, raw)| {
                serde_json::from_value::<ScaledPreference>(raw)
                    .map_err(|source| Error::PairShape { index, source })
            })
            .collect::<Result<Vec<_>>>()?;
        let context = Self { pairs };
        context.validate(image_size)?;
        Ok(context)
    }

    /// The context as pretty-printed version 1 JSON (ending in a newline).
    /// Validates first, so that what is written can always be read back.
    pub fn to_json_string(&self) -> Result<String> {
        self.validate(None)?;
        let file = ContextFileRef {
            version: CONTEXT_FORMAT_VERSION,
            pairs: &self.pairs,
        };
        let mut text =
            serde_json::to_string_pretty(&file).map_err(|source| Error::Json { source })?;
        text.push('\n');
        Ok(text)
    }

    /// Reads and validates a context file (see [`Self::from_json_str`]).
    pub fn load(path: impl AsRef<Path>, image_size: Option<(u32, u32)>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            action: "cannot read preference context",
            path: path.to_owned(),
            source,
        })?;
        Self::from_json_str(&text, image_size)
    }

    /// Writes the context as JSON atomically: to a temporary file in the same directory, then
    /// renamed over `path`, so a reader never sees a half-written file.
    pub fn save_atomic(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let text = self.to_json_string()?;
        Ok(spacer_io::write_atomic(path, text.as_bytes())?)
    }
}

impl<'a> IntoIterator for &'a PreferenceContext {
    type Item = &'a ScaledPreference;
    type IntoIter = std::slice::Iter<'a, ScaledPreference>;

    fn into_iter(self) -> Self::IntoIter {
        self.pairs.iter()
    }
}

/// The JSON kind of a value, for error messages.
fn kind_of(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> PreferenceContext {
        PreferenceContext {
            pairs: vec![
                ScaledPreference::new(Patch::rect(0, 0, 4, 4), Patch::rect(4, 0, 4, 4), 0.5)
                    .with_terrains(0, 1),
                ScaledPreference::new(Patch::rect(0, 0, 4, 4), Patch::file("snow.png"), 1.0),
            ],
        }
    }

    #[test]
    fn json_round_trip() -> Result<()> {
        let context = example();
        let text = context.to_json_string()?;
        assert!(text.contains("\"version\": 1"));
        assert!(text.contains("\"kind\": \"rect\""));
        let back = PreferenceContext::from_json_str(&text, Some((8, 4)))?;
        assert_eq!(back, context);
        Ok(())
    }

    #[test]
    fn unknown_patch_field_is_named() {
        let text = r#"{"version": 1, "pairs": [{"preferred": {"kind": "rect", "x": 0, "y": 0, "width": 1, "height": 1, "depth": 3},
            "other": {"kind": "file", "path": "a.png"}, "strength": 0.5}]}"#;
        let error = PreferenceContext::from_json_str(text, None)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            error.contains("pair 0") && error.contains("depth"),
            "{error}"
        );
    }
}
