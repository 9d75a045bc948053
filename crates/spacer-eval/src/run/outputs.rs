//! The run's files: `results.json`, `runtimes.json` and `RESULTS.md`.

use std::path::PathBuf;

use super::config::EvalConfig;
use crate::error::{Error, Result};
use crate::question::Question;
use crate::records::{EvalResults, Runtimes};
use crate::report;
use crate::segmentation::write_atomic;

/// Writes `results.json`, `runtimes.json` (when asked for) and `RESULTS.md`; returns every file
/// of the run, the figures first.
pub(super) fn write_outputs(
    cfg: &EvalConfig,
    results: &EvalResults,
    runtimes: &Runtimes,
    figure_files: Vec<PathBuf>,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(&cfg.out_dir).map_err(|e| Error::io(&cfg.out_dir, e))?;
    let mut files = figure_files;
    let json = |v: &dyn erased::Json, name: &str| -> Result<PathBuf> {
        let path = cfg.out_dir.join(name);
        let text = v.to_json().map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        write_atomic(&path, text.as_bytes())?;
        Ok(path)
    };
    files.push(json(results, "results.json")?);
    let timed = cfg
        .questions
        .contains(&Question::Runtimes)
        .then_some(runtimes);
    if timed.is_some() {
        files.push(json(runtimes, "runtimes.json")?);
    }
    let md = report::render_markdown(results, timed, &cfg_summary(cfg));
    let md_path = cfg.out_dir.join("RESULTS.md");
    write_atomic(&md_path, md.as_bytes())?;
    files.push(md_path);
    Ok(files)
}

mod erased {
    /// Pretty JSON of either record type.
    pub(super) trait Json {
        fn to_json(&self) -> serde_json::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn to_json(&self) -> serde_json::Result<String> {
            serde_json::to_string_pretty(self).map(|mut s| {
                s.push('\n');
                s
            })
        }
    }
}

/// A line describing the run's settings for the report.
fn cfg_summary(cfg: &EvalConfig) -> report::RunSettings {
    report::RunSettings {
        command: {
            let mut c = if cfg.quick {
                format!("cargo xtask eval --quick --seed {}", cfg.seed)
            } else {
                format!("cargo xtask eval --seed {}", cfg.seed)
            };
            for f in &cfg.extra_flags {
                c.push(' ');
                c.push_str(f);
            }
            c
        },
        max_side: cfg.max_side,
        plan_max_side: cfg.plan.max_side,
        n_headings: cfg.plan.n_headings,
        cost_per_cell: cfg.plan.cost_per_cell,
        pairs_per_image: cfg.plan.pairs_per_image,
        q2_strengths: cfg.q2_strengths.clone(),
        patch_px: cfg.click.patch_px,
    }
}
