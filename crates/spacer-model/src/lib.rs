//! The SPACER model in candle: frozen tiny autoencoder, preference context encoder, latent UNet,
//! loss, training and inference.
#![deny(missing_docs)]

mod anchor;
mod attention;
mod autoencoder;
mod checkpoint;
mod config;
mod context_encoder;
mod error;
mod infer;
mod latent_cache;
mod loss;
mod metrics;
mod model;
mod nearest_patch;
mod nn;
mod optim;
mod params;
mod plot;
mod refine;
mod train;
mod unet;
mod views;
mod weights;

pub use anchor::{
    build_anchor_samples, evaluate_anchor, train_anchor, AnchorConfig, AnchorLogRecord, AnchorNet,
    AnchorSample, AnchorTrainConfig, AnchorTrainReport, Degrade, FeatureConfig, FeatureLayout,
    PixelFeatures, Validation, ANCHOR_BEST_DIR, ANCHOR_CONFIG_FILE, ANCHOR_CONFIG_VERSION,
    ANCHOR_LAST_DIR, ANCHOR_TRAIN_CONFIG_VERSION, ANCHOR_WEIGHTS_FILE,
};
pub use autoencoder::{TaesdVariant, TinyAutoencoder, LATENT_SCALE};
pub use error::{Error, Result};
pub use nn::{
    bench_train_step, bf16_supported, flush_to_zero_enabled, format_bench_table, frozen_precision,
    init_threads, ops_backend, relu, set_flush_to_zero, set_frozen_precision, set_ops_backend,
    silu, upsample_nearest2x, with_frozen_precision, with_ops_backend, BenchConfig, BenchRow,
    Conv2d, Conv2dConfig, FrozenNet, FrozenPrecision, FrozenStep, Grad, GroupNorm, OpsBackend,
    FROZEN_BF16_ENV, STOCK_OPS_ENV,
};
pub use weights::{
    default_download_urls, repo_vae_dir, sha256_file, VaeSearch, VaeWeights, NO_DOWNLOAD_ENV,
    REPO_VAE_DIR, VAE_DIR_ENV,
};

// The SPACER network, its training and inference (model helper).
pub use attention::{ContextTokens, CrossAttention, SelfAttention};
pub use checkpoint::{
    read_config, read_train_state, read_weights, write_checkpoint, CheckpointConfig,
    CheckpointContents, TrainState, CHECKPOINT_VERSION, CONFIG_FILE, OPTIMIZER_FILE, STATE_FILE,
    WEIGHTS_FILE,
};
pub use config::{
    migrate_model_configs, ContextLayout, HeadKind, LossMode, ModelConfig, TrainConfig,
    MATCH_SCALE_INIT, MODEL_CONFIG_VERSION, TRAIN_CONFIG_VERSION,
};
pub use context_encoder::{ContextBatch, ContextEncoder};
pub use infer::{load_taef2, resize_costmap, Costmap, MultiscaleConfig, Spacer};
pub use latent_cache::{
    attach_target_latents, costmap_as_grey, dataset_key, encode_images, image_to_tensor,
    load_or_build, patch_image, CachedPair, LatentSet, SceneRecord,
};
pub use loss::{huber, normalised_mae, spacer_loss, LossConfig, LossPair, LossParts, SceneTarget};
pub use metrics::{
    context_oracle, mae, mask_mean, normalize_min_max, spearman, EvalMetrics, MetricAccumulator,
};
pub use model::SpacerNet;
pub use nearest_patch::{
    encode_image, nearest_patch_costmap, nearest_patch_costmap_from_latents, patch_costs,
    upsample_latent_grid, PatchCosts,
};
pub use optim::{AdamW, AdamWParams, GradAccumulator};
pub use params::ParamStore;
pub use plot::write_loss_curve;
pub use refine::{refine_costmap, refine_costmap_guided, RefineConfig};
pub use train::{
    batch_loss, context_oracle_floor, decoder_floor, evaluate, evaluate_checkpoint, init_network,
    latest_checkpoint, nearest_patch_reference, train, train_on_datasets, CheckpointEval,
    LogRecord, TrainJob, TrainOptions, TrainReport, CURVE_FILE, LOG_FILE,
};
pub use unet::{LatentUnet, LightHead, ResBlock};
pub use views::{evaluate_views, View};
