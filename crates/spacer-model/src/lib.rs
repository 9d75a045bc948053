//! The SPACER model in candle: frozen tiny autoencoder, preference context encoder, latent UNet,
//! loss, training and inference.
#![deny(missing_docs)]

mod nn;

pub use nn::{
    flush_to_zero_enabled, init_threads, relu, set_flush_to_zero, silu, upsample_nearest2x, Conv2d,
    Conv2dConfig, Grad, GroupNorm,
};
