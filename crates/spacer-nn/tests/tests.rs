//! Integration tests of spacer-nn, one module per area.

// Paths of the shared material, or the committed copies.
mod fixtures;

// The frozen TAESD autoencoder and its weight resolution.
mod autoencoder;

// The fast NHWC kernels against stock candle.
mod kernels;
