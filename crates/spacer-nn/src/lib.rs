//! The layer kernels every SPACER network is built from, and the frozen TAESD autoencoder.
//!
//! All tensors are NHWC `(batch, height, width, channels)`, `f32`, on the CPU. Weights keep
//! PyTorch's layout and names (`weight` OIHW, `bias`), so checkpoints load unchanged. Each
//! layer has a stock-candle and a fast implementation behind one API ([`OpsBackend`]); the
//! frozen autoencoder can run its convolutions in bf16 where the CPU has AMX or AVX-512 BF16,
//! and its encoder's in int8 where it has AVX-512 VNNI ([`FrozenPrecision`]).
#![deny(missing_docs)]

mod autoencoder;
mod backend;
mod bf16;
mod conv;
mod cpu;
mod error;
mod frozen_net;
mod int8;
mod layers;
mod norm;
mod pointwise;
mod stock;
mod threads;
mod weights;

pub use autoencoder::{EncodeTiles, Int8Ranges, TinyAutoencoder, LATENT_SCALE};
pub use backend::{ops_backend, set_ops_backend, with_ops_backend, OpsBackend, STOCK_OPS_ENV};
pub use bf16::{
    bf16_supported, frozen_precision, inference_precision, set_frozen_precision,
    with_frozen_precision, FrozenPrecision, FROZEN_BF16_ENV,
};
pub use error::{Error, Result};
pub use frozen_net::{FrozenNet, FrozenStep};
pub use int8::int8_supported;
pub use layers::{relu, silu, upsample_nearest2x, Conv2d, Conv2dConfig, Grad, GroupNorm};
pub use threads::{flush_to_zero_enabled, init_threads, set_flush_to_zero};
pub use weights::{
    default_download_urls, repo_vae_dir, sha256_file, TaesdVariant, VaeSearch, VaeWeights,
    NO_DOWNLOAD_ENV, REPO_VAE_DIR, VAE_DIR_ENV,
};
