//! `cargo xtask eval`: the paper's experiments (Q1 costmap accuracy, Q2 planned paths, Q3
//! ablations, runtimes) on every labelled set of a folder; the full run writes `docs/results/`.

use std::path::PathBuf;

use anyhow::Context;
use spacer_eval::{
    default_out_dir, q1_summary_lines, resolve_eval_dir, run_eval, EvalConfig, MethodId, Question,
};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// A handful of images at 128 px: a smoke test in under two minutes (written under
    /// `target/eval-quick` unless `--out` is given).
    #[arg(long)]
    quick: bool,
    /// Directory of the evaluation sets: every subfolder with `images/`, `labels/`,
    /// `legend.tsv` (and its `preferences.json`, docs/EVAL.md) is evaluated (default:
    /// `SPACER_EVAL_DIR`, then `../shared/eval`).
    #[arg(long)]
    eval_dir: Option<PathBuf>,
    /// Questions to answer, comma separated: q1, q2, q3, runtimes (default: all).
    #[arg(long, value_name = "LIST")]
    questions: Option<String>,
    /// Methods to run, comma separated short names: oracle, spacer, spacer-ref, ordering-only,
    /// nearest-patch, nearest-colour, seg-weighted, seg-argmax (default: every available one).
    #[arg(long, value_name = "LIST")]
    methods: Option<String>,
    /// Random orderings per image in Q1 (0: none).
    #[arg(long, default_value_t = 2)]
    random_orderings: usize,
    /// Context-anchored checkpoint directory, SPACER as shipped (default:
    /// `data/checkpoints/spacer-anchored`).
    #[arg(long)]
    anchor: Option<PathBuf>,
    /// The paper network's checkpoint directory (default: `data/checkpoints/spacer-default`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Directory whose checkpoints feed the loss/head ablations (default: `data/checkpoints`).
    #[arg(long)]
    checkpoints_root: Option<PathBuf>,
    /// Frozen autoencoder weights directory (default: `SPACER_VAE_DIR`, cache, download).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// Synthetic training set of the segmentation baseline (default: `data/runs/synth-train`).
    #[arg(long)]
    synth_data: Option<PathBuf>,
    /// Seed of every random choice (clicks, start/goal pairs, baseline training).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (default: `docs/results` for the full run of every question and method
    /// on the default sets, `target/eval-quick` with `--quick`, else `target/eval-partial`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Working resolution: longest image side in pixels (default 192, quick 128).
    #[arg(long)]
    max_side: Option<u32>,
    /// Settings of the "SPACER + context refinement" method.
    #[command(flatten)]
    refine: spacer_cli::RefineFlags,
    #[command(flatten)]
    precision: spacer_cli::PrecisionFlag,
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    let precision = args.precision.apply();
    tracing::info!(?precision, "frozen layers' precision");
    let root = crate::project_root();
    let eval_dir = resolve_eval_dir(args.eval_dir.as_deref(), &root);
    if !eval_dir.is_dir() {
        anyhow::bail!(
            "the evaluation folder {} is not a folder: pass --eval-dir DIR or set SPACER_EVAL_DIR \
             to a folder of labelled sets (each with images/, labels/, legend.tsv and \
             preferences.json; docs/EVAL.md)",
            eval_dir.display()
        );
    }
    let mut cfg = if args.quick {
        EvalConfig::quick(&root, eval_dir, args.seed)
    } else {
        EvalConfig::full(&root, eval_dir, args.seed)
    };
    let abs = |p: PathBuf| if p.is_absolute() { p } else { root.join(p) };
    // The report names the flags that reproduce the run, as typed (no machine-specific paths).
    let mut flag = |name: &str, value: String| {
        cfg.extra_flags.push(name.to_string());
        cfg.extra_flags.push(value);
    };
    if let Some(c) = &args.checkpoint {
        flag("--checkpoint", c.display().to_string());
    }
    if let Some(c) = &args.anchor {
        flag("--anchor", c.display().to_string());
    }
    if let Some(c) = &args.checkpoints_root {
        flag("--checkpoints-root", c.display().to_string());
    }
    if let Some(d) = &args.synth_data {
        flag("--synth-data", d.display().to_string());
    }
    if let Some(s) = args.max_side {
        flag("--max-side", s.to_string());
    }
    if let Some(q) = &args.questions {
        flag("--questions", q.clone());
    }
    if let Some(m) = &args.methods {
        flag("--methods", m.clone());
    }
    if args.random_orderings != 2 {
        flag("--random-orderings", args.random_orderings.to_string());
    }
    cfg.extra_flags.extend(args.refine.flags());
    cfg.refine = args.refine.settings();
    if let Some(c) = args.anchor {
        cfg.anchor = Some(abs(c));
    }
    if let Some(c) = args.checkpoint {
        cfg.checkpoint = Some(abs(c));
    }
    if let Some(c) = args.checkpoints_root {
        cfg.checkpoints_root = Some(abs(c));
    }
    if let Some(d) = args.synth_data {
        cfg.synth_data = abs(d);
    }
    if let Some(s) = args.max_side {
        cfg.max_side = s;
    }
    if let Some(q) = &args.questions {
        cfg.questions = Question::parse_list(q).context("--questions")?;
    }
    if let Some(m) = &args.methods {
        cfg.methods = Some(MethodId::parse_list(m).context("--methods")?);
    }
    cfg.random_orderings = args.random_orderings;
    cfg.vae = args.vae;
    cfg.out_dir = match args.out {
        Some(out) => abs(out),
        None => default_out_dir(&root, &cfg),
    };
    let outcome = run_eval(&cfg).context("evaluation failed")?;
    for f in &outcome.files {
        println!("wrote {}", f.display());
    }
    for (m, why) in &outcome.results.missing {
        println!("missing: {}: {why}", m.label());
    }
    if cfg.questions.contains(&Question::Q1) {
        println!("Q1 mean total MAE per set (x: ratio to nearest patch):");
        for line in q1_summary_lines(&outcome.results) {
            println!("{line}");
        }
    }
    println!(
        "done in {:.0} s; tables in {}",
        outcome.runtimes.total_s,
        cfg.out_dir.join("RESULTS.md").display()
    );
    Ok(())
}
