//! Inference: `Spacer::load` a checkpoint, `costmap` for one image of any size (padded inside, cropped back) and `costmap_multiscale` for large maps (tiles at scales 1, 1/3, 1/5, feather-blended and averaged); `prepare` keeps the image-only work (the latents) for costmaps under other contexts.

use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use spacer_prefs::PreferenceContext;

use crate::checkpoint::{read_config, read_weights, CheckpointConfig};
use crate::config::HeadKind;
use crate::context_encoder::ContextBatch;
use crate::imaging::{encode_images, image_to_tensor, patch_image};
use crate::model::SpacerNet;
use crate::{Costmap, Error, Result};
use spacer_nn::VaeWeights;
use spacer_nn::{TaesdVariant, TinyAutoencoder};

/// Tiling of [`Spacer::costmap_multiscale`].
#[derive(Debug, Clone, PartialEq)]
pub struct MultiscaleConfig {
    /// Tile side as a fraction of the image side, one pass per entry (the paper: 1, 1/3, 1/5);
    /// a scale `s` gives `round(1 / s)` tiles per axis.
    pub scales: Vec<f64>,
    /// Largest side (pixels) a tile is processed at; larger tiles are downscaled first.
    pub max_tile_px: u32,
    /// Tiles overlap their neighbours by this fraction of the tile stride and are blended with
    /// a linear feather over the overlap, so that no seam shows.
    pub overlap: f64,
}

impl Default for MultiscaleConfig {
    fn default() -> Self {
        Self {
            scales: vec![1.0, 1.0 / 3.0, 1.0 / 5.0],
            max_tile_px: 256,
            overlap: 0.25,
        }
    }
}

/// A loaded SPACER model: the trained network and the frozen autoencoder.
#[derive(Debug)]
pub struct Spacer {
    net: SpacerNet,
    vae: TinyAutoencoder,
    config: CheckpointConfig,
    device: Device,
}

impl Spacer {
    /// Loads a checkpoint directory (`config.json`, `model.safetensors`) and the frozen
    /// autoencoder.
    pub fn load(checkpoint_dir: impl AsRef<Path>, vae: &VaeWeights) -> Result<Self> {
        let dir = checkpoint_dir.as_ref();
        let device = Device::Cpu;
        let config = read_config(dir)?;
        let weights = read_weights(dir, &device)?;
        let vb = VarBuilder::from_tensors(weights, candle_core::DType::F32, &device);
        let net = SpacerNet::new(vb, &config.model).map_err(|e| Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!("weights do not fit the config: {e}"),
        })?;
        let vae = TinyAutoencoder::load(vae, TaesdVariant::Taef2, &device)?;
        Ok(Self {
            net,
            vae,
            config,
            device,
        })
    }

    /// The checkpoint's config.
    pub fn config(&self) -> &CheckpointConfig {
        &self.config
    }

    /// The frozen autoencoder.
    pub fn autoencoder(&self) -> &TinyAutoencoder {
        &self.vae
    }

    /// Encodes a context's patches (rectangles cut from `image`, or files), resized to the
    /// model's patch side.
    pub(crate) fn encode_context(
        &self,
        image: &RgbImage,
        ctx: &PreferenceContext,
    ) -> Result<ContextBatch> {
        self.encode_context_viewed(image, ctx, crate::View::Identity)
    }

    /// [`Spacer::encode_context`] with every patch, once cut from `image`, seen through `view`
    /// (the context of `view.apply(image)`).
    pub(crate) fn encode_context_viewed(
        &self,
        image: &RgbImage,
        ctx: &PreferenceContext,
        view: crate::View,
    ) -> Result<ContextBatch> {
        if ctx.pairs.is_empty() {
            return Err(Error::Input(
                "the preference context is empty; give at least one pair".into(),
            ));
        }
        ctx.validate(Some(image.dimensions()))?;
        let side = self.config.model.patch_px;
        let mut patches = Vec::with_capacity(2 * ctx.pairs.len());
        for p in &ctx.pairs {
            patches.push(view.apply(&patch_image(&p.preferred, image, side)?));
            patches.push(view.apply(&patch_image(&p.other, image, side)?));
        }
        let lat = encode_images(&self.vae, &patches, 64, &self.device)?;
        let mut pairs = Vec::with_capacity(ctx.pairs.len());
        for (j, p) in ctx.pairs.iter().enumerate() {
            pairs.push((lat.get(2 * j)?, lat.get(2 * j + 1)?, p.strength));
        }
        Ok(ContextBatch::from_pairs(&[pairs], &self.device)?)
    }

    /// The costmap of `image` under `ctx`, at the image's size.
    pub fn costmap(&self, image: &RgbImage, ctx: &PreferenceContext) -> Result<Costmap> {
        let batch = self.encode_context(image, ctx)?;
        self.costmap_encoded(image, &batch)
    }

    /// The costmap of `image` under `ctx` after the training-free context refinement
    /// ([`crate::refine_costmap`]): the gaps between the context's terrains moved to the ones
    /// its strengths ask for, with the network's levels and layout kept otherwise. The image is
    /// encoded once for both.
    pub fn costmap_refined(
        &self,
        image: &RgbImage,
        ctx: &PreferenceContext,
        cfg: &crate::RefineConfig,
    ) -> Result<Costmap> {
        let batch = self.encode_context(image, ctx)?;
        let latents = self.encode_padded(image)?;
        let (costmap, latents) = self.costmap_from_padded(&latents, image.dimensions(), &batch)?;
        self.refine_with_latents(image, &latents, &costmap, ctx, cfg)
    }

    /// Refines a costmap of `image` made another way (such as [`Spacer::costmap_multiscale`])
    /// with [`crate::refine_costmap`]; the image is encoded here for it.
    pub fn refine(
        &self,
        image: &RgbImage,
        costmap: &Costmap,
        ctx: &PreferenceContext,
        cfg: &crate::RefineConfig,
    ) -> Result<Costmap> {
        let latents = crate::encode_image(&self.vae, image)?;
        self.refine_with_latents(image, &latents, costmap, ctx, cfg)
    }

    /// [`Spacer::refine`] with the image's frozen latents `(1, ceil(h/8), ceil(w/8), c)`
    /// already known ([`crate::encode_image`]).
    pub fn refine_with_latents(
        &self,
        image: &RgbImage,
        latents: &Tensor,
        costmap: &Costmap,
        ctx: &PreferenceContext,
        cfg: &crate::RefineConfig,
    ) -> Result<Costmap> {
        let bt = spacer_prefs::BradleyTerry::new(self.config.beta)?;
        crate::refine_costmap_guided(Some(&self.vae), image, latents, costmap, ctx, &bt, cfg)
    }

    /// The costmap of `image` under an already encoded context.
    pub fn costmap_encoded(&self, image: &RgbImage, ctx: &ContextBatch) -> Result<Costmap> {
        let latents = self.encode_padded(image)?;
        Ok(self
            .costmap_from_padded(&latents, image.dimensions(), ctx)?
            .0)
    }

    /// The frozen encoder's latents of `image` padded by edge replication to a multiple of the
    /// model's stride: `(1, ph / 8, pw / 8, c)`.
    fn encode_padded(&self, image: &RgbImage) -> Result<Tensor> {
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 {
            return Err(Error::Input("the image is empty".into()));
        }
        let m = self.config.model.image_multiple();
        let (pw, ph) = (w.div_ceil(m) * m, h.div_ceil(m) * m);
        let padded = if (pw, ph) == (w, h) {
            image.clone()
        } else {
            // Edge replication keeps the padding's texture that of the border.
            RgbImage::from_fn(pw, ph, |x, y| *image.get_pixel(x.min(w - 1), y.min(h - 1)))
        };
        let x = image_to_tensor(&padded, &self.device)?;
        Ok(self.vae.encode(&x)?)
    }

    /// The costmap of an image of `(w, h)` pixels whose padded latents are `lat`
    /// ([`Spacer::encode_padded`]), and those latents cut to `(1, ceil(h/8), ceil(w/8), c)`.
    fn costmap_from_padded(
        &self,
        lat: &Tensor,
        (w, h): (u32, u32),
        ctx: &ContextBatch,
    ) -> Result<(Costmap, Tensor)> {
        let out = self.net.output_latents(lat, ctx)?;
        let decoder = match self.config.model.head {
            HeadKind::Decoder => Some(&self.vae),
            HeadKind::Light => None,
        };
        let c = self.net.costmap_from_latents(&out, decoder)?;
        let c = c.narrow(1, 0, h as usize)?.narrow(2, 0, w as usize)?;
        let costs = c.flatten_all()?.to_vec1::<f32>()?;
        // The padded latents cover ceil(side / 8) cells once the padding beyond a multiple of 8
        // is cut off.
        let lat =
            lat.narrow(1, 0, (h as usize).div_ceil(8))?
                .narrow(2, 0, (w as usize).div_ceil(8))?;
        Ok((Costmap::new(w, h, costs)?, lat))
    }

    /// The work on `image` that no context changes, for [`Spacer::costmap`]: the frozen
    /// encoder's latents of the (padded) image. The network, its cross-attention over the
    /// context and the decoder still run for each costmap.
    pub fn prepare(&self, image: &RgbImage) -> Result<SpacerPrepared> {
        let latents = self.encode_padded(image)?;
        Ok(SpacerPrepared::of(image, PreparedKind::Whole(latents)))
    }

    /// The work on `image` that no context changes, for [`Spacer::costmap_multiscale`] with
    /// `cfg`: the frozen encoder's latents of every tile at every scale.
    pub fn prepare_multiscale(
        &self,
        image: &RgbImage,
        cfg: &MultiscaleConfig,
    ) -> Result<SpacerPrepared> {
        check_multiscale(cfg)?;
        let mut passes = Vec::with_capacity(cfg.scales.len());
        for &s in &cfg.scales {
            let n = ((1.0 / s).round() as u32).max(1);
            passes.push(self.prepare_pass(image, n, cfg)?);
        }
        Ok(SpacerPrepared::of(image, PreparedKind::Multiscale(passes)))
    }

    /// The costmap of a prepared `image` ([`Spacer::prepare`] or [`Spacer::prepare_multiscale`])
    /// under `ctx`: bit for bit [`Spacer::costmap`] or [`Spacer::costmap_multiscale`].
    pub fn costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &SpacerPrepared,
        ctx: &PreferenceContext,
    ) -> Result<Costmap> {
        prepared.check_image(image)?;
        let batch = self.encode_context(image, ctx)?;
        self.costmap_prepared_encoded(prepared, &batch)
    }

    /// [`Spacer::costmap_refined`] of a prepared `image` ([`Spacer::prepare`]; a multiscale
    /// preparation is an error: refine its costmap with [`Spacer::refine_with_latents`]).
    pub fn costmap_refined_prepared(
        &self,
        image: &RgbImage,
        prepared: &SpacerPrepared,
        ctx: &PreferenceContext,
        cfg: &crate::RefineConfig,
    ) -> Result<Costmap> {
        prepared.check_image(image)?;
        let PreparedKind::Whole(latents) = &prepared.kind else {
            return Err(Error::Input(
                "a multiscale preparation has no whole-image latents to refine with; refine its costmap with refine_with_latents".into(),
            ));
        };
        let batch = self.encode_context(image, ctx)?;
        let (costmap, latents) = self.costmap_from_padded(latents, image.dimensions(), &batch)?;
        self.refine_with_latents(image, &latents, &costmap, ctx, cfg)
    }

    fn costmap_prepared_encoded(
        &self,
        prepared: &SpacerPrepared,
        batch: &ContextBatch,
    ) -> Result<Costmap> {
        let (w, h) = (prepared.width, prepared.height);
        let passes = match &prepared.kind {
            PreparedKind::Whole(latents) => {
                return Ok(self.costmap_from_padded(latents, (w, h), batch)?.0)
            }
            PreparedKind::Multiscale(passes) => passes,
        };
        let mut total = vec![0f64; (w * h) as usize];
        for tiles in passes {
            let map = self.blend_pass((w, h), tiles, batch)?;
            for (t, v) in total.iter_mut().zip(map) {
                *t += v;
            }
        }
        let k = passes.len() as f64;
        Costmap::new(w, h, total.into_iter().map(|v| (v / k) as f32).collect())
    }

    /// The costmap of a large map by tiling at several scales (the paper's draft section
    /// "Global Consistency for Aerial Maps"): per scale, overlapping tiles are processed
    /// (downscaled to at most `max_tile_px`), their costmaps resized back and feather-blended;
    /// the scales' maps are averaged. Context patches are always cut from the full image.
    pub fn costmap_multiscale(
        &self,
        image: &RgbImage,
        ctx: &PreferenceContext,
        cfg: &MultiscaleConfig,
    ) -> Result<Costmap> {
        check_multiscale(cfg)?;
        let batch = self.encode_context(image, ctx)?;
        let prepared = self.prepare_multiscale(image, cfg)?;
        self.costmap_prepared_encoded(&prepared, &batch)
    }

    /// One scale's `n x n` overlapping tiles, each downscaled to at most `max_tile_px` and
    /// encoded.
    fn prepare_pass(
        &self,
        image: &RgbImage,
        n: u32,
        cfg: &MultiscaleConfig,
    ) -> Result<Vec<PreparedTile>> {
        let (w, h) = image.dimensions();
        let spans = |len: u32| -> Vec<TileSpan> {
            // (start, end) of the tile and (core start, core end) it owns before overlap.
            (0..n)
                .map(|i| {
                    let c0 = (u64::from(len) * u64::from(i) / u64::from(n)) as u32;
                    let c1 = (u64::from(len) * u64::from(i + 1) / u64::from(n)) as u32;
                    let pad = (f64::from(c1 - c0) * cfg.overlap / 2.0).round() as u32;
                    TileSpan {
                        lo: c0.saturating_sub(pad),
                        hi: (c1 + pad).min(len),
                        core_lo: c0,
                        core_hi: c1,
                    }
                })
                .collect()
        };
        let mut tiles = Vec::new();
        for y in spans(h) {
            for x in spans(w) {
                let (tw, th) = (x.hi - x.lo, y.hi - y.lo);
                if tw == 0 || th == 0 {
                    continue;
                }
                let tile = image::imageops::crop_imm(image, x.lo, y.lo, tw, th).to_image();
                let f = (f64::from(cfg.max_tile_px) / f64::from(tw.max(th))).min(1.0);
                let (sw, sh) = (
                    ((f64::from(tw) * f).round() as u32).max(1),
                    ((f64::from(th) * f).round() as u32).max(1),
                );
                let small = if (sw, sh) == (tw, th) {
                    tile
                } else {
                    image::imageops::resize(&tile, sw, sh, image::imageops::FilterType::Triangle)
                };
                tiles.push(PreparedTile {
                    x,
                    y,
                    small: (sw, sh),
                    latents: self.encode_padded(&small)?,
                });
            }
        }
        Ok(tiles)
    }

    /// One scale: the costmaps of its prepared tiles, resized back and blended over an image of
    /// `(w, h)` pixels.
    fn blend_pass(
        &self,
        (w, h): (u32, u32),
        tiles: &[PreparedTile],
        ctx: &ContextBatch,
    ) -> Result<Vec<f64>> {
        let mut acc = vec![0f64; (w * h) as usize];
        let mut wsum = vec![0f64; (w * h) as usize];
        for t in tiles {
            let (x0, x1, cx0, cx1) = (t.x.lo, t.x.hi, t.x.core_lo, t.x.core_hi);
            let (y0, y1, cy0, cy1) = (t.y.lo, t.y.hi, t.y.core_lo, t.y.core_hi);
            let (tw, th) = (x1 - x0, y1 - y0);
            let c = self.costmap_from_padded(&t.latents, t.small, ctx)?.0;
            let c = resize_costmap(&c, tw, th)?;
            // Feather: weight rises linearly over the overlap on sides that have a
            // neighbour, so neighbouring tiles cross-fade; image borders keep weight 1.
            let ramp = |p: u32, lo: u32, hi: u32, core_lo: u32, core_hi: u32, len: u32| -> f64 {
                let mut wgt = 1.0f64;
                if lo > 0 && core_lo > lo {
                    wgt = wgt.min((f64::from(p - lo) + 0.5) / f64::from(2 * (core_lo - lo)));
                }
                if hi < len && hi > core_hi {
                    wgt = wgt.min((f64::from(hi - p) - 0.5) / f64::from(2 * (hi - core_hi)));
                }
                wgt.clamp(1e-3, 1.0)
            };
            for ty in 0..th {
                let wy = ramp(y0 + ty, y0, y1, cy0, cy1, h);
                for tx in 0..tw {
                    let wx = ramp(x0 + tx, x0, x1, cx0, cx1, w);
                    let wgt = wx * wy;
                    let i = ((y0 + ty) * w + x0 + tx) as usize;
                    acc[i] += wgt * f64::from(c.costs()[(ty * tw + tx) as usize]);
                    wsum[i] += wgt;
                }
            }
        }
        Ok(acc
            .into_iter()
            .zip(wsum)
            .map(|(a, s)| if s > 0.0 { a / s } else { 0.0 })
            .collect())
    }
}

/// Errors unless `cfg`'s scales are in (0, 1], its overlap in [0, 1) and its tiles at least
/// 32 pixels.
fn check_multiscale(cfg: &MultiscaleConfig) -> Result<()> {
    if cfg.scales.is_empty() || cfg.scales.iter().any(|s| !(*s > 0.0 && *s <= 1.0)) {
        return Err(Error::Input(format!(
            "multiscale scales must be in (0, 1], got {:?}",
            cfg.scales
        )));
    }
    if !(0.0..1.0).contains(&cfg.overlap) || cfg.max_tile_px < 32 {
        return Err(Error::Input(
            "multiscale overlap must be in [0, 1) and max_tile_px at least 32".into(),
        ));
    }
    Ok(())
}

/// Where a multiscale tile lies along one axis, in image pixels.
#[derive(Debug, Clone, Copy)]
struct TileSpan {
    /// Start of the tile.
    lo: u32,
    /// End of the tile (exclusive).
    hi: u32,
    /// Start of the part the tile owns before overlap.
    core_lo: u32,
    /// End of that part (exclusive).
    core_hi: u32,
}

/// One multiscale tile: where it lies and the padded latents of its downscaled pixels.
#[derive(Debug, Clone)]
struct PreparedTile {
    x: TileSpan,
    y: TileSpan,
    /// The downscaled tile's `(width, height)`.
    small: (u32, u32),
    latents: Tensor,
}

/// What [`Spacer::prepare`] or [`Spacer::prepare_multiscale`] keeps of an image: the frozen
/// encoder's latents of the whole image or of each tile. [`Spacer::costmap_prepared`] turns it
/// and a context into a costmap without running the encoder on the image (the context's
/// patches are still encoded, as the context changes them).
#[derive(Debug, Clone)]
pub struct SpacerPrepared {
    width: u32,
    height: u32,
    kind: PreparedKind,
}

#[derive(Debug, Clone)]
enum PreparedKind {
    /// The padded image's latents.
    Whole(Tensor),
    /// Per scale, its tiles.
    Multiscale(Vec<Vec<PreparedTile>>),
}

impl SpacerPrepared {
    /// The work `kind` on `image`.
    fn of(image: &RgbImage, kind: PreparedKind) -> Self {
        Self {
            width: image.width(),
            height: image.height(),
            kind,
        }
    }

    /// The image's `(width, height)` in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Whether it was made by [`Spacer::prepare_multiscale`].
    pub fn is_multiscale(&self) -> bool {
        matches!(self.kind, PreparedKind::Multiscale(_))
    }

    /// The bytes it holds (the latents, 4 bytes a value).
    pub fn bytes(&self) -> usize {
        let values = match &self.kind {
            PreparedKind::Whole(t) => t.elem_count(),
            PreparedKind::Multiscale(passes) => passes
                .iter()
                .flatten()
                .map(|t| t.latents.elem_count())
                .sum(),
        };
        values * std::mem::size_of::<f32>()
    }

    fn check_image(&self, image: &RgbImage) -> Result<()> {
        if image.dimensions() != self.dimensions() {
            return Err(Error::Input(format!(
                "the image is {}x{} but was prepared at {}x{}; prepare it again",
                image.width(),
                image.height(),
                self.width,
                self.height
            )));
        }
        Ok(())
    }
}

/// Bilinear resize of a costmap.
pub(crate) fn resize_costmap(c: &Costmap, width: u32, height: u32) -> Result<Costmap> {
    if (c.width(), c.height()) == (width, height) {
        return Ok(c.clone());
    }
    let img = image::ImageBuffer::<image::Luma<f32>, Vec<f32>>::from_raw(
        c.width(),
        c.height(),
        c.costs().to_vec(),
    )
    .ok_or_else(|| Error::Input("costmap buffer does not match its size".into()))?;
    let r = image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
    Costmap::new(width, height, r.into_raw())
}

/// Loads the frozen taef2 autoencoder on the CPU.
pub fn load_taef2(weights: &VaeWeights) -> Result<TinyAutoencoder> {
    Ok(TinyAutoencoder::load(
        weights,
        TaesdVariant::Taef2,
        &Device::Cpu,
    )?)
}
