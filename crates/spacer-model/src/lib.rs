//! The SPACER costmap models and their inference.
//!
//! - [`AnchorNet`], the default: each pixel is softly assigned to the clicked patches by a
//!   learned metric over frozen latents and colour, and takes the Bradley-Terry cost of their
//!   terrains.
//! - [`Spacer`], the paper's network: a latent UNet with cross-attention over the context,
//!   decoded by the frozen autoencoder.
//! - The training-free methods: [`nearest_patch_costmap`] and [`refine_costmap`].
//!
//! Training lives in spacer-train, the kernels and the autoencoder in spacer-nn.
//!
//! # Examples
//!
//! ```no_run
//! use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};
//!
//! let vae = spacer_model::load_taef2(&spacer_nn::VaeWeights::resolve(None)?)?;
//! let model = spacer_model::AnchorNet::load(std::path::Path::new(
//!     "data/checkpoints/spacer-anchored",
//! ))?;
//! let image = image::open("data/fixtures/demo/terrain.png")?.to_rgb8();
//! let context = PreferenceContext::new(vec![ScaledPreference::new(
//!     Patch::rect(0, 0, 32, 32),
//!     Patch::rect(96, 96, 32, 32),
//!     0.6,
//! )])?;
//! let costmap = model.costmap(&vae, &image, &context, &BradleyTerry::default())?;
//! assert_eq!(costmap.costs().len(), (image.width() * image.height()) as usize);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod anchor;
mod attention;
mod checkpoint;
mod config;
mod context_encoder;
mod costmap;
mod error;
mod imaging;
mod infer;
mod metrics;
mod model;
mod nearest_patch;
mod params;
mod refine;
mod unet;
mod views;

pub use anchor::{
    AnchorConfig, AnchorNet, AnchorPrepared, AnchorSample, BlockWeights, EdgeSmoothing,
    ExtraScalesBySide, FeatureConfig, FeatureLayout, MirrorAverage, PixelFeatures,
    ANCHOR_CONFIG_FILE, ANCHOR_CONFIG_VERSION, ANCHOR_WEIGHTS_FILE,
};
pub use checkpoint::{
    read_config, read_json, read_weights, save_safetensors_atomic, CheckpointConfig,
    CHECKPOINT_VERSION, CONFIG_FILE, OPTIMIZER_FILE, STATE_FILE, WEIGHTS_FILE,
};
pub use config::{ContextLayout, HeadKind, LossMode, ModelConfig, TrainConfig};
pub use context_encoder::ContextBatch;
pub use costmap::Costmap;
pub use error::{Error, Result};
pub use imaging::{encode_images, image_to_tensor, patch_image};
pub use infer::{load_taef2, MultiscaleConfig, Spacer, SpacerPrepared};
pub use metrics::{
    context_oracle, mae, mask_mean, normalize_min_max, EvalMetrics, MetricAccumulator,
};
pub use model::SpacerNet;
pub use nearest_patch::{
    context_warnings, encode_image, nearest_patch_costmap, nearest_patch_costmap_from_latents,
    nearest_patch_costmap_prepared, patch_costs, upsample_latent_grid, NearestPatchPrepared,
    PatchCosts,
};
pub use params::ParamStore;
pub use refine::{refine_costmap, refine_costmap_guided, RefineConfig, RefinePreset};
pub use views::View;
