//! The TAESD family of tiny autoencoders (taesd, taesd3, taef1, taef2) as one frozen implementation on the `nn` facade.
//!
//! Architecture and state-dict keys follow madebyollin/taesd `taesd.py` (commit 5cccb12, "Add
//! support for FLUX.2 VAE"): an `nn.Sequential` per half, so layer `i` of the encoder is named
//! `i` and a block's convolutions `i.conv.0`, `i.conv.2`, `i.conv.4`; taef2's mid-block
//! group-norm branch is `i.pool.0` (1x1 conv), `i.pool.1` (GroupNorm), `i.pool.3` (1x1 conv).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use crate::weights::{TaesdVariant, VaeWeights};
use crate::{Conv2d, Conv2dConfig, FrozenNet, FrozenStep, Grad, GroupNorm};
use crate::{Error, Result};

/// How [`TinyAutoencoder::encode_tiled`] cuts an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodeTiles {
    /// The largest latent grid side encoded whole, without tiles.
    pub whole_cells: usize,
    /// The largest side of one tile's working set, in latent cells (8 pixels each): the tile's
    /// own cells plus its halo on each side that has a neighbour.
    pub working_cells: usize,
    /// Context encoded around each tile, in latent cells, on every side.
    pub halo_cells: usize,
}

impl Default for EncodeTiles {
    /// An image up to 2,048 pixels a side is encoded whole (its full-resolution steps on
    /// strips of rows); a larger one in tiles whose working set is at most 1,536 pixels a
    /// side, with a 16-cell (128 pixel) halo, so that no map needs much more than a 2,048 px
    /// image does (`docs/KERNELS.md`, "Tiled encoding").
    fn default() -> Self {
        Self {
            whole_cells: 256,
            working_cells: 192,
            halo_cells: 16,
        }
    }
}

/// The tiles of one axis of `len` cells: `(start, end)` of each tile's own cells, in order.
///
/// The fewest tiles whose working sets (own cells plus `halo` on each side that has a
/// neighbour) fit in `working`, with the working sets balanced: a border tile has a halo on one
/// side only, so it owns `halo` cells more than an interior one. The halo is the encoder's
/// extra work, so the fewest tiles is the least work.
pub(crate) fn tile_spans(len: usize, working: usize, halo: usize) -> Vec<(usize, usize)> {
    let working = working.max(2 * halo + 1);
    if len <= working {
        return vec![(0, len)];
    }
    // Cells `n` tiles of the largest working set own: two border tiles and `n - 2` interior.
    let covered = |n: usize| 2 * (working - halo) + (n - 2) * (working - 2 * halo);
    let n = (2..).find(|&n| covered(n) >= len).unwrap_or(2);
    // The balanced working side: n tiles own `n w - 2 halo (n - 1)` cells.
    let w = (len + 2 * halo * (n - 1)).div_ceil(n);
    let mut spans = Vec::with_capacity(n);
    let mut start = 0;
    while start < len {
        let own = if start == 0 { w - halo } else { w - 2 * halo };
        let end = if spans.len() + 1 == n {
            len
        } else {
            (start + own).min(len)
        };
        spans.push((start, end));
        start = end;
    }
    spans
}

/// Channel width of every hidden layer of the TAESD family.
const HIDDEN: usize = 64;
/// Groups of the mid-block group norm (PyTorch `nn.GroupNorm(4, 4 * c)`).
const POOL_GROUPS: usize = 4;
/// PyTorch's default group-norm epsilon.
const GN_EPS: f64 = 1e-5;
/// Total down-sampling factor between images and latents.
pub const LATENT_SCALE: usize = 8;

/// `conv(i, o)` of taesd.py: 3x3, padding 1.
fn conv3(
    vb: VarBuilder,
    in_c: usize,
    out_c: usize,
    stride: usize,
    bias: bool,
) -> candle_core::Result<Conv2d> {
    let cfg = Conv2dConfig {
        kernel: 3,
        stride,
        padding: 1,
        bias,
    };
    Conv2d::new(vb, in_c, out_c, cfg, Grad::Frozen)
}

/// 1x1 convolution without bias (the pool branch).
fn conv1(vb: VarBuilder, in_c: usize, out_c: usize) -> candle_core::Result<Conv2d> {
    let cfg = Conv2dConfig {
        kernel: 1,
        stride: 1,
        padding: 0,
        bias: false,
    };
    Conv2d::new(vb, in_c, out_c, cfg, Grad::Frozen)
}

/// The group-norm branch of taef2's mid blocks, `x + pool(x)`: 1x1 conv c->4c, GroupNorm(4),
/// ReLU, 1x1 conv 4c->c.
fn pool_branch(vb: VarBuilder, c: usize) -> candle_core::Result<FrozenStep> {
    Ok(FrozenStep::Residual(vec![
        FrozenStep::Conv(conv1(vb.pp("0"), c, 4 * c)?),
        FrozenStep::GroupNorm(GroupNorm::new(vb.pp("1"), POOL_GROUPS, 4 * c, GN_EPS)?),
        FrozenStep::Relu,
        FrozenStep::Conv(conv1(vb.pp("3"), 4 * c, c)?),
    ]))
}

/// The steps of `Block(c, c)`: optionally `x + pool(x)` first, then three 3x3 convs with ReLUs
/// and an identity skip, then a ReLU.
fn block(vb: VarBuilder, c: usize, group_norm: bool) -> candle_core::Result<Vec<FrozenStep>> {
    let vc = vb.pp("conv");
    let mut steps = Vec::with_capacity(3);
    if group_norm {
        steps.push(pool_branch(vb.pp("pool"), c)?);
    }
    steps.push(FrozenStep::Residual(vec![
        FrozenStep::Conv(conv3(vc.pp("0"), c, c, 1, true)?),
        FrozenStep::Relu,
        FrozenStep::Conv(conv3(vc.pp("2"), c, c, 1, true)?),
        FrozenStep::Relu,
        FrozenStep::Conv(conv3(vc.pp("4"), c, c, 1, true)?),
    ]));
    steps.push(FrozenStep::Relu);
    Ok(steps)
}

/// One half of the autoencoder with its tracing span.
#[derive(Debug, Clone)]
struct Half {
    net: FrozenNet,
    span: tracing::Span,
}

impl Half {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let _enter = self.span.enter();
        self.net.forward(xs)
    }
}

/// Builds the steps of an `nn.Sequential` in order, naming each entry by its index (a block is
/// one entry of several steps).
struct SeqBuilder<'a> {
    vb: VarBuilder<'a>,
    entries: usize,
    steps: Vec<FrozenStep>,
}

impl<'a> SeqBuilder<'a> {
    fn new(vb: VarBuilder<'a>) -> Self {
        Self {
            vb,
            entries: 0,
            steps: Vec::new(),
        }
    }

    fn next_vb(&mut self) -> VarBuilder<'a> {
        let vb = self.vb.pp(self.entries.to_string());
        self.entries += 1;
        vb
    }

    fn conv(
        &mut self,
        in_c: usize,
        out_c: usize,
        stride: usize,
        bias: bool,
    ) -> candle_core::Result<()> {
        let vb = self.next_vb();
        self.steps
            .push(FrozenStep::Conv(conv3(vb, in_c, out_c, stride, bias)?));
        Ok(())
    }

    fn blocks(&mut self, n: usize, group_norm: bool) -> candle_core::Result<()> {
        for _ in 0..n {
            let vb = self.next_vb();
            self.steps.extend(block(vb, HIDDEN, group_norm)?);
        }
        Ok(())
    }

    /// A parameter-free entry (ReLU, clamp, upsampling).
    fn push(&mut self, step: FrozenStep) {
        self.entries += 1;
        self.steps.push(step);
    }

    fn finish(self, name: &'static str) -> candle_core::Result<Half> {
        Ok(Half {
            net: FrozenNet::new(self.steps)?,
            span: tracing::span!(tracing::Level::TRACE, "taesd", part = name),
        })
    }
}

/// Encoder: images NHWC in [0, 1] -> latents at 1/8 resolution.
fn build_encoder(vb: VarBuilder, variant: TaesdVariant) -> candle_core::Result<Half> {
    let gn = variant.midblock_group_norm();
    let mut s = SeqBuilder::new(vb);
    s.conv(3, HIDDEN, 1, true)?;
    s.blocks(1, false)?;
    for stage in 0..3 {
        s.conv(HIDDEN, HIDDEN, 2, false)?;
        s.blocks(3, gn && stage == 2)?;
    }
    s.conv(HIDDEN, variant.latent_channels(), 1, true)?;
    s.finish("encoder")
}

/// Decoder: latents -> images NHWC (about [0, 1]).
fn build_decoder(vb: VarBuilder, variant: TaesdVariant) -> candle_core::Result<Half> {
    let gn = variant.midblock_group_norm();
    let mut s = SeqBuilder::new(vb);
    s.push(FrozenStep::SoftClamp3);
    s.conv(variant.latent_channels(), HIDDEN, 1, true)?;
    s.push(FrozenStep::Relu);
    for stage in 0..3 {
        s.blocks(3, gn && stage == 0)?;
        s.push(FrozenStep::Upsample2x);
        s.conv(HIDDEN, HIDDEN, 1, false)?;
    }
    s.blocks(1, false)?;
    s.conv(HIDDEN, 3, 1, true)?;
    s.finish("decoder")
}

/// The taef2 encoder's int8 input ranges as shipped (`cargo xtask calibrate-int8` writes the
/// file; `docs/KERNELS.md`, "int8 at inference").
const TAEF2_INT8_RANGES: &str = include_str!("taef2_int8_ranges.json");

/// The input ranges of an encoder's convolutions for its int8 forward, and what they were
/// measured on.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Int8Ranges {
    /// Format version (1).
    pub version: u32,
    /// The sha256 of the encoder file the ranges belong to.
    pub encoder_sha256: String,
    /// The images the ranges were measured on.
    pub measured_on: String,
    /// How much each measured range was widened (`1.0`: as measured).
    pub margin: f32,
    /// `(least, greatest)` input value of each convolution, in the order they run.
    pub ranges: Vec<(f32, f32)>,
}

impl Int8Ranges {
    /// The built-in ranges, where `weights` holds the known taef2 encoder (its checksum is
    /// verified when the weights are found); `None` for any other encoder.
    fn built_in(weights: &VaeWeights, variant: TaesdVariant) -> Option<Self> {
        if variant != TaesdVariant::Taef2 {
            return None;
        }
        let known = weights
            .encoder()
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(crate::weights::known_sha256)?;
        let table: Self = match serde_json::from_str(TAEF2_INT8_RANGES) {
            Ok(t) => t,
            Err(e) => {
                tracing::warn!("the built-in int8 ranges do not parse ({e}); int8 is off");
                return None;
            }
        };
        (table.encoder_sha256 == known).then_some(table)
    }
}

/// A frozen TAESD-family autoencoder on NHWC `f32` tensors.
#[derive(Debug, Clone)]
pub struct TinyAutoencoder {
    variant: TaesdVariant,
    encoder: Half,
    decoder: Half,
}

impl TinyAutoencoder {
    /// Loads encoder and decoder weights (PyTorch `.pth` or `.safetensors`, any float dtype,
    /// converted to `f32`).
    pub fn load(weights: &VaeWeights, variant: TaesdVariant, device: &Device) -> Result<Self> {
        let enc = load_tensors(weights.encoder(), device)?;
        let dec = load_tensors(weights.decoder(), device)?;
        let enc_vb = VarBuilder::from_tensors(enc, DType::F32, device);
        let dec_vb = VarBuilder::from_tensors(dec, DType::F32, device);
        let vae = Self::new(enc_vb, dec_vb, variant).map_err(|source| Error::WeightsLoad {
            path: weights
                .encoder()
                .parent()
                .unwrap_or(Path::new("."))
                .to_path_buf(),
            reason: format!(
                "the files do not fit the {:?} architecture; check the variant and the files",
                variant
            ),
            source: Box::new(source),
        })?;
        match Int8Ranges::built_in(weights, variant) {
            Some(r) => vae
                .with_int8_encoder(&r.ranges)
                .map_err(|source| Error::WeightsLoad {
                    path: weights.encoder().to_path_buf(),
                    reason: "the built-in int8 input ranges do not fit the encoder".into(),
                    source: Box::new(source),
                }),
            None => Ok(vae),
        }
    }

    /// This autoencoder with the encoder's convolutions given int8 forwards for the input
    /// `ranges` (one per convolution, in the order they run: [`Self::encoder_input_ranges`]),
    /// used where the thread asks for [`crate::FrozenPrecision::Int8`] and the CPU has AVX-512
    /// VNNI. [`Self::load`] does this with the built-in ranges when the encoder file is the
    /// known taef2 one.
    pub fn with_int8_encoder(&self, ranges: &[(f32, f32)]) -> candle_core::Result<Self> {
        let mut out = self.clone();
        out.encoder.net = self.encoder.net.with_int8_inputs(ranges)?;
        Ok(out)
    }

    /// The least and greatest input value of each of the encoder's convolutions over the f32
    /// encodings of `images` (each as [`Self::encode`] takes it), in the order they run: the
    /// calibration [`Self::with_int8_encoder`] takes. This autoencoder (or a clone of it) must
    /// not encode anywhere else in the process meanwhile.
    pub fn encoder_input_ranges(&self, images: &[Tensor]) -> candle_core::Result<Vec<(f32, f32)>> {
        self.encoder.net.conv_input_ranges(|| {
            for im in images {
                self.encode(im)?;
            }
            Ok(())
        })
    }

    /// Builds the autoencoder from two variable builders (encoder and decoder state dicts).
    pub fn new(
        encoder: VarBuilder,
        decoder: VarBuilder,
        variant: TaesdVariant,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            variant,
            encoder: build_encoder(encoder, variant)?,
            decoder: build_decoder(decoder, variant)?,
        })
    }

    /// The variant.
    pub fn variant(&self) -> TaesdVariant {
        self.variant
    }

    /// The encoder's steps (for running them layer by layer, as the tests do).
    pub fn encoder_net(&self) -> &FrozenNet {
        &self.encoder.net
    }

    /// The decoder's steps.
    pub fn decoder_net(&self) -> &FrozenNet {
        &self.decoder.net
    }

    /// Latent channels (32 for taef2).
    pub fn latent_channels(&self) -> usize {
        self.variant.latent_channels()
    }

    /// Images `(b, h, w, 3)` in [0, 1], `h` and `w` multiples of 8 -> latents `(b, h/8, w/8, latent_channels)`.
    pub fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (_, h, w, c) = images.dims4()?;
        if c != 3 || h % LATENT_SCALE != 0 || w % LATENT_SCALE != 0 || h == 0 || w == 0 {
            candle_core::bail!(
                "encode expects NHWC RGB images with height and width multiples of {LATENT_SCALE}, got {:?}",
                images.dims()
            )
        }
        self.encoder.forward(images)
    }

    /// [`Self::encode`] one tile at a time, so that memory is bounded by one tile's working set
    /// instead of the whole image's.
    ///
    /// An image whose latent grid is at most `tile.whole_cells` a side is encoded whole,
    /// bit-identical to [`Self::encode`]. A larger one is cut into the fewest tiles whose working
    /// sets are at most `tile.working_cells` a side, balanced; each is encoded from its
    /// pixels plus `tile.halo_cells` cells of context on every side (clipped at the image's
    /// border), and only its own cells are kept. Inside the halo
    /// every convolution sees the pixels the whole-image encoder sees; what differs is the
    /// group norm of taef2's mid blocks, whose statistics are the tile's rather than the
    /// image's, and receptive fields wider than the halo.
    pub fn encode_tiled(&self, images: &Tensor, tile: EncodeTiles) -> candle_core::Result<Tensor> {
        let (_, h, w, _) = images.dims4()?;
        if h % LATENT_SCALE != 0 || w % LATENT_SCALE != 0 {
            return self.encode(images);
        }
        let (lh, lw) = (h / LATENT_SCALE, w / LATENT_SCALE);
        if lh <= tile.whole_cells && lw <= tile.whole_cells {
            return self.encode(images);
        }
        self.encode_tiles_from((lh, lw), tile, |(y0, y1), (x0, x1)| {
            images
                .narrow(1, y0 * LATENT_SCALE, (y1 - y0) * LATENT_SCALE)?
                .narrow(2, x0 * LATENT_SCALE, (x1 - x0) * LATENT_SCALE)?
                .contiguous()
        })
    }

    /// The tiled encoding of [`Self::encode_tiled`] for an image that is never whole in memory:
    /// `pixels((y0, y1), (x0, x1))` returns the `(1, 8 (y1 - y0), 8 (x1 - x0), 3)` pixels of
    /// latent rows `y0..y1` and columns `x0..x1` of a `(lh, lw)` grid. Always tiles.
    pub fn encode_tiles_from(
        &self,
        (lh, lw): (usize, usize),
        tile: EncodeTiles,
        mut pixels: impl FnMut((usize, usize), (usize, usize)) -> candle_core::Result<Tensor>,
    ) -> candle_core::Result<Tensor> {
        let halo = tile.halo_cells;
        let mut rows = Vec::new();
        let columns = tile_spans(lw, tile.working_cells, halo);
        for (y0, y1) in tile_spans(lh, tile.working_cells, halo) {
            let (a0, a1) = (y0.saturating_sub(halo), (y1 + halo).min(lh));
            let mut row = Vec::new();
            for &(x0, x1) in &columns {
                let (b0, b1) = (x0.saturating_sub(halo), (x1 + halo).min(lw));
                let z = self.encode(&pixels((a0, a1), (b0, b1))?)?;
                row.push(
                    z.narrow(1, y0 - a0, y1 - y0)?
                        .narrow(2, x0 - b0, x1 - x0)?
                        .contiguous()?,
                );
            }
            rows.push(Tensor::cat(&row, 2)?);
        }
        Tensor::cat(&rows, 1)
    }

    /// Latents `(b, h, w, latent_channels)` -> images `(b, 8h, 8w, 3)`, about [0, 1] (not clamped,
    /// so that gradients pass everywhere).
    pub fn decode(&self, latents: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, _, c) = latents.dims4()?;
        if c != self.latent_channels() {
            candle_core::bail!(
                "decode expects NHWC latents with {} channels, got {:?}",
                self.latent_channels(),
                latents.dims()
            )
        }
        self.decoder.forward(latents)
    }
}

/// Reads every tensor of a `.pth` (PyTorch zip pickle) or `.safetensors` file as `f32`.
fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let bad = |source: candle_core::Error| Error::WeightsLoad {
        path: path.to_path_buf(),
        reason: "not a readable weights file; replace it with the upstream file (delete it and \
                 run `cargo xtask fetch-weights`)"
            .to_owned(),
        source: Box::new(source),
    };
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let tensors: Vec<(String, Tensor)> = if is_safetensors {
        candle_core::safetensors::load(path, device)
            .map_err(bad)?
            .into_iter()
            .collect()
    } else {
        candle_core::pickle::read_all(path).map_err(bad)?
    };
    tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_device(device)?.to_dtype(DType::F32)?)))
        .collect::<candle_core::Result<_>>()
        .map_err(bad)
}

#[cfg(test)]
mod tests {
    use super::tile_spans;

    /// Every layout covers the axis in order without gaps, keeps each working set inside the
    /// limit, and uses the fewest tiles that can.
    #[test]
    fn tile_spans_cover_the_axis_with_the_fewest_tiles_that_fit() {
        for halo in [0, 4, 16] {
            for working in [2 * halo + 1, 40, 144] {
                for len in 1..700 {
                    let spans = tile_spans(len, working, halo);
                    assert_eq!(spans[0].0, 0);
                    assert_eq!(spans.last().map(|s| s.1), Some(len));
                    for (a, b) in spans.iter().zip(spans.iter().skip(1)) {
                        assert_eq!(a.1, b.0, "len {len}: a gap or an overlap");
                    }
                    for &(s, e) in &spans {
                        assert!(e > s, "len {len}: an empty tile");
                        let ws = (e + halo).min(len) - s.saturating_sub(halo);
                        assert!(ws <= working, "len {len} working {working}: {ws}");
                    }
                    // One tile fewer cannot own the axis.
                    let n = spans.len();
                    if n > 1 {
                        let fewer = if n == 2 {
                            working
                        } else {
                            2 * (working - halo) + (n - 3) * (working - 2 * halo)
                        };
                        assert!(fewer < len, "len {len}: {n} tiles where fewer fit");
                    }
                }
            }
        }
        // The default layout: a 2,048 px map whole, a 4,096 px one in 3 x 3 tiles of at most
        // 1,536 px working sets, a 2,056 px one (just above whole) in 2 x 2.
        let d = super::EncodeTiles::default();
        assert_eq!(d.whole_cells, 256);
        let big = tile_spans(512, d.working_cells, d.halo_cells);
        assert_eq!(big.len(), 3);
        assert!(big
            .iter()
            .all(|&(s, e)| (e + 16).min(512) - s.saturating_sub(16) <= 192));
        assert_eq!(tile_spans(257, d.working_cells, d.halo_cells).len(), 2);
    }
}
