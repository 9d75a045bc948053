//! Writes the benchmark's fractal costmaps as float32 `.npy` and times the planner on them,
//! for `scripts/bench_skimage.sh` (which times scikit-image on the same files).
//!
//! `cargo run --release -p spacer-plan --example bench_maps -- DIR [SIZES] [REPEATS]`
//! writes `DIR/fractal_<size>.npy` and prints one JSON line per (size, headings) with the
//! fastest of REPEATS runs. SIZES is comma-separated (default `256,512,1024`).

use std::time::Instant;

use spacer_plan::{fractal_costmap, PlanOutcome, Planner, PlannerConfig};

/// The seed of the benchmark maps (shared with `benches/bench_main.rs`).
const SEED: u64 = 2026;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(dir) = args.first() else {
        return Err("usage: bench_maps DIR [SIZES] [REPEATS]".into());
    };
    let sizes: Vec<usize> = args
        .get(1)
        .map_or("256,512,1024", String::as_str)
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let repeats: usize = args.get(2).map_or(Ok(5), |s| s.parse())?;
    std::fs::create_dir_all(dir)?;
    for size in sizes {
        let grid = fractal_costmap(size, size, SEED)?;
        let file = std::path::Path::new(dir).join(format!("fractal_{size}.npy"));
        grid.save_npy(&file)?;
        let (start, goal) = ((2, 2), (size - 3, size - 3));
        for n_headings in [8, 40] {
            let cfg = PlannerConfig {
                n_headings,
                ..PlannerConfig::default()
            };
            let mut planner = Planner::new(&cfg)?;
            let mut best = f64::INFINITY;
            let mut cost = f64::NAN;
            let mut expanded = 0;
            for _ in 0..repeats.max(1) {
                let t0 = Instant::now();
                let out = planner.plan(&grid, start, goal)?;
                best = best.min(t0.elapsed().as_secs_f64());
                let PlanOutcome::Found(p) = out else {
                    return Err("benchmark map has no path".into());
                };
                cost = p.cost;
                expanded = p.stats.expanded;
            }
            println!(
                "{{\"size\": {size}, \"headings\": {n_headings}, \"file\": {:?}, \"start\": [{}, {}], \"goal\": [{}, {}], \"cost\": {cost:.12}, \"expanded\": {expanded}, \"seconds\": {best:.6}}}",
                file.display().to_string(),
                start.0,
                start.1,
                goal.0,
                goal.1
            );
        }
    }
    Ok(())
}
