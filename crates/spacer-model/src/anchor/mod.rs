//! The context-anchored costmap (the default SPACER method): every pixel is softly assigned to
//! the context's clicked patches by a metric learned on synthetic scenes over frozen latents and
//! full-resolution colour, and takes the assignment-weighted Bradley-Terry cost of their terrains.
//! See `docs/MODEL.md`, "Context-anchored costmap".

mod features;
mod net;
mod train;

pub use features::{FeatureConfig, FeatureLayout, PixelFeatures};
pub use net::{
    AnchorConfig, AnchorNet, ANCHOR_CONFIG_FILE, ANCHOR_CONFIG_VERSION, ANCHOR_WEIGHTS_FILE,
};
pub use train::{
    build_anchor_samples, evaluate_anchor, train_anchor, AnchorLogRecord, AnchorSample,
    AnchorTrainConfig, AnchorTrainReport, Degrade, Validation, ANCHOR_BEST_DIR, ANCHOR_LAST_DIR,
    ANCHOR_TRAIN_CONFIG_VERSION,
};
