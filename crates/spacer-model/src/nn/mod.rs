//! The layer facade every network in this crate is built from: NHWC convolution, group norm, activations and upsampling, with a stock-candle and a fast implementation behind one API.
//!
//! All tensors are NHWC `(batch, height, width, channels)`, `f32`, on the CPU. Weights keep
//! PyTorch's layout and names (`weight` OIHW, `bias`), so checkpoints load unchanged.

mod backend;
mod bench;
mod bf16;
mod conv;
mod cpu;
mod frozen_net;
mod layers;
mod norm;
mod pointwise;
mod stock;
mod threads;

pub use backend::{ops_backend, set_ops_backend, with_ops_backend, OpsBackend, STOCK_OPS_ENV};
pub use bench::{bench_train_step, format_bench_table, BenchConfig, BenchRow};
pub use bf16::{
    bf16_supported, frozen_precision, set_frozen_precision, with_frozen_precision, FrozenPrecision,
    FROZEN_BF16_ENV,
};
pub use frozen_net::{FrozenNet, FrozenStep};
pub use layers::{relu, silu, upsample_nearest2x, Conv2d, Conv2dConfig, Grad, GroupNorm};
pub use threads::{flush_to_zero_enabled, init_threads, set_flush_to_zero};
