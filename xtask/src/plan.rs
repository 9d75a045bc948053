//! `cargo xtask plan`: plans one path over a costmap file and writes `path.json` (cells, cost,
//! length, search statistics) and optionally an overlay PNG.

use std::path::PathBuf;

use anyhow::Context;
use spacer_plan::{CostGrid, LatticeMode, PlanOutcome, Planner, PlannerConfig};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Costmap: a `.json` header, a float32 `.npy` (+inf = impassable) or a 16-bit grey `.png`.
    #[arg(long)]
    costmap: PathBuf,
    /// Start cell as `X,Y` (column, row, from 0).
    #[arg(long, value_parser = parse_xy)]
    start: (usize, usize),
    /// Goal cell as `X,Y` (column, row, from 0).
    #[arg(long, value_parser = parse_xy)]
    goal: (usize, usize),
    /// Number of lattice headings (40 in the paper; 8 = 8-connected grid, 16).
    #[arg(long, default_value_t = 40)]
    headings: usize,
    /// Step length in cells (default: the smallest giving distinct moves: 1, 2, 5 for 8, 16, 40).
    #[arg(long)]
    step: Option<u32>,
    /// Override the costmap's cell size in metres.
    #[arg(long)]
    cell_size_m: Option<f64>,
    /// Extra cost per metre of path.
    #[arg(long, default_value_t = 0.0)]
    cost_per_m: f64,
    /// SE(2) mode: maximum heading change per step, in heading steps of 2*pi/N.
    #[arg(long)]
    max_turn: Option<u32>,
    /// SE(2) mode: the start heading index (free when absent).
    #[arg(long, requires = "max_turn")]
    start_heading: Option<u32>,
    /// Where to write the path JSON.
    #[arg(long)]
    out: PathBuf,
    /// Where to write an overlay PNG of the path.
    #[arg(long)]
    render: Option<PathBuf>,
    /// Image to draw the overlay on (default: the costmap in grey).
    #[arg(long, requires = "render")]
    image: Option<PathBuf>,
}

fn parse_xy(s: &str) -> Result<(usize, usize), String> {
    let (x, y) = s
        .split_once(',')
        .ok_or_else(|| format!("{s:?} is not X,Y (for example 10,20)"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("{v:?} in {s:?} is not a cell index >= 0"))
    };
    Ok((parse(x)?, parse(y)?))
}

pub(crate) fn run(args: Args) -> anyhow::Result<()> {
    let mut grid = CostGrid::load(&args.costmap)
        .with_context(|| format!("loading costmap {}", args.costmap.display()))?;
    if let Some(cell) = args.cell_size_m {
        grid = grid.with_cell_size_m(cell)?;
    }
    let mode = match args.max_turn {
        None => LatticeMode::Position,
        Some(max_heading_change) => LatticeMode::Se2 {
            max_heading_change,
            start_heading: args.start_heading,
        },
    };
    let cfg = PlannerConfig {
        n_headings: args.headings,
        step_cells: args.step,
        cost_per_m: args.cost_per_m,
        mode,
        ..PlannerConfig::default()
    };
    let mut planner = Planner::new(&cfg).context("planner configuration")?;
    let outcome = planner.plan(&grid, args.start, args.goal)?;
    let stats = outcome.stats();
    let common = serde_json::json!({
        "version": 1,
        "costmap": args.costmap,
        "width": grid.width(),
        "height": grid.height(),
        "cell_size_m": grid.cell_size_m(),
        "start": [args.start.0, args.start.1],
        "goal": [args.goal.0, args.goal.1],
        "n_headings": planner.lattice().n_headings(),
        "step_cells": planner.lattice().step_cells(),
        "cost_per_m": cfg.cost_per_m,
        "max_turn": args.max_turn,
        "stats": {
            "expanded": stats.expanded,
            "pushed": stats.pushed,
            "elapsed_s": stats.elapsed_s,
        },
    });
    let mut doc = common;
    match &outcome {
        PlanOutcome::Found(p) => {
            doc["found"] = true.into();
            doc["cost"] = p.cost.into();
            doc["length_m"] = p.length_m.into();
            doc["cells"] = p.cells.iter().map(|&(x, y)| vec![x, y]).collect();
            if !p.headings.is_empty() {
                doc["headings"] = p.headings.clone().into();
            }
        }
        PlanOutcome::Unreachable(_) => {
            doc["found"] = false.into();
        }
    }
    spacer_io::write_atomic(&args.out, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    let PlanOutcome::Found(p) = outcome else {
        anyhow::bail!(
            "no path from {:?} to {:?} (expanded {} states); {} records the search",
            args.start,
            args.goal,
            stats.expanded,
            args.out.display()
        );
    };
    tracing::info!(
        cost = p.cost,
        length_m = p.length_m,
        expanded = stats.expanded,
        elapsed_s = stats.elapsed_s,
        "planned {} vertices; wrote {}",
        p.cells.len(),
        args.out.display()
    );
    if let Some(render) = &args.render {
        spacer_plan::save_overlay(&grid, &p.cells, args.image.as_deref(), render)
            .with_context(|| format!("writing overlay {}", render.display()))?;
        tracing::info!("wrote overlay {}", render.display());
    }
    Ok(())
}
