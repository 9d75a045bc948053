//! A set's `preferences.json`: which classes are ignored or cropped, the fixed orderings of Q1
//! and Q2, and the planning environments of Q2 (format in `docs/EVAL.md`).

use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};

use crate::error::{Error, Result};
use crate::legend::Legend;
use crate::settings::{Ordering, RANDOM_SETTING};

/// The file name of a set's preference settings, beside its `legend.tsv`.
pub(crate) const PREFERENCES_FILE: &str = "preferences.json";

/// The version of the `preferences.json` layout this crate reads.
pub(crate) const PREFERENCES_VERSION: u32 = 1;

/// A Q2 planning environment: the images of a set whose stem starts with `prefix`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Environment {
    /// The environment's name in the tables (`E1`).
    pub name: String,
    /// The stem prefix of its images (`Tile1`); `""` takes every image of the set.
    pub prefix: String,
}

impl Environment {
    /// Whether an image belongs to the environment.
    pub(crate) fn contains(&self, stem: &str) -> bool {
        stem.starts_with(&self.prefix)
    }
}

/// The fixed orderings, in the order of the file: `(name, classes from cheapest to dearest)`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub(crate) struct Orderings(pub Vec<(String, Vec<String>)>);

impl<'de> Deserialize<'de> for Orderings {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        struct InFileOrder;
        impl<'de> Visitor<'de> for InFileOrder {
            type Value = Orderings;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an object from ordering names to lists of class names")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Orderings, A::Error> {
                let mut out: Vec<(String, Vec<String>)> = Vec::new();
                while let Some((name, classes)) = map.next_entry::<String, Vec<String>>()? {
                    if out.iter().any(|(n, _)| *n == name) {
                        return Err(serde::de::Error::custom(format!(
                            "ordering `{name}` is given twice"
                        )));
                    }
                    out.push((name, classes));
                }
                Ok(Orderings(out))
            }
        }
        deserializer.deserialize_map(InFileOrder)
    }
}

/// The preference settings of one evaluation set, read from its `preferences.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SetPreferences {
    /// [`PREFERENCES_VERSION`].
    pub version: u32,
    /// Class names whose pixels are ignored (not terrain: `unlabeled`, `sky`).
    #[serde(default)]
    pub ignore: Vec<String>,
    /// A class whose rows are cropped from the top of each image where it is the majority (the
    /// sky of a camera frame); its remaining pixels are ignored. `null`: nothing is cropped.
    #[serde(default)]
    pub crop_top_class: Option<String>,
    /// The fixed orderings (`P1`, `P2`, `P3`), cheapest class first. Q2 and the context-length
    /// ablation use the first.
    pub orderings: Orderings,
    /// The Q2 planning environments; empty: the set takes part in Q1 and Q3 only.
    #[serde(default)]
    pub environments: Vec<Environment>,
}

impl SetPreferences {
    /// Reads and validates `set_dir/preferences.json` against the set's legend.
    pub(crate) fn read(set_dir: &Path, legend: &Legend) -> Result<Self> {
        let path = set_dir.join(PREFERENCES_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::MissingPreferences { path })
            }
            Err(e) => return Err(Error::io(&path, e)),
        };
        Self::parse(&text, &path, legend)
    }

    /// Parses and validates the text of a `preferences.json` (`path` names it in errors).
    pub(crate) fn parse(text: &str, path: &Path, legend: &Legend) -> Result<Self> {
        // The version first, so that a file of another version says so rather than failing on
        // a field it does not know.
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|source| Error::Json {
                path: path.to_path_buf(),
                source,
            })?;
        let bad = |field: &str, reason: String| Error::Preferences {
            path: path.to_path_buf(),
            field: field.to_string(),
            reason,
        };
        match value.get("version") {
            None => {
                return Err(bad(
                    "version",
                    format!("missing: write \"version\": {PREFERENCES_VERSION}"),
                ))
            }
            Some(v) if v.as_u64() != Some(u64::from(PREFERENCES_VERSION)) => {
                return Err(bad(
                    "version",
                    format!(
                        "{v} is not supported: this evaluation reads version {PREFERENCES_VERSION}"
                    ),
                ))
            }
            Some(_) => {}
        }
        // From the text, not the value: the value's maps lose the file's order of orderings.
        let prefs: SetPreferences = serde_json::from_str(text).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })?;
        prefs.validate(path, legend)?;
        Ok(prefs)
    }

    /// Checks every class name against the legend and the shape of every field.
    pub(crate) fn validate(&self, path: &Path, legend: &Legend) -> Result<()> {
        let bad = |field: String, reason: String| Error::Preferences {
            path: path.to_path_buf(),
            field,
            reason,
        };
        let known = || {
            legend
                .classes
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let unknown = |name: &str| {
            format!(
                "class `{name}` is not in legend.tsv (its classes: {})",
                known()
            )
        };
        for name in &self.ignore {
            if legend.by_name(name).is_none() {
                return Err(bad("ignore".into(), unknown(name)));
            }
        }
        if let Some(name) = &self.crop_top_class {
            if legend.by_name(name).is_none() {
                return Err(bad("crop_top_class".into(), unknown(name)));
            }
        }
        if self.orderings.0.is_empty() {
            return Err(bad(
                "orderings".into(),
                "no ordering: give at least one, e.g. \"P1\": [\"road\", \"grass\"]".into(),
            ));
        }
        for (name, classes) in &self.orderings.0 {
            let field = format!("orderings.{name}");
            if name.is_empty() || name == RANDOM_SETTING {
                return Err(bad(
                    field,
                    format!("`{name}` cannot name an ordering (`{RANDOM_SETTING}` labels the random orderings)"),
                ));
            }
            if classes.len() < 2 {
                return Err(bad(
                    field,
                    format!(
                        "an ordering needs at least 2 classes, found {}",
                        classes.len()
                    ),
                ));
            }
            for (i, class) in classes.iter().enumerate() {
                if legend.by_name(class).is_none() {
                    return Err(bad(field, unknown(class)));
                }
                if classes[..i].contains(class) {
                    return Err(bad(field, format!("class `{class}` is listed twice")));
                }
                if self.ignore.contains(class) || self.crop_top_class.as_ref() == Some(class) {
                    return Err(bad(
                        field,
                        format!("class `{class}` is ignored (`ignore` or `crop_top_class`) and cannot be ordered"),
                    ));
                }
            }
        }
        for (i, env) in self.environments.iter().enumerate() {
            let field = format!("environments[{i}]");
            if env.name.trim().is_empty() {
                return Err(bad(field, "the environment has no name".into()));
            }
            if self.environments[..i].iter().any(|e| e.name == env.name) {
                return Err(bad(
                    field,
                    format!("environment `{}` is given twice", env.name),
                ));
            }
        }
        Ok(())
    }

    /// The fixed orderings as [`Ordering`]s, in the order of the file.
    pub(crate) fn ordering_list(&self) -> Vec<Ordering> {
        self.orderings
            .0
            .iter()
            .map(|(name, classes)| Ordering {
                name: name.clone(),
                classes: classes.clone(),
            })
            .collect()
    }

    /// The first ordering: the one of Q2, the context-length ablation and the sweep figure.
    pub(crate) fn primary_ordering(&self) -> Ordering {
        self.ordering_list()
            .into_iter()
            .next()
            .unwrap_or_else(|| Ordering {
                name: String::new(),
                classes: Vec::new(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn legend() -> Legend {
        Legend::parse(
            "id\tname\tr\tg\tb\n0\troad\t0\t0\t0\n1\tgrass\t0\t0\t0\n2\twater\t0\t0\t0\n\
             3\tsky\t0\t0\t0\n",
            Path::new("legend.tsv"),
        )
        .expect("legend")
    }

    fn parse(text: &str) -> Result<SetPreferences> {
        SetPreferences::parse(text, Path::new("set/preferences.json"), &legend())
    }

    const GOOD: &str = r#"{"version": 1, "ignore": ["sky"], "crop_top_class": "sky",
        "orderings": {"P2": ["grass", "road", "water"], "P1": ["road", "grass", "water"]},
        "environments": [{"name": "E1", "prefix": "Tile1"}, {"name": "E2", "prefix": ""}]}"#;

    #[test]
    fn a_valid_file_parses_in_file_order() {
        let p = parse(GOOD).expect("valid");
        assert_eq!(p.ignore, vec!["sky"]);
        assert_eq!(p.crop_top_class.as_deref(), Some("sky"));
        let names: Vec<String> = p.ordering_list().into_iter().map(|o| o.name).collect();
        assert_eq!(names, vec!["P2", "P1"], "the file's order, not sorted");
        assert_eq!(p.primary_ordering().classes, vec!["grass", "road", "water"]);
        assert!(p.environments[0].contains("Tile1_image_part_001"));
        assert!(!p.environments[0].contains("Tile2_image_part_001"));
        assert!(p.environments[1].contains("anything"));
        // Optional fields default to nothing.
        let min =
            parse(r#"{"version": 1, "orderings": {"P1": ["road", "water"]}}"#).expect("minimal");
        assert!(min.ignore.is_empty() && min.crop_top_class.is_none());
        assert!(min.environments.is_empty());
    }

    /// The error's text, which must name the file and the field.
    fn error_of(text: &str) -> String {
        let e = parse(text).expect_err("invalid");
        let msg = e.to_string();
        assert!(msg.contains("set/preferences.json"), "no file in: {msg}");
        msg
    }

    #[test]
    fn bad_files_give_errors_naming_file_and_field() {
        let msg = error_of(r#"{"version": 2, "orderings": {"P1": ["road", "water"]}}"#);
        assert!(msg.contains("`version`") && msg.contains('2'), "{msg}");
        let msg = error_of(r#"{"orderings": {"P1": ["road", "water"]}}"#);
        assert!(
            msg.contains("`version`") && msg.contains("missing"),
            "{msg}"
        );
        let msg = error_of(r#"{"version": 1, "orderings": {"P1": ["road", "lava"]}}"#);
        assert!(
            msg.contains("`orderings.P1`") && msg.contains("`lava`"),
            "{msg}"
        );
        assert!(
            msg.contains("road, grass, water, sky"),
            "lists the legend: {msg}"
        );
        let msg = error_of(r#"{"version": 1, "orderings": {"P1": ["road"]}}"#);
        assert!(
            msg.contains("`orderings.P1`") && msg.contains("at least 2"),
            "{msg}"
        );
        let msg = error_of(r#"{"version": 1, "orderings": {}}"#);
        assert!(msg.contains("`orderings`"), "{msg}");
        let msg = error_of(
            r#"{"version": 1, "ignore": ["fog"], "orderings": {"P1": ["road", "water"]}}"#,
        );
        assert!(msg.contains("`ignore`") && msg.contains("`fog`"), "{msg}");
        let msg = error_of(
            r#"{"version": 1, "crop_top_class": "fog", "orderings": {"P1": ["road", "water"]}}"#,
        );
        assert!(msg.contains("`crop_top_class`"), "{msg}");
        let msg =
            error_of(r#"{"version": 1, "ignore": ["sky"], "orderings": {"P1": ["road", "sky"]}}"#);
        assert!(
            msg.contains("`orderings.P1`") && msg.contains("ignored"),
            "{msg}"
        );
        let msg = error_of(r#"{"version": 1, "orderings": {"P1": ["road", "road"]}}"#);
        assert!(msg.contains("twice"), "{msg}");
        let msg = error_of(r#"{"version": 1, "orderings": {"R": ["road", "water"]}}"#);
        assert!(msg.contains("`orderings.R`"), "{msg}");
        let msg = error_of(
            r#"{"version": 1, "orderings": {"P1": ["road", "water"]},
                "environments": [{"name": "E1", "prefix": "a"}, {"name": "E1", "prefix": "b"}]}"#,
        );
        assert!(msg.contains("`environments[1]`"), "{msg}");
        // Unknown fields and a duplicated ordering are caught by the reader.
        error_of(r#"{"version": 1, "orderings": {"P1": ["road", "water"]}, "orderng": 1}"#);
        error_of(
            r#"{"version": 1, "orderings": {"P1": ["road", "water"], "P1": ["water", "road"]}}"#,
        );
        error_of("not json");
    }

    #[test]
    fn a_missing_file_says_what_to_write() {
        let dir = tempfile::tempdir().expect("temp dir");
        let e = SetPreferences::read(dir.path(), &legend()).expect_err("no file");
        let msg = e.to_string();
        assert!(
            msg.contains("preferences.json") && msg.contains("docs/EVAL.md"),
            "{msg}"
        );
        assert!(msg.contains("\"orderings\""), "{msg}");
    }
}
