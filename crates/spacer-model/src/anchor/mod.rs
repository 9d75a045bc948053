//! The context-anchored costmap (the default SPACER method): every pixel is softly assigned to
//! the context's clicked patches by a metric learned on synthetic scenes over frozen latents and
//! full-resolution colour, and takes the assignment-weighted Bradley-Terry cost of their terrains.
//! See `docs/MODEL.md`, "The context-anchored costmap". Training is in spacer-train.

mod block_weights;
mod features;
mod net;
mod prepared;
mod sample;
mod smooth;

pub use block_weights::BlockWeights;
pub use features::{ExtraScalesBySide, FeatureConfig, FeatureLayout, PixelFeatures};
pub use net::{
    AnchorConfig, AnchorNet, MirrorAverage, ANCHOR_CONFIG_FILE, ANCHOR_CONFIG_VERSION,
    ANCHOR_WEIGHTS_FILE,
};
pub use prepared::AnchorPrepared;
pub use sample::AnchorSample;
pub use smooth::EdgeSmoothing;
