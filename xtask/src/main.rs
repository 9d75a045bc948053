//! `cargo xtask`: the project's front door. Each task lives in its own file and only parses
//! arguments and calls into the libraries, so that tests and benches run the same code.

mod bench;
mod bench_infer;
mod bench_train_step;
mod calibrate_int8;
mod demo;
mod eval;
mod fetch_weights;
mod plan;
mod score;
mod synth;
mod train;
mod train_anchor;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "SPACER project tasks", version)]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Generate a synthetic training set (diamond-square masks, texture banks, scaled preferences).
    Synth(synth::Args),
    /// Train the paper's SPACER network on a synthetic set.
    Train(train::Args),
    /// Score a checkpoint of the paper's network on held-out synthetic scenes.
    Score(score::Args),
    /// Train SPACER's context-anchored metric, choosing the checkpoint on real validation sets.
    TrainAnchor(train_anchor::Args),
    /// Run the paper's experiments on real labelled maps and write docs/results.
    Eval(eval::Args),
    /// Plan a path over a costmap with the angular-lattice A*.
    Plan(plan::Args),
    /// Benchmarks that print tables (synthesis, planning, training step against PyTorch).
    Bench(bench::Args),
    /// Measure the frozen encoder's input ranges on the training textures for its int8 forward.
    CalibrateInt8(calibrate_int8::Args),
    /// Resolve the frozen autoencoder weights (flag, env, cache, then download) and verify them.
    FetchWeights(fetch_weights::Args),
    /// The README's main job: costmap and planned path for the shipped example.
    Demo(demo::Args),
}

/// mimalloc keeps freed pages for reuse: the kernels' large activation buffers (33 MB at batch 8,
/// 128 px, 64 channels) are above glibc's largest mmap threshold (32 MB), so with the system
/// allocator every one of them is a fresh mapping whose pages fault in on first touch (about a
/// fifth of a bf16 decoder pass; docs/KERNELS.md, "Allocation").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    spacer_cli::exit_status(run())
}

fn run() -> anyhow::Result<()> {
    spacer_cli::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.task {
        Task::Synth(args) => synth::run(args),
        Task::Train(args) => train::run(args),
        Task::Score(args) => score::run(args),
        Task::TrainAnchor(args) => train_anchor::run(args),
        Task::Eval(args) => eval::run(args),
        Task::Plan(args) => plan::run(args),
        Task::Bench(args) => bench::run(args),
        Task::CalibrateInt8(args) => calibrate_int8::run(args),
        Task::FetchWeights(args) => fetch_weights::run(args),
        Task::Demo(args) => demo::run(args),
    }
}

/// The workspace root: the parent of xtask's manifest directory.
#[allow(dead_code)]
pub(crate) fn project_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest.parent().map(PathBuf::from).unwrap_or(manifest)
}
