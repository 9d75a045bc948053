//! The parts of the evaluation that can be asked for on their own (`--questions q1,q2`).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A part of the evaluation that can be asked for on its own (`--questions q1,q2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Question {
    /// Costmap accuracy (fixed and random orderings).
    Q1,
    /// Planned paths in the environments, and the figures.
    Q2,
    /// The ablations: context length and the loss/head checkpoints.
    Q3,
    /// The timings (`runtimes.json` and the report's last table).
    Runtimes,
}

impl Question {
    /// Every question, in run order.
    pub(crate) const ALL: [Question; 4] =
        [Question::Q1, Question::Q2, Question::Q3, Question::Runtimes];

    /// The name on the command line (`q1`, ..., `runtimes`).
    pub(crate) fn name(self) -> &'static str {
        match self {
            Question::Q1 => "q1",
            Question::Q2 => "q2",
            Question::Q3 => "q3",
            Question::Runtimes => "runtimes",
        }
    }

    /// Parses a comma-separated list of names (`q1,runtimes`) into questions in run order,
    /// without repeats.
    pub fn parse_list(list: &str) -> Result<Vec<Question>> {
        let mut wanted = Vec::new();
        for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            let Some(q) = Question::ALL.into_iter().find(|q| q.name() == name) else {
                return Err(Error::Config(format!(
                    "unknown question `{name}`: use a comma-separated list of q1, q2, q3, runtimes"
                )));
            };
            wanted.push(q);
        }
        if wanted.is_empty() {
            return Err(Error::Config("no question given".into()));
        }
        Ok(Question::ALL
            .into_iter()
            .filter(|q| wanted.contains(q))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn questions_parse_in_run_order() {
        assert_eq!(
            Question::parse_list("runtimes,q1").expect("list"),
            vec![Question::Q1, Question::Runtimes]
        );
        let e = Question::parse_list("q1,q4").expect_err("unknown");
        assert!(e.to_string().contains("`q4`"));
        assert!(Question::parse_list("").is_err());
    }
}
