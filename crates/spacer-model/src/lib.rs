//! The SPACER model in candle: frozen tiny autoencoder, preference context encoder, latent UNet,
//! loss, training and inference.
#![deny(missing_docs)]

mod autoencoder;
mod error;
mod nn;
mod weights;

pub use nn::{
    flush_to_zero_enabled, init_threads, ops_backend, relu, set_flush_to_zero, set_ops_backend,
    silu, upsample_nearest2x, with_ops_backend, Conv2d, Conv2dConfig, Grad, GroupNorm, OpsBackend,
    STOCK_OPS_ENV,
};
pub use autoencoder::{TaesdVariant, TinyAutoencoder, LATENT_SCALE};
pub use error::{Error, Result};
pub use weights::{sha256_file, VaeSearch, VaeWeights, NO_DOWNLOAD_ENV, VAE_DIR_ENV};
