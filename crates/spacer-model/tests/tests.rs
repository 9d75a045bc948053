//! Integration tests of spacer-model, one module per area.

// Shared fixtures: the frozen autoencoder, tiny network configs.
mod fixtures;
// The network: sizes, shapes, padding masks, gradients.
mod model;
// Properties of the shipped paper checkpoint: strength monotonicity, order swap.
mod properties;
// The context-anchored costmap: properties of the shipped default.
mod anchor;
// Image-only work prepared once: costmaps from it equal the one-shot ones bit for bit.
mod prepared;
