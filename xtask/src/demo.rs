//! `cargo xtask demo`: the README's main job. Runs the operator tool's library on the shipped
//! example (`data/examples/demo/`): costmap, planned path, overlay and path JSON, written under
//! `data/runs/demo/` (or `--out`).

use std::path::PathBuf;

use anyhow::Context;
use spacer_cli::{build_engine, run_demo, EngineOptions, LatticePlanner, MethodChoice};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Output folder (default: data/runs/demo under the workspace).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The example manifest (default: data/examples/demo/example.json).
    #[arg(long)]
    example: Option<PathBuf>,
    /// Costmap method (default: spacer, the context-anchored costmap).
    #[arg(long, value_enum)]
    method: Option<MethodChoice>,
    /// Checkpoint folder of the paper's network, for --method spacer-paper (default:
    /// data/checkpoints/spacer-default).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Checkpoint folder of the context-anchored costmap (default:
    /// data/checkpoints/spacer-anchored).
    #[arg(long)]
    anchor: Option<PathBuf>,
    /// Folder with the frozen autoencoder weights (default: $SPACER_VAE_DIR, the repository's data/models/taef2, the cache, a download).
    #[arg(long)]
    vae_dir: Option<PathBuf>,
    #[command(flatten)]
    refine: spacer_cli::RefineFlags,
    #[command(flatten)]
    precision: spacer_cli::PrecisionFlag,
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    args.precision.apply();
    let root = crate::project_root();
    let out = args.out.unwrap_or_else(|| root.join("data/runs/demo"));
    let example = args
        .example
        .unwrap_or_else(|| root.join("data/examples/demo/example.json"));
    let checkpoint = args.checkpoint.or_else(|| {
        let dir = root.join("data/checkpoints/spacer-default");
        dir.is_dir().then_some(dir)
    });
    let anchor = args.anchor.or_else(|| {
        let dir = root.join("data/checkpoints/spacer-anchored");
        dir.is_dir().then_some(dir)
    });
    let (engine, notices) = build_engine(&EngineOptions {
        method: args.method,
        checkpoint,
        anchor,
        vae_dir: args.vae_dir,
        planner: LatticePlanner::default(),
        refine: args.refine.config(),
    })?;
    for n in notices {
        eprintln!("demo: {n}");
    }
    let outputs = run_demo(&engine, &example, &out)
        .with_context(|| format!("running the demo on {}", example.display()))?;
    println!(
        "demo: costmap by {}, path of {:.1} m",
        outputs.method, outputs.length_m
    );
    println!("  costmap (colour): {}", outputs.costmap_png.display());
    println!("  costmap (16-bit): {}", outputs.costmap_png16.display());
    println!("  overlay + path:   {}", outputs.overlay_png.display());
    println!("  path JSON:        {}", outputs.path_json.display());
    Ok(())
}
