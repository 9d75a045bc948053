//! The classes of an evaluation set (`legend.tsv`) and the label value without a class.

use std::path::Path;

use crate::error::{Error, Result};

/// The label value that marks pixels without a class.
pub(crate) const IGNORE_LABEL: u8 = 255;

/// One class of a set's legend.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ClassInfo {
    /// The class id as stored in the label images.
    pub id: u8,
    /// The class name (`road`, `low_vegetation`, ...).
    pub name: String,
    /// The display colour of the legend.
    pub color: [u8; 3],
}

/// The classes of one evaluation set.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub(crate) struct Legend {
    /// Classes in the order of the file.
    pub classes: Vec<ClassInfo>,
}

impl Legend {
    /// Parses a `legend.tsv` (header `id name r g b`, tab separated).
    pub(crate) fn parse(text: &str, path: &Path) -> Result<Self> {
        let bad = |reason: String| Error::BadDataset {
            path: path.to_path_buf(),
            reason,
        };
        let mut classes = Vec::new();
        for (line_idx, line) in text.lines().enumerate() {
            let line = line.trim_end_matches('\r');
            if line.trim().is_empty() || (line_idx == 0 && line.starts_with("id")) {
                continue;
            }
            let fields: Vec<&str> = line.split('\t').collect();
            if fields.len() < 5 {
                return Err(bad(format!(
                    "line {}: expected 5 tab-separated fields (id name r g b), found {}",
                    line_idx + 1,
                    fields.len()
                )));
            }
            let num = |s: &str, what: &str| -> Result<u8> {
                s.trim().parse::<u8>().map_err(|_| {
                    bad(format!(
                        "line {}: {what} `{s}` is not an integer in 0..=255",
                        line_idx + 1
                    ))
                })
            };
            let id = num(fields[0], "id")?;
            if id == IGNORE_LABEL {
                return Err(bad(format!(
                    "line {}: id 255 is reserved for ignored pixels",
                    line_idx + 1
                )));
            }
            if classes.iter().any(|c: &ClassInfo| c.id == id) {
                return Err(bad(format!("line {}: duplicate id {id}", line_idx + 1)));
            }
            classes.push(ClassInfo {
                id,
                name: fields[1].trim().to_string(),
                color: [
                    num(fields[2], "r")?,
                    num(fields[3], "g")?,
                    num(fields[4], "b")?,
                ],
            });
        }
        if classes.is_empty() {
            return Err(bad("the legend lists no class".into()));
        }
        Ok(Legend { classes })
    }

    /// The class with this id.
    pub(crate) fn by_id(&self, id: u8) -> Option<&ClassInfo> {
        self.classes.iter().find(|c| c.id == id)
    }

    /// The class with this name.
    pub(crate) fn by_name(&self, name: &str) -> Option<&ClassInfo> {
        self.classes.iter().find(|c| c.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_parses_and_rejects() {
        let ok = "id\tname\tr\tg\tb\n0\troad\t1\t2\t3\n4\twater\t0\t0\t255\n";
        let l = Legend::parse(ok, Path::new("x")).expect("valid legend");
        assert_eq!(l.classes.len(), 2);
        assert_eq!(l.by_name("water").map(|c| c.id), Some(4));
        assert!(Legend::parse("id\tname\n0\troad\n", Path::new("x")).is_err());
        assert!(Legend::parse("0\ta\t1\t2\t3\n0\tb\t1\t2\t3\n", Path::new("x")).is_err());
        assert!(Legend::parse("255\ta\t1\t2\t3\n", Path::new("x")).is_err());
        assert!(Legend::parse("id\tname\tr\tg\tb\n", Path::new("x")).is_err());
    }
}
