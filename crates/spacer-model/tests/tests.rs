//! Integration tests of spacer-model, one module per area.

// The frozen TAESD autoencoder and its weight resolution (kernels helper).
mod autoencoder;

// The fast NHWC kernels against stock candle (kernels helper).
mod kernels;

// Shared fixtures of the model tests (model helper).
mod fixtures;
// The network: sizes, shapes, padding masks, gradients (model helper).
mod model;
// Training: exact resume, checkpoints, learning on a tiny set (model helper).
mod train;
// Inference: any image size, patch kinds, multi-scale tiling (model helper).
mod infer;
// Properties of the shipped checkpoint: strength monotonicity, order swap (model helper).
mod properties;
// The context-anchored costmap: properties of the shipped checkpoint, training and resume.
mod anchor;
