//! The costmap methods: SPACER (the context-anchored costmap, the default), the paper's
//! network (`spacer-paper`, a trained UNet checkpoint) and the training-free nearest-patch
//! costmap, and the choice between them (`--method`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::engine::{
    find_default_anchor, find_default_checkpoint, CostmapMethod, Engine, PreparedImage, Progress,
};
use crate::{Error, LatticePlanner, Result};
use spacer_model::Costmap;

/// Which costmap method to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodChoice {
    /// SPACER's context-anchored costmap: each pixel softly assigned to the clicked terrains by
    /// a metric learned on synthetic scenes (the default; docs/MODEL.md).
    Spacer,
    /// The paper's network: latent UNet and frozen decoder (needs its checkpoint).
    SpacerPaper,
    /// The training-free nearest-patch costmap (frozen encoder only).
    NearestPatch,
}

/// The context refinement's command-line flags: the one set shared by `spacer`, `cargo xtask
/// demo`, `cargo xtask eval` and `cargo xtask score`.
#[derive(Debug, Clone, clap::Args)]
pub struct RefineFlags {
    /// Refine the paper network's costmap so that the gaps between the context's terrains are
    /// the ones its strengths ask for (training-free; docs/MODEL.md, "Context refinement").
    #[arg(long)]
    pub refine: bool,
    /// The refinement's settings: `recommended` (each terrain painted with its level, borders
    /// from the image's colours: the lowest costmap error) or `levels` (only the levels move:
    /// better planning regrets). The flags below override single settings of the preset.
    #[arg(long, requires = "refine", default_value = "recommended", value_parser = parse_preset)]
    pub refine_preset: spacer_model::RefinePreset,
    /// The share of the network's variation inside each terrain that is kept, in [0, 1]
    /// (0 paints each terrain with its level; default: the preset's).
    #[arg(long, requires = "refine")]
    pub refine_detail: Option<f32>,
    /// Assign the terrains per pixel, by how close the network's cost is to each terrain's
    /// level, with this width as a share of the costmap's standard deviation (docs/MODEL.md,
    /// "Pixel-level assignment"; default: the preset's).
    #[arg(long, requires = "refine")]
    pub refine_sharpen: Option<f32>,
    /// Follow the image's own edges, with this width of the colour kernel on RGB in [0, 1]
    /// (docs/MODEL.md, "Colour-guided assignment"; default: the preset's).
    #[arg(long, requires = "refine")]
    pub refine_colour: Option<f32>,
    /// Softmax scale of the cell-to-patch assignment (default: the preset's).
    #[arg(long, requires = "refine")]
    pub refine_scale: Option<f32>,
    /// Weight of the network's own terrain levels (lambda; default: the preset's).
    #[arg(long, requires = "refine")]
    pub refine_prior: Option<f64>,
    /// Cosine of the "none of these" option of the assignment (default: none).
    #[arg(long, requires = "refine")]
    pub refine_gate: Option<f32>,
}

fn parse_preset(s: &str) -> std::result::Result<spacer_model::RefinePreset, String> {
    s.parse().map_err(|e: spacer_model::Error| e.to_string())
}

impl RefineFlags {
    /// The refinement's settings, or `None` without `--refine`.
    pub fn config(&self) -> Option<spacer_model::RefineConfig> {
        self.refine.then(|| self.settings())
    }

    /// The settings the flags name, whether or not `--refine` is given (for a method that
    /// always refines, such as the evaluation's refined row).
    pub fn settings(&self) -> spacer_model::RefineConfig {
        let mut c = spacer_model::RefineConfig::preset(self.refine_preset);
        c.detail = self.refine_detail.unwrap_or(c.detail);
        c.sharpen = self.refine_sharpen.or(c.sharpen);
        c.colour = self.refine_colour.or(c.colour);
        c.scale = self.refine_scale.unwrap_or(c.scale);
        c.prior_weight = self.refine_prior.unwrap_or(c.prior_weight);
        c.gate = self.refine_gate.or(c.gate);
        c
    }

    /// The flags that differ from the defaults, as they would be typed (for reports).
    pub fn flags(&self) -> Vec<String> {
        if !self.refine {
            return Vec::new();
        }
        let mut out = vec!["--refine".to_string()];
        if self.refine_preset != spacer_model::RefinePreset::default() {
            out.extend([
                "--refine-preset".to_string(),
                self.refine_preset.name().to_string(),
            ]);
        }
        let mut push = |name: &str, v: Option<String>| {
            if let Some(v) = v {
                out.extend([name.to_string(), v]);
            }
        };
        push("--refine-detail", self.refine_detail.map(|v| v.to_string()));
        push(
            "--refine-sharpen",
            self.refine_sharpen.map(|v| v.to_string()),
        );
        push("--refine-colour", self.refine_colour.map(|v| v.to_string()));
        push("--refine-scale", self.refine_scale.map(|v| v.to_string()));
        push("--refine-prior", self.refine_prior.map(|v| v.to_string()));
        push("--refine-gate", self.refine_gate.map(|v| v.to_string()));
        out
    }
}

/// Where the model files come from.
#[derive(Debug, Clone, Default)]
pub struct EngineOptions {
    /// The method; `None`: [`MethodChoice::Spacer`].
    pub method: Option<MethodChoice>,
    /// The paper network's checkpoint directory (default: `SPACER_CHECKPOINT`, else
    /// `data/checkpoints/spacer-default` under the current folder or this workspace).
    pub checkpoint: Option<PathBuf>,
    /// The context-anchored checkpoint directory (default: `SPACER_ANCHOR`, else
    /// `data/checkpoints/spacer-anchored` under the current folder or this workspace).
    pub anchor: Option<PathBuf>,
    /// Folder of the frozen autoencoder weights (default: `SPACER_VAE_DIR`, the repository's
    /// copy, the cache, a download).
    pub vae_dir: Option<PathBuf>,
    /// The planner.
    pub planner: LatticePlanner,
    /// Refine the paper network's costmaps with the training-free context refinement
    /// ([`spacer_model::refine_costmap`]) and these settings. Only for `spacer-paper`.
    pub refine: Option<spacer_model::RefineConfig>,
}

/// The frozen autoencoder's weights for the `--vae` folder `vae_dir`, loaded.
fn load_autoencoder(vae_dir: Option<&Path>) -> Result<spacer_nn::TinyAutoencoder> {
    let weights =
        spacer_nn::VaeWeights::resolve(vae_dir).map_err(|source| Error::Weights { source })?;
    spacer_nn::TinyAutoencoder::load(
        &weights,
        spacer_nn::TaesdVariant::Taef2,
        &candle_core::Device::Cpu,
    )
    .map_err(|source| Error::Weights { source })
}

fn costmap_error(method: &'static str, message: impl Into<String>) -> Error {
    Error::Costmap {
        method,
        message: message.into(),
    }
}

/// Turns a costmap model's error into the error of the method `method`.
fn model_error(method: &'static str) -> impl Fn(spacer_model::Error) -> Error + Copy {
    move |source| Error::Model {
        method,
        source: Box::new(source),
    }
}

/// What every method does around its model calls: it reports its stages (`label: stage`,
/// then `label: done`), gives the model's errors as its own (`costmap (label)`) and marks its
/// preparations with its [`CostmapMethod::name`].
#[derive(Clone, Copy)]
struct Steps<'a> {
    /// The method's [`CostmapMethod::name`].
    name: &'static str,
    /// How the method's progress stages and errors name it.
    label: &'static str,
    progress: &'a Progress,
}

impl Steps<'_> {
    /// The costmap `make` makes, reported as `stage` at `fraction` until it is done.
    fn costmap(
        self,
        fraction: f32,
        stage: &str,
        make: impl FnOnce() -> spacer_model::Result<Costmap>,
    ) -> Result<Costmap> {
        self.progress
            .set(fraction, &format!("{}: {stage}", self.label));
        let costmap = make().map_err(model_error(self.label))?;
        self.progress.set(0.95, &format!("{}: done", self.label));
        Ok(costmap)
    }

    /// The work on `image` that `make` makes (reported as `stage`), kept with the `bytes` it
    /// holds.
    fn prepare<T: std::any::Any + Send + Sync>(
        self,
        image: &RgbImage,
        stage: &str,
        make: impl FnOnce() -> spacer_model::Result<T>,
        bytes: impl FnOnce(&T) -> usize,
    ) -> Result<PreparedImage> {
        self.progress.set(0.05, &format!("{}: {stage}", self.label));
        let work = make().map_err(model_error(self.label))?;
        Ok(PreparedImage::new(
            self.name,
            image.dimensions(),
            bytes(&work),
            work,
        ))
    }

    /// The costmap `make` makes from the method's own work of `image` in `prepared` (an error
    /// when the work is another method's or another image's), reported as `stage` at
    /// `fraction` until it is done.
    fn costmap_prepared<T: std::any::Any>(
        self,
        image: &RgbImage,
        prepared: &PreparedImage,
        (fraction, stage): (f32, &str),
        make: impl FnOnce(&T) -> spacer_model::Result<Costmap>,
    ) -> Result<Costmap> {
        let work = prepared.work::<T>(self.name, image)?;
        self.costmap(fraction, stage, || make(work))
    }
}

/// The training-free nearest-patch costmap of spacer-model.
pub struct NearestPatchMethod {
    vae: spacer_nn::TinyAutoencoder,
    bt: BradleyTerry,
}

impl NearestPatchMethod {
    /// Loads the frozen encoder.
    pub fn load(vae_dir: Option<&Path>) -> Result<Self> {
        Ok(Self {
            vae: load_autoencoder(vae_dir)?,
            bt: BradleyTerry::default(),
        })
    }

    fn steps<'a>(&self, progress: &'a Progress) -> Steps<'a> {
        Steps {
            name: self.name(),
            label: "nearest-patch",
            progress,
        }
    }
}

impl CostmapMethod for NearestPatchMethod {
    fn name(&self) -> &'static str {
        "nearest-patch"
    }

    fn bradley_terry(&self) -> BradleyTerry {
        self.bt
    }

    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        self.steps(progress)
            .costmap(0.05, "encoding the image", || {
                spacer_model::nearest_patch_costmap(&self.vae, image, context, &self.bt)
            })
    }

    fn prepare(&self, image: &RgbImage, progress: &Progress) -> Result<PreparedImage> {
        self.steps(progress).prepare(
            image,
            "encoding the image",
            || spacer_model::NearestPatchPrepared::new(&self.vae, image),
            spacer_model::NearestPatchPrepared::bytes,
        )
    }

    fn costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        self.steps(progress).costmap_prepared(
            image,
            prepared,
            (0.5, "the nearest patch of every cell"),
            |work| spacer_model::nearest_patch_costmap_prepared(&self.vae, work, context, &self.bt),
        )
    }
}

/// SPACER's context-anchored costmap ([`spacer_model::AnchorNet`]).
pub(crate) struct AnchorMethod {
    net: spacer_model::AnchorNet,
    /// The same metric at the planning sharpness: the costmaps a planner is given.
    planning: spacer_model::AnchorNet,
    vae: spacer_nn::TinyAutoencoder,
    bt: BradleyTerry,
}

impl AnchorMethod {
    /// Loads the anchored checkpoint in `dir`, the Bradley-Terry scale it was trained at
    /// ([`anchor_beta`]) and the frozen encoder.
    pub(crate) fn load(dir: &Path, vae_dir: Option<&Path>) -> Result<Self> {
        let failed = model_error("spacer");
        let net = spacer_model::AnchorNet::load(dir).map_err(failed)?;
        let bt = match anchor_beta(dir)? {
            Some(beta) => BradleyTerry::new(beta).map_err(|e| failed(e.into()))?,
            None => {
                tracing::warn!(
                    "no {ANCHOR_TRAIN_CONFIG} beside {}; the pairs' achieved strengths use the paper's beta",
                    dir.display()
                );
                BradleyTerry::default()
            }
        };
        let vae = load_autoencoder(vae_dir)?;
        let planning = net.for_planning();
        Ok(Self {
            net,
            planning,
            vae,
            bt,
        })
    }

    /// Whether the planning costmaps differ from the costmaps.
    fn plans_apart(&self) -> bool {
        let c = self.net.config();
        c.planning_sharpness() != c.sharpness
    }

    fn steps<'a>(&self, progress: &'a Progress) -> Steps<'a> {
        Steps {
            name: self.name(),
            label: "spacer",
            progress,
        }
    }
}

impl CostmapMethod for AnchorMethod {
    fn name(&self) -> &'static str {
        "spacer"
    }

    fn bradley_terry(&self) -> BradleyTerry {
        self.bt
    }

    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        self.steps(progress)
            .costmap(0.05, "encoding the image", || {
                self.net.costmap(&self.vae, image, context, &self.bt)
            })
    }

    fn prepare(&self, image: &RgbImage, progress: &Progress) -> Result<PreparedImage> {
        self.steps(progress).prepare(
            image,
            "encoding the image",
            || self.net.prepare(&self.vae, image),
            spacer_model::AnchorPrepared::bytes,
        )
    }

    fn costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        self.steps(progress).costmap_prepared(
            image,
            prepared,
            (0.5, "assigning the pixels to the clicked terrains"),
            |work| {
                self.net
                    .costmap_prepared(&self.vae, work, context, &self.bt)
            },
        )
    }

    fn planning_costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Option<Costmap>> {
        if !self.plans_apart() {
            return Ok(None);
        }
        self.steps(progress)
            .costmap(0.05, "encoding the image", || {
                self.planning.costmap(&self.vae, image, context, &self.bt)
            })
            .map(Some)
    }

    fn planning_costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Option<Costmap>> {
        if !self.plans_apart() {
            return Ok(None);
        }
        self.steps(progress)
            .costmap_prepared(
                image,
                prepared,
                (
                    0.5,
                    "assigning the pixels to the clicked terrains for the planner",
                ),
                |work| {
                    self.planning
                        .costmap_prepared(&self.vae, work, context, &self.bt)
                },
            )
            .map(Some)
    }

    fn costmaps_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<(Costmap, Option<Costmap>)> {
        if !self.plans_apart() {
            let costmap = self.costmap_prepared(image, prepared, context, progress)?;
            return Ok((costmap, None));
        }
        let mut pair = None;
        let costmap = self.steps(progress).costmap_prepared(
            image,
            prepared,
            (0.5, "assigning the pixels to the clicked terrains"),
            |work| {
                let (costmap, planning) = self
                    .net
                    .costmap_pair_prepared(&self.vae, work, context, &self.bt)?;
                pair = Some(planning);
                Ok(costmap)
            },
        )?;
        Ok((costmap, pair))
    }
}

/// The training run's config beside an anchored checkpoint (in its folder or the one above).
pub(crate) const ANCHOR_TRAIN_CONFIG: &str = "train_config.json";

/// The Bradley-Terry scale an anchored checkpoint in `dir` was trained at: `synth.beta` of
/// the training config (`train_config.json`) in `dir` or its parent folder, or `None` when
/// there is none.
pub fn anchor_beta(dir: &Path) -> Result<Option<f32>> {
    let candidates = [Some(dir), dir.parent()];
    let Some(path) = candidates
        .into_iter()
        .flatten()
        .map(|d| d.join(ANCHOR_TRAIN_CONFIG))
        .find(|p| p.is_file())
    else {
        return Ok(None);
    };
    let bytes = crate::read_file_limited(&path, 1024 * 1024, "the training config")?;
    parse_anchor_beta(&bytes).map(Some).map_err(|reason| {
        costmap_error(
            "spacer",
            format!(
                "{}: {reason}; the checkpoint folder is damaged, train or copy it again",
                path.display()
            ),
        )
    })
}

/// `synth.beta` of a training config's bytes; errors are plain descriptions.
pub fn parse_anchor_beta(bytes: &[u8]) -> std::result::Result<f32, String> {
    #[derive(serde::Deserialize)]
    struct Synth {
        beta: f32,
    }
    #[derive(serde::Deserialize)]
    struct TrainConfig {
        synth: Synth,
    }
    let cfg: TrainConfig =
        serde_json::from_slice(bytes).map_err(|e| format!("not a training config ({e})"))?;
    let beta = cfg.synth.beta;
    if beta.is_finite() && beta > 0.0 {
        Ok(beta)
    } else {
        Err(format!(
            "synth.beta is {beta}; it must be a positive number"
        ))
    }
}

/// Images with a side above this many pixels go through SPACER's multiscale tiling.
pub(crate) const MULTISCALE_ABOVE_PX: u32 = 512;

/// The paper's network of a checkpoint, optionally with the context refinement.
pub(crate) struct SpacerMethod {
    model: spacer_model::Spacer,
    refine: Option<spacer_model::RefineConfig>,
}

impl SpacerMethod {
    /// Loads the checkpoint in `dir` and the frozen autoencoder (no refinement).
    pub(crate) fn load(dir: &Path, vae_dir: Option<&Path>) -> Result<Self> {
        let weights =
            spacer_nn::VaeWeights::resolve(vae_dir).map_err(|source| Error::Weights { source })?;
        let model = spacer_model::Spacer::load(dir, &weights).map_err(|e| match e {
            spacer_model::Error::Nn(source) => Error::Weights { source },
            source => Error::Checkpoint {
                method: "spacer",
                path: dir.to_path_buf(),
                source: Box::new(source),
            },
        })?;
        Ok(Self {
            model,
            refine: None,
        })
    }

    /// The same model with its costmaps refined by [`spacer_model::refine_costmap`] (`cfg`), or
    /// not (`None`).
    pub(crate) fn with_refinement(mut self, cfg: Option<spacer_model::RefineConfig>) -> Self {
        self.refine = cfg;
        self
    }

    fn steps<'a>(&self, progress: &'a Progress) -> Steps<'a> {
        Steps {
            name: self.name(),
            label: "spacer",
            progress,
        }
    }

    /// The one-shot costmap of `image` (multiscale tiles when `multiscale`), refined when the
    /// method refines.
    fn make_costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        multiscale: bool,
        progress: &Progress,
    ) -> spacer_model::Result<Costmap> {
        if !multiscale {
            return match &self.refine {
                // One encoder pass for the network and the refinement.
                Some(cfg) => self.model.costmap_refined(image, context, cfg),
                None => self.model.costmap(image, context),
            };
        }
        let tiled = self.model.costmap_multiscale(
            image,
            context,
            &spacer_model::MultiscaleConfig::default(),
        )?;
        match &self.refine {
            Some(cfg) => {
                progress.set(0.85, "spacer: context refinement");
                self.model.refine(image, &tiled, context, cfg)
            }
            None => Ok(tiled),
        }
    }

    /// The work on `image` that no context changes (multiscale tiles when `multiscale`, and
    /// then the image's own latents when the method refines).
    fn make_work(
        &self,
        image: &RgbImage,
        multiscale: bool,
        progress: &Progress,
    ) -> spacer_model::Result<SpacerWork> {
        if !multiscale {
            return Ok(SpacerWork {
                network: self.model.prepare(image)?,
                refine_latents: None,
            });
        }
        let network = self
            .model
            .prepare_multiscale(image, &spacer_model::MultiscaleConfig::default())?;
        let refine_latents = match self.refine {
            Some(_) => {
                progress.set(0.5, "spacer: encoding the image for the refinement");
                Some(spacer_model::encode_image(self.model.autoencoder(), image)?)
            }
            None => None,
        };
        Ok(SpacerWork {
            network,
            refine_latents,
        })
    }

    /// The costmap from the kept `work` of `image`, refined when the method refines.
    fn make_costmap_prepared(
        &self,
        image: &RgbImage,
        work: &SpacerWork,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> spacer_model::Result<Costmap> {
        match (&self.refine, &work.refine_latents) {
            (None, _) => self.model.costmap_prepared(image, &work.network, context),
            (Some(cfg), Some(latents)) => {
                let c = self.model.costmap_prepared(image, &work.network, context)?;
                progress.set(0.85, "spacer: context refinement");
                self.model
                    .refine_with_latents(image, latents, &c, context, cfg)
            }
            (Some(cfg), None) => {
                self.model
                    .costmap_refined_prepared(image, &work.network, context, cfg)
            }
        }
    }
}

/// Whether SPACER tiles `image` at several scales.
fn is_multiscale(image: &RgbImage) -> bool {
    image.width().max(image.height()) > MULTISCALE_ABOVE_PX
}

impl CostmapMethod for SpacerMethod {
    fn bradley_terry(&self) -> BradleyTerry {
        BradleyTerry::new(self.model.config().beta).unwrap_or_default()
    }

    fn name(&self) -> &'static str {
        if self.refine.is_some() {
            "spacer-paper-refined"
        } else {
            "spacer-paper"
        }
    }

    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        let multiscale = is_multiscale(image);
        let stage = if multiscale {
            "multiscale tiles"
        } else {
            "running the model"
        };
        self.steps(progress).costmap(0.05, stage, || {
            self.make_costmap(image, context, multiscale, progress)
        })
    }

    fn prepare(&self, image: &RgbImage, progress: &Progress) -> Result<PreparedImage> {
        let multiscale = is_multiscale(image);
        let stage = if multiscale {
            "encoding the multiscale tiles"
        } else {
            "encoding the image"
        };
        self.steps(progress).prepare(
            image,
            stage,
            || self.make_work(image, multiscale, progress),
            SpacerWork::bytes,
        )
    }

    fn costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        self.steps(progress).costmap_prepared(
            image,
            prepared,
            (0.05, "running the model"),
            |work| self.make_costmap_prepared(image, work, context, progress),
        )
    }
}

/// What [`SpacerMethod`] keeps of an image: the network's latents (whole or per multiscale
/// tile) and, for a refined multiscale costmap, the image's own latents.
struct SpacerWork {
    network: spacer_model::SpacerPrepared,
    refine_latents: Option<candle_core::Tensor>,
}

impl SpacerWork {
    /// The bytes it holds.
    fn bytes(&self) -> usize {
        let refine_bytes = self
            .refine_latents
            .as_ref()
            .map_or(0, |t| t.elem_count() * std::mem::size_of::<f32>());
        self.network.bytes() + refine_bytes
    }
}

fn spacer_method(dir: &Path, opts: &EngineOptions) -> Result<SpacerMethod> {
    if let Some(cfg) = &opts.refine {
        cfg.validate().map_err(model_error("spacer"))?;
    }
    Ok(SpacerMethod::load(dir, opts.vae_dir.as_deref())?.with_refinement(opts.refine))
}

/// The folder given by `flag`, else by the environment variable `env` (when set and not
/// empty), which must exist: a mistyped path is an error, never a fall-back to the default.
fn chosen_dir(
    flag: Option<&Path>,
    flag_name: &str,
    env: &str,
    what: &str,
    holds: &str,
) -> Result<Option<PathBuf>> {
    let from_env = std::env::var_os(env).filter(|v| !v.is_empty());
    let (dir, source) = match (flag, from_env) {
        (Some(dir), _) => (dir.to_path_buf(), flag_name.to_owned()),
        (None, Some(value)) => (PathBuf::from(value), format!("${env}")),
        (None, None) => return Ok(None),
    };
    if !dir.is_dir() {
        return Err(costmap_error(
            "spacer",
            format!(
                "{what} {} (from {source}) does not exist; pass the folder holding {holds}",
                dir.display()
            ),
        ));
    }
    Ok(Some(dir))
}

/// Builds the engine the options ask for. Returns it with notices for the person (which method
/// was picked and why).
pub fn build_engine(opts: &EngineOptions) -> Result<(Engine, Vec<String>)> {
    let mut notices = Vec::new();
    let checkpoint = chosen_dir(
        opts.checkpoint.as_deref(),
        "--checkpoint",
        "SPACER_CHECKPOINT",
        "the checkpoint folder",
        "config.json and model.safetensors",
    )?;
    let anchor = chosen_dir(
        opts.anchor.as_deref(),
        "--anchor",
        "SPACER_ANCHOR",
        "the anchored checkpoint folder",
        "anchor.json and anchor.safetensors",
    )?;
    let method = opts.method.unwrap_or(MethodChoice::Spacer);
    if opts.refine.is_some() && method != MethodChoice::SpacerPaper {
        return Err(costmap_error(
            "spacer",
            "--refine refines the paper network's costmaps; add --method spacer-paper, or drop --refine (the default costmap already has the context's gaps)",
        ));
    }
    let method: Arc<dyn CostmapMethod> = match method {
        MethodChoice::NearestPatch => Arc::new(NearestPatchMethod::load(opts.vae_dir.as_deref())?),
        MethodChoice::SpacerPaper => {
            let Some(dir) = checkpoint.or_else(find_default_checkpoint) else {
                return Err(costmap_error(
                    "spacer-paper",
                    "no checkpoint of the paper's network found (looked at --checkpoint, SPACER_CHECKPOINT and data/checkpoints/spacer-default); pass --checkpoint DIR",
                ));
            };
            notices.push(format!(
                "costmaps by the paper's network, checkpoint {}",
                dir.display()
            ));
            Arc::new(spacer_method(&dir, opts)?)
        }
        MethodChoice::Spacer => {
            let Some(dir) = anchor.or_else(find_default_anchor) else {
                return Err(costmap_error(
                    "spacer",
                    "no anchored checkpoint found (looked at --anchor, SPACER_ANCHOR and data/checkpoints/spacer-anchored); pass --anchor DIR, or --method nearest-patch for the training-free costmap",
                ));
            };
            notices.push(format!(
                "costmaps by SPACER (context-anchored), checkpoint {}",
                dir.display()
            ));
            Arc::new(AnchorMethod::load(&dir, opts.vae_dir.as_deref())?)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_error_is_kept_as_the_source() {
        let dir = tempfile::tempdir().expect("tempdir");
        let Err(err) = AnchorMethod::load(&dir.path().join("missing"), None) else {
            panic!("a missing checkpoint loads");
        };
        assert!(matches!(err, Error::Model { .. }), "{err:?}");
        assert!(std::error::Error::source(&err).is_some(), "{err}");
        assert!(err.to_string().starts_with("costmap (spacer): "), "{err}");

        let opts = EngineOptions {
            refine: Some(spacer_model::RefineConfig {
                detail: 2.0,
                ..spacer_model::RefineConfig::default()
            }),
            ..EngineOptions::default()
        };
        let Err(err) = spacer_method(dir.path(), &opts) else {
            panic!("a refinement detail of 2 is accepted");
        };
        let source = std::error::Error::source(&err).expect("the model's error");
        assert!(source.to_string().contains("detail"), "{source}");
    }
}
