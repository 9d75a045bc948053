//! Integration tests of spacer-train, one module per area.

// Shared fixtures: the frozen autoencoder, tiny synthetic datasets, tiny configs.
mod fixtures;
// The network's initialisation for training.
mod init;
// Training: exact resume, checkpoints, learning on a tiny set.
mod train;
// Inference from trained checkpoints: any image size, patch kinds, multi-scale tiling.
mod infer;
// Training the context-anchored metric.
mod anchor;
