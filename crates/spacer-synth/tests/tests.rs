//! Integration tests of spacer-synth: one binary, a module per area.

/// Scenes, the dataset on disk, resume, the reader and the independent check.
mod dataset;
/// Masks: partition laws and roughness.
mod masks;
/// Texture banks from folders.
mod textures;
