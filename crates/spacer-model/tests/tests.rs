//! Integration tests of spacer-model, one module per area.

// The frozen TAESD autoencoder and its weight resolution (kernels helper).
mod autoencoder;

// The fast NHWC kernels against stock candle (kernels helper).
mod kernels;
