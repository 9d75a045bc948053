//! `cargo xtask bench train-step`: candle (stock and fast kernels) against PyTorch (float32, bf16) on the same workloads, printed as one table.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use spacer_nn::{TaesdVariant, TinyAutoencoder, VaeWeights};

use crate::bench_train_step::BenchConfig;

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(clap::Subcommand)]
enum What {
    /// Per-op, decoder and training-step times: candle stock vs fast vs PyTorch.
    TrainStep(TrainStepArgs),
    /// Inference times and peak memory per image side: encoder (whole, tiled), the default
    /// pipeline, a context change on a prepared image, nearest patch.
    Infer(crate::bench_infer::InferArgs),
}

#[derive(clap::Args)]
struct TrainStepArgs {
    /// Directory with the taef2 weights (else SPACER_VAE_DIR, the repository's copy, cache, download).
    #[arg(long)]
    vae: Option<PathBuf>,
    /// Timed repetitions per workload (after one warm-up run); the table shows medians.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Batch size.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Image side in pixels (latents are 1/8 of it).
    #[arg(long, default_value_t = 128)]
    size: usize,
    /// Skip the stock candle column (it is several times slower).
    #[arg(long)]
    skip_stock: bool,
    /// Skip PyTorch (scripts/bench_torch.sh, which installs torch into a temporary venv).
    #[arg(long)]
    skip_torch: bool,
}

pub(crate) fn run(args: Args) -> Result<()> {
    match args.what {
        What::TrainStep(a) => train_step(a),
        What::Infer(a) => crate::bench_infer::run(a),
    }
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

fn train_step(a: TrainStepArgs) -> Result<()> {
    spacer_nn::init_threads(None).context("thread pool")?;
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "cargo xtask bench train-step: batch {}, {}x{} images, {} threads, load average {}",
        a.batch,
        a.size,
        a.size,
        rayon_threads(),
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    let weights = VaeWeights::resolve(a.vae.as_deref())?;
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &candle_core::Device::Cpu)?;
    let cfg = BenchConfig {
        batch: a.batch,
        size: a.size,
        reps: a.reps,
        stock: !a.skip_stock,
    };
    let mut rows = crate::bench_train_step::bench_train_step(&vae, &cfg)?;
    if !a.skip_torch {
        match torch_times(&a, &weights) {
            Ok(t) => {
                for row in rows.iter_mut() {
                    row.torch_f32_ms = t.get(&(row.name.clone(), "float32".to_string())).copied();
                    row.torch_bf16_ms = t.get(&(row.name.clone(), "bf16".to_string())).copied();
                }
            }
            Err(e) => println!("PyTorch side not measured: {e:#}"),
        }
    }
    println!();
    print!("{}", crate::bench_train_step::format_bench_table(&rows));
    Ok(())
}

/// Runs scripts/bench_torch.sh and parses its JSON lines into `(name, dtype) -> median ms`.
fn torch_times(a: &TrainStepArgs, weights: &VaeWeights) -> Result<HashMap<(String, String), f64>> {
    let script = crate::project_root().join("scripts").join("bench_torch.sh");
    let vae_dir = weights
        .decoder()
        .parent()
        .context("decoder path has no directory")?;
    eprintln!(
        "  running {} (installs torch into a temporary venv on first use)",
        script.display()
    );
    let out = Command::new("bash")
        .arg(&script)
        .arg("--vae-dir")
        .arg(vae_dir)
        .args([
            "--batch",
            &a.batch.to_string(),
            "--size",
            &a.size.to_string(),
        ])
        .args([
            "--reps",
            &a.reps.to_string(),
            "--threads",
            &rayon_threads().to_string(),
        ])
        .output()
        .with_context(|| format!("cannot run {}", script.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed ({}): {}",
            script.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let mut times = HashMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("bad line from bench_torch.py: {line}"))?;
        let (Some(name), Some(dtype), Some(ms)) = (
            v["name"].as_str(),
            v["dtype"].as_str(),
            v["median_ms"].as_f64(),
        ) else {
            bail!("bad line from bench_torch.py: {line}");
        };
        times.insert((name.to_string(), dtype.to_string()), ms);
    }
    Ok(times)
}
