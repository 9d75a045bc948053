//! Training SPACER on synthetic scenes.
//!
//! - The paper's network ([`train`], [`train_on_datasets`]): a latent cache of the scenes
//!   ([`load_or_build`]), the loss `L1 + lambda L2` ([`spacer_loss`]), AdamW ([`AdamW`]),
//!   atomic checkpoints that resume bit-identically ([`write_checkpoint`]).
//! - The context-anchored metric ([`build_anchor_samples`], [`train_anchor`]): degraded
//!   synthetic scenes, a caller-supplied validation on real labelled images choosing the
//!   checkpoint kept.
//! - Scoring on held-out synthetic scenes and the floors set by oracles
//!   ([`evaluate_checkpoint`], [`evaluate_anchor`]).
//!
//! This is the only model crate that reads synthetic datasets or draws progress bars; the
//! operator's binary does not link it.
#![deny(missing_docs)]

mod anchor;
mod checkpoint;
mod error;
mod latent_cache;
mod log;
mod loss;
mod optim;
mod plot;
mod scoring;
mod train;

pub use anchor::{
    build_anchor_samples, evaluate_anchor, train_anchor, AnchorLogRecord, AnchorTrainConfig,
    AnchorTrainReport, Degrade, Validation, ANCHOR_BEST_DIR, ANCHOR_LAST_DIR,
    ANCHOR_TRAIN_CONFIG_VERSION,
};
pub use checkpoint::{read_train_state, write_checkpoint, CheckpointContents, TrainState};
pub use error::{Error, Result};
pub use latent_cache::{
    attach_target_latents, costmap_as_grey, dataset_key, load_or_build, CachedPair, LatentSet,
    SceneRecord,
};
pub use log::{LogRecord, REAL_VAL_KIND};
pub use loss::{huber, normalised_mae, spacer_loss, LossConfig, LossPair, LossParts, SceneTarget};
pub use optim::{AdamW, AdamWParams, GradAccumulator};
pub use plot::write_loss_curve;
pub use scoring::{
    context_oracle_floor, decoder_floor, evaluate_checkpoint, evaluate_views,
    nearest_patch_reference, CheckpointEval,
};
pub use train::{
    batch_loss, evaluate, init_network, latest_checkpoint, train, train_on_datasets,
    train_on_datasets_selected, train_selected, CheckpointValidation, TrainJob, TrainOptions,
    TrainReport, BEST_DIR, CURVE_FILE, LOG_FILE,
};
