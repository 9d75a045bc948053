//! The costmap methods: SPACER (a trained checkpoint) and the training-free nearest-patch
//! costmap, and the choice between them (`--method`, default SPACER when a checkpoint exists).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::engine::{find_default_checkpoint, CostmapMethod, Engine, Progress};
use crate::{CostRaster, Error, LatticePlanner, Result};

/// Which costmap method to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodChoice {
    /// The trained SPACER model (needs a checkpoint).
    Spacer,
    /// The training-free nearest-patch costmap (frozen encoder only).
    NearestPatch,
}

/// Where the model files come from.
#[derive(Debug, Clone, Default)]
pub struct EngineOptions {
    /// The method; `None`: SPACER when a checkpoint is found, else nearest-patch.
    pub method: Option<MethodChoice>,
    /// Checkpoint directory (default: see [`crate::default_checkpoint_candidates`]).
    pub checkpoint: Option<PathBuf>,
    /// Folder of the frozen autoencoder weights (default: `SPACER_VAE_DIR`, cache, download).
    pub vae_dir: Option<PathBuf>,
    /// The planner.
    pub planner: LatticePlanner,
}

fn costmap_error(method: &'static str, e: impl std::fmt::Display) -> Error {
    Error::Costmap {
        method,
        message: e.to_string(),
    }
}

/// The training-free nearest-patch costmap of spacer-model.
pub struct NearestPatchMethod {
    vae: spacer_model::TinyAutoencoder,
    bt: BradleyTerry,
}

impl NearestPatchMethod {
    /// Loads the frozen encoder.
    pub fn load(vae_dir: Option<&Path>) -> Result<Self> {
        let weights = spacer_model::VaeWeights::resolve(vae_dir)
            .map_err(|e| costmap_error("nearest-patch", e))?;
        let vae = spacer_model::TinyAutoencoder::load(
            &weights,
            spacer_model::TaesdVariant::Taef2,
            &candle_core::Device::Cpu,
        )
        .map_err(|e| costmap_error("nearest-patch", e))?;
        Ok(Self {
            vae,
            bt: BradleyTerry::default(),
        })
    }
}

impl CostmapMethod for NearestPatchMethod {
    fn name(&self) -> &'static str {
        "nearest-patch"
    }

    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<CostRaster> {
        progress.set(0.05, "nearest-patch: encoding the image");
        let costmap = spacer_model::nearest_patch_costmap(&self.vae, image, context, &self.bt)
            .map_err(|e| costmap_error("nearest-patch", e))?;
        progress.set(0.95, "nearest-patch: done");
        raster_from(costmap, "nearest-patch")
    }
}

/// Images with a side above this many pixels go through SPACER's multiscale tiling.
pub const MULTISCALE_ABOVE_PX: u32 = 512;

/// The trained SPACER model of a checkpoint.
pub struct SpacerMethod {
    model: spacer_model::Spacer,
}

impl SpacerMethod {
    /// Loads the checkpoint in `dir` and the frozen autoencoder.
    pub fn load(dir: &Path, vae_dir: Option<&Path>) -> Result<Self> {
        let weights =
            spacer_model::VaeWeights::resolve(vae_dir).map_err(|e| costmap_error("spacer", e))?;
        let model = spacer_model::Spacer::load(dir, &weights).map_err(|e| {
            costmap_error(
                "spacer",
                format!("cannot load the checkpoint {}: {e}", dir.display()),
            )
        })?;
        Ok(Self { model })
    }
}

impl CostmapMethod for SpacerMethod {
    fn name(&self) -> &'static str {
        "spacer"
    }

    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<CostRaster> {
        let (w, h) = image.dimensions();
        let costmap = if w.max(h) > MULTISCALE_ABOVE_PX {
            progress.set(0.05, "spacer: multiscale tiles");
            self.model.costmap_multiscale(
                image,
                context,
                &spacer_model::MultiscaleConfig::default(),
            )
        } else {
            progress.set(0.05, "spacer: running the model");
            self.model.costmap(image, context)
        }
        .map_err(|e| costmap_error("spacer", e))?;
        progress.set(0.95, "spacer: done");
        raster_from(costmap, "spacer")
    }
}

fn spacer_method(dir: &Path, vae_dir: Option<&Path>) -> Result<SpacerMethod> {
    SpacerMethod::load(dir, vae_dir)
}

fn raster_from(costmap: spacer_model::Costmap, method: &'static str) -> Result<CostRaster> {
    CostRaster::new(costmap.width, costmap.height, costmap.costs)
        .map_err(|e| costmap_error(method, e))
}

/// Builds the engine the options ask for. Returns it with notices for the person (which method
/// was picked and why).
pub fn build_engine(opts: &EngineOptions) -> Result<(Engine, Vec<String>)> {
    let mut notices = Vec::new();
    if let Some(dir) = &opts.checkpoint {
        if !dir.is_dir() {
            return Err(costmap_error(
                "spacer",
                format!("the checkpoint folder {} does not exist; pass the folder holding config.json and model.safetensors", dir.display()),
            ));
        }
    }
    let checkpoint = opts.checkpoint.clone().or_else(find_default_checkpoint);
    let method: Arc<dyn CostmapMethod> = match (opts.method, &checkpoint) {
        (Some(MethodChoice::NearestPatch), _) => Arc::new(NearestPatchMethod::load(opts.vae_dir.as_deref())?),
        (Some(MethodChoice::Spacer), None) => {
            return Err(costmap_error(
                "spacer",
                "no SPACER checkpoint found (looked at --checkpoint, SPACER_CHECKPOINT and data/checkpoints/spacer-default); pass --checkpoint DIR, or --method nearest-patch for the training-free costmap",
            ))
        }
        (Some(MethodChoice::Spacer), Some(dir)) => Arc::new(spacer_method(dir, opts.vae_dir.as_deref())?),
        (None, Some(dir)) => {
            notices.push(format!("costmaps by SPACER, checkpoint {}", dir.display()));
            Arc::new(spacer_method(dir, opts.vae_dir.as_deref())?)
        }
        (None, None) => {
            notices.push(
                "no SPACER checkpoint found (data/checkpoints/spacer-default, SPACER_CHECKPOINT or --checkpoint); using the training-free nearest-patch costmap (--method nearest-patch silences this)"
                    .to_owned(),
            );
            Arc::new(NearestPatchMethod::load(opts.vae_dir.as_deref())?)
        }
    };
    Ok((
        Engine {
            method,
            planner: Arc::new(opts.planner),
        },
        notices,
    ))
}
