//! Per-pixel features of the context-anchored costmap: the frozen encoder's latent (centred on
//! the image's mean latent, unit length per cell, bilinear at the pixel), the local mean colour
//! and the local colour spread, all at full resolution.

use candle_core::Tensor;
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::nearest_patch::encode_image;
use crate::nearest_patch::{LatentGrid, LATENT_STRIDE};
use spacer_nn::TinyAutoencoder;

/// Image pixels per latent cell at the image's own scale.
pub(crate) const OWN_STRIDE_PX: f32 = LATENT_STRIDE as f32;
use crate::{Error, Result};

/// Colour channels of the colour and spread blocks.
const RGB: usize = 3;
/// Added to the brightness before the chromaticity divides by it, so that near-black pixels
/// do not get arbitrary chromaticities.
const CHROMA_FLOOR: f32 = 0.05;

/// Which features each pixel gets, and their windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureConfig {
    /// Further scales the image is encoded at, each giving one more latent block (0.5: the
    /// image at half size, so each latent sees twice the context; 2: twice the detail).
    #[serde(default)]
    pub extra_latent_scales: Vec<f32>,
    /// Extra scales that shrink as the image grows ([`ExtraScalesBySide`]); `None` (and a
    /// config without the field): the extra scales as they are at every size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extra_scales_by_side: Option<ExtraScalesBySide>,
    /// Half-width of the box over which the colour block averages RGB (0: the pixel itself).
    pub colour_radius_px: u32,
    /// Half-width of the box over which the spread block takes each channel's standard
    /// deviation (a texture cue: grass and gravel are rough, water and road are smooth).
    pub spread_radius_px: u32,
    /// A chromaticity block: the box-mean colour divided by its brightness, which a shadow or
    /// a change of exposure leaves nearly unchanged.
    #[serde(default)]
    pub chroma: bool,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            extra_latent_scales: Vec::new(),
            extra_scales_by_side: None,
            colour_radius_px: 1,
            spread_radius_px: 3,
            chroma: false,
        }
    }
}

/// How the extra scales follow the image's size: an image whose longest side is above
/// `reference_px` is encoded at each extra scale times `reference_px / side`, so that its
/// coarse blocks see as much of the image as at the reference size, down to the factor of a
/// side of `up_to_px` (larger images keep that factor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtraScalesBySide {
    /// The longest side the extra scales are meant for.
    pub reference_px: u32,
    /// The longest side beyond which the scales shrink no further.
    pub up_to_px: u32,
}

impl FeatureConfig {
    /// The scales an image of `width` x `height` pixels is encoded at beside its own:
    /// [`FeatureConfig::extra_latent_scales`], scaled as [`FeatureConfig::extra_scales_by_side`]
    /// says.
    pub fn extra_scales_for(&self, width: u32, height: u32) -> Vec<f32> {
        let factor = match self.extra_scales_by_side {
            Some(by) => {
                let side = width
                    .max(height)
                    .clamp(by.reference_px, by.up_to_px.max(by.reference_px));
                by.reference_px as f32 / side as f32
            }
            None => 1.0,
        };
        self.extra_latent_scales
            .iter()
            .map(|s| s * factor)
            .collect()
    }
}

/// Where each block sits in a feature vector of `latent_blocks * latent_dim + 6` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeatureLayout {
    /// Channels of the frozen latent (32 for taef2).
    pub latent_dim: usize,
    /// Latent blocks: the image's own scale first, then each extra scale.
    pub latent_blocks: usize,
    /// Whether the chromaticity block follows the spread block.
    pub chroma: bool,
}

impl FeatureLayout {
    /// Values per pixel.
    pub fn dim(&self) -> usize {
        self.latents_end() + if self.chroma { 3 * RGB } else { 2 * RGB }
    }

    fn latents_end(&self) -> usize {
        self.latent_dim * self.latent_blocks
    }

    /// The range of latent block `i`.
    pub fn latent(&self, i: usize) -> std::ops::Range<usize> {
        i * self.latent_dim..(i + 1) * self.latent_dim
    }

    /// The range of the colour block.
    pub fn colour(&self) -> std::ops::Range<usize> {
        self.latents_end()..self.latents_end() + RGB
    }

    /// The range of the spread block.
    pub fn spread(&self) -> std::ops::Range<usize> {
        self.latents_end() + RGB..self.latents_end() + 2 * RGB
    }

    /// The range of the chromaticity block (empty without it).
    pub fn chroma(&self) -> std::ops::Range<usize> {
        let start = self.latents_end() + 2 * RGB;
        start..if self.chroma { start + RGB } else { start }
    }
}

/// One latent grid a feature block is read from.
pub(crate) struct LatentBlock<'a> {
    /// The cells.
    pub(crate) grid: &'a LatentGrid,
    /// The origin the cells are centred on.
    pub(crate) centre: &'a [f32],
    /// Image pixels per cell (8 at the image's own scale, 16 at half size).
    pub(crate) stride_px: f32,
}

/// The features of an image's pixels, [`FeatureLayout::dim`] values each, computed a block of
/// rows at a time ([`PixelFeatures::rows`]) from the unit latent cells and the image's colour
/// statistics, so that memory grows with the image's pixels only by the 6 colour values each.
#[derive(Debug, Clone)]
pub struct PixelFeatures {
    width: usize,
    height: usize,
    layout: FeatureLayout,
    blocks: Vec<UnitBlock>,
    /// Per pixel: the box-mean colour, then the colour spread (interleaved, 6 values).
    colour: Vec<f32>,
    chroma: bool,
}

/// One latent block's centred unit cells and where they sit on the image.
#[derive(Debug, Clone)]
struct UnitBlock {
    cells: Vec<f32>,
    w: usize,
    h: usize,
    stride_px: f32,
}

/// The mean of the latent cells, the origin the latent block is centred on.
pub(crate) fn latent_centre(grid: &LatentGrid) -> Vec<f32> {
    let mut centre = vec![0f64; grid.c];
    for cell in grid.data.chunks_exact(grid.c) {
        for (m, v) in centre.iter_mut().zip(cell) {
            *m += f64::from(*v);
        }
    }
    let n = (grid.w * grid.h) as f64;
    centre.into_iter().map(|m| (m / n) as f32).collect()
}

/// The features of an image whose own-scale latents are known: the extra scales of `cfg` are
/// encoded with `vae`. With `mirror`, every latent block is the mean of the image's encoding
/// and its left-right mirror's, mirrored back. Each latent block is centred on `centres` (one
/// per block, e.g. those of the image a patch file belongs to) or, without them, on the block's
/// own mean cell; the centres used are returned.
pub(crate) fn describe(
    vae: &TinyAutoencoder,
    image: &RgbImage,
    latents: &Tensor,
    cfg: &FeatureConfig,
    centres: Option<&[Vec<f32>]>,
    mirror: bool,
) -> Result<(PixelFeatures, Vec<Vec<f32>>)> {
    let mut own = LatentGrid::from_tensor(latents)?;
    if mirror {
        own.average_with(&mirrored_back(vae, image)?)?;
    }
    let mut grids = vec![(own, OWN_STRIDE_PX)];
    for scale in cfg.extra_scales_for(image.width(), image.height()) {
        let w = ((image.width() as f32 * scale).round() as u32).max(LATENT_STRIDE as u32);
        let h = ((image.height() as f32 * scale).round() as u32).max(LATENT_STRIDE as u32);
        let resized = image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle);
        let mut grid = LatentGrid::from_tensor(&encode_image(vae, &resized)?)?;
        if mirror {
            grid.average_with(&mirrored_back(vae, &resized)?)?;
        }
        let stride = OWN_STRIDE_PX * image.width() as f32 / w as f32;
        grids.push((grid, stride));
    }
    let centres: Vec<Vec<f32>> = match centres {
        Some(c) if c.len() == grids.len() => c.to_vec(),
        Some(c) => {
            return Err(Error::Input(format!(
                "{} latent centres for {} latent blocks",
                c.len(),
                grids.len()
            )))
        }
        None => grids.iter().map(|(g, _)| latent_centre(g)).collect(),
    };
    let blocks: Vec<LatentBlock<'_>> = grids
        .iter()
        .zip(&centres)
        .map(|((grid, stride_px), centre)| LatentBlock {
            grid,
            centre,
            stride_px: *stride_px,
        })
        .collect();
    let feats = PixelFeatures::compute(image, &blocks, cfg)?;
    Ok((feats, centres))
}

/// The latents of `image`'s left-right mirror, mirrored back onto the cells of `image`'s own
/// encoding. The image is first padded to whole cells the way [`encode_image`] pads it (the
/// last column repeated), so that each mirrored cell covers exactly the pixels of the cell it
/// lands on.
fn mirrored_back(vae: &TinyAutoencoder, image: &RgbImage) -> Result<LatentGrid> {
    let mut grid = LatentGrid::from_tensor(&encode_image(vae, &padded_mirror(image))?)?;
    grid.flip_columns();
    Ok(grid)
}

/// The left-right mirror of `image` padded to whole cells the way [`encode_image`] pads it:
/// the padding (the last column repeated) ends up on the left.
fn padded_mirror(image: &RgbImage) -> RgbImage {
    let (w, h) = image.dimensions();
    let padded_w = (w as usize).div_ceil(LATENT_STRIDE) * LATENT_STRIDE;
    RgbImage::from_fn(padded_w as u32, h, |x, y| {
        let src = (padded_w as u32 - 1 - x).min(w - 1);
        *image.get_pixel(src, y)
    })
}

impl PixelFeatures {
    /// The features of `image` with one latent block per entry of `blocks` (all of the same
    /// channel count; the first at the image's own scale).
    pub(crate) fn compute(
        image: &RgbImage,
        blocks: &[LatentBlock<'_>],
        cfg: &FeatureConfig,
    ) -> Result<Self> {
        let (width, height) = (image.width() as usize, image.height() as usize);
        if width == 0 || height == 0 {
            return Err(Error::Input("cannot describe an empty image".into()));
        }
        let Some(first) = blocks.first() else {
            return Err(Error::Input(
                "no latent block to describe the image with".into(),
            ));
        };
        let c = first.grid.c;
        for b in blocks {
            if b.centre.len() != c || b.grid.c != c {
                return Err(Error::Input(format!(
                    "latent blocks of {} and {} channels (centre {}) do not match",
                    c,
                    b.grid.c,
                    b.centre.len()
                )));
            }
        }
        let layout = FeatureLayout {
            latent_dim: c,
            latent_blocks: blocks.len(),
            chroma: cfg.chroma,
        };
        let colour = colour_features(image, cfg);
        let blocks = blocks
            .iter()
            .map(|b| UnitBlock {
                cells: unit_cells(b.grid, b.centre),
                w: b.grid.w,
                h: b.grid.h,
                stride_px: b.stride_px,
            })
            .collect();
        Ok(Self {
            width,
            height,
            layout,
            blocks,
            colour,
            chroma: cfg.chroma,
        })
    }

    /// The features of the pixels of rows `y0..y1`, row-major.
    pub fn rows(&self, y0: usize, y1: usize) -> Vec<f32> {
        self.rect(0, y0, self.width, y1.min(self.height).saturating_sub(y0))
    }

    /// The features of the pixels of a rectangle (inside the image), row-major. Rows are
    /// filled in parallel; each value is summed in the same order whatever the split, so the
    /// result does not depend on the number of threads.
    pub(crate) fn rect(&self, x: usize, y: usize, width: usize, height: usize) -> Vec<f32> {
        let dim = self.layout.dim();
        let mut data = vec![0f32; width * height * dim];
        if width == 0 {
            return data;
        }
        let axes: Vec<Vec<_>> = self
            .blocks
            .iter()
            .map(|block| {
                (x..x + width)
                    .map(|xx| cell_coord(xx, block.w, block.stride_px))
                    .collect()
            })
            .collect();
        data.par_chunks_mut(width * dim)
            .enumerate()
            .for_each(|(row, out)| self.fill_row(out, &axes, x, y + row));
        data
    }

    /// The features of the pixels `x..` of image row `y` into `data` (one row of a rectangle,
    /// zeroed), with `axes[b]` the cells each pixel lies between in latent block `b`.
    fn fill_row(&self, data: &mut [f32], axes: &[Vec<(usize, usize, f32)>], x: usize, y: usize) {
        let dim = self.layout.dim();
        let c = self.layout.latent_dim;
        for (b, (block, axis_x)) in self.blocks.iter().zip(axes).enumerate() {
            let off = self.layout.latent(b).start;
            let (y0, y1, fy) = cell_coord(y, block.h, block.stride_px);
            for (col, &(x0, x1, fx)) in axis_x.iter().enumerate() {
                let out = &mut data[col * dim + off..col * dim + off + c];
                let corners = [
                    (y0 * block.w + x0, (1.0 - fx) * (1.0 - fy)),
                    (y0 * block.w + x1, fx * (1.0 - fy)),
                    (y1 * block.w + x0, (1.0 - fx) * fy),
                    (y1 * block.w + x1, fx * fy),
                ];
                for (cell, wgt) in corners {
                    if wgt == 0.0 {
                        continue;
                    }
                    let from = &block.cells[cell * c..(cell + 1) * c];
                    for (o, v) in out.iter_mut().zip(from) {
                        *o += wgt * v;
                    }
                }
            }
        }
        let (colour, chroma) = (self.layout.colour().start, self.layout.chroma().start);
        for (col, out) in data.chunks_exact_mut(dim).enumerate() {
            let src = (y * self.width + x + col) * 2 * RGB;
            out[colour..colour + 2 * RGB].copy_from_slice(&self.colour[src..src + 2 * RGB]);
            if self.chroma {
                let m = &self.colour[src..src + RGB];
                let brightness = (m[0] + m[1] + m[2]) / 3.0 + CHROMA_FLOOR;
                for ch in 0..RGB {
                    out[chroma + ch] = m[ch] / brightness / 3.0;
                }
            }
        }
    }

    /// The bytes the features hold on the heap: the latent cells and the colour statistics.
    pub(crate) fn bytes(&self) -> usize {
        let cells: usize = self.blocks.iter().map(|b| b.cells.len()).sum();
        (cells + self.colour.len()) * std::mem::size_of::<f32>()
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Where each block sits in a feature vector.
    pub fn layout(&self) -> FeatureLayout {
        self.layout
    }

    /// The features of pixel `idx` (`y * width + x`).
    pub fn pixel(&self, idx: usize) -> Vec<f32> {
        self.rect(idx % self.width, idx / self.width, 1, 1)
    }

    /// The mean feature over a pixel rectangle, clipped to the image (at least one pixel).
    pub fn rect_mean(&self, x: usize, y: usize, width: usize, height: usize) -> Vec<f32> {
        mean_rows(&self.rect_clipped(x, y, width, height), self.layout.dim())
    }

    /// The features of a pixel rectangle clipped to the image (at least one pixel), row-major.
    pub(crate) fn rect_clipped(&self, x: usize, y: usize, width: usize, height: usize) -> Vec<f32> {
        let x0 = x.min(self.width - 1);
        let y0 = y.min(self.height - 1);
        let x1 = (x + width).clamp(x0 + 1, self.width);
        let y1 = (y + height).clamp(y0 + 1, self.height);
        self.rect(x0, y0, x1 - x0, y1 - y0)
    }
}

/// The features of an image already multiplied by a metric `W` `(out, dim)`: `W f(x)` for
/// every pixel, a block of rows at a time, without building `f(x)`.
///
/// `f(x)` is linear in the latent cells it interpolates and in the pixel's colour values, so
/// `W f(x)` is the same interpolation of the cells multiplied by their block of `W` (done once
/// per cell, and cells are 64 to 1,024 times fewer than pixels) plus `W`'s colour columns times
/// the colour values. That is about a fifth of the work of building `f(x)` and multiplying it,
/// equal up to the order of the sums.
pub(crate) struct EmbeddedFeatures<'a> {
    feats: &'a PixelFeatures,
    /// Per latent block: its cells times that block's columns of `W`, `(cells, out)`.
    cells: Vec<Vec<f32>>,
    /// `W`'s columns of the colour, spread and chroma blocks, `(values, out)` (transposed).
    colour_columns: Vec<f32>,
    out: usize,
    /// Per latent block: the cells each image column lies between, and where.
    axes: Vec<Vec<(usize, usize, f32)>>,
}

impl PixelFeatures {
    /// The features multiplied by `metric` `(out, dim)` ([`EmbeddedFeatures`]).
    pub(crate) fn embedded(&self, metric: &Tensor) -> Result<EmbeddedFeatures<'_>> {
        let dim = self.layout.dim();
        let (out, d) = metric.dims2()?;
        if d != dim {
            return Err(Error::Input(format!(
                "a metric over {d} values for features of {dim}"
            )));
        }
        let c = self.layout.latent_dim;
        let mut cells = Vec::with_capacity(self.blocks.len());
        for (b, block) in self.blocks.iter().enumerate() {
            let n = block.cells.len() / c;
            let x = Tensor::from_slice(&block.cells, (n, c), metric.device())?;
            let wb = metric.narrow(1, self.layout.latent(b).start, c)?;
            cells.push(x.matmul(&wb.t()?)?.flatten_all()?.to_vec1::<f32>()?);
        }
        let start = self.layout.colour().start;
        let colour_columns = metric
            .narrow(1, start, dim - start)?
            .t()?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let axes = self
            .blocks
            .iter()
            .map(|block| {
                (0..self.width)
                    .map(|x| cell_coord(x, block.w, block.stride_px))
                    .collect()
            })
            .collect();
        Ok(EmbeddedFeatures {
            feats: self,
            cells,
            colour_columns,
            out,
            axes,
        })
    }
}

impl EmbeddedFeatures<'_> {
    /// `W f(x)` for the pixels of rows `y0..y1`, row-major, `out` values each. Rows are filled
    /// in parallel, each in the same order whatever the split.
    pub(crate) fn rows(&self, y0: usize, y1: usize) -> Vec<f32> {
        let f = self.feats;
        let (width, out) = (f.width, self.out);
        let y1 = y1.min(f.height);
        let mut data = vec![0f32; width * y1.saturating_sub(y0) * out];
        if width == 0 || y1 <= y0 {
            return data;
        }
        #[cfg(target_arch = "x86_64")]
        let simd = std::arch::is_x86_feature_detected!("avx512f");
        data.par_chunks_mut(width * out)
            .enumerate()
            .for_each(|(row, buf)| {
                #[cfg(target_arch = "x86_64")]
                if simd {
                    // SAFETY: the CPU has AVX-512F (checked above).
                    unsafe { self.fill_row_avx512(buf, y0 + row) };
                    return;
                }
                self.fill_row(buf, y0 + row)
            });
        data
    }

    /// [`Self::fill_row`] compiled for AVX-512: its loops are elementwise, so the wider vectors
    /// give the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn fill_row_avx512(&self, data: &mut [f32], y: usize) {
        self.fill_row(data, y)
    }

    #[inline(always)]
    fn fill_row(&self, data: &mut [f32], y: usize) {
        let f = self.feats;
        let out = self.out;
        for ((block, cells), axis_x) in f.blocks.iter().zip(&self.cells).zip(&self.axes) {
            // The block's cells blended between the two cell rows around this pixel row.
            let (r0, r1, fy) = cell_coord(y, block.h, block.stride_px);
            let mut blended = vec![0f32; block.w * out];
            for (xc, b) in blended.chunks_exact_mut(out).enumerate() {
                let a = &cells[(r0 * block.w + xc) * out..][..out];
                let c = &cells[(r1 * block.w + xc) * out..][..out];
                for ((v, p), q) in b.iter_mut().zip(a).zip(c) {
                    *v = (1.0 - fy) * p + fy * q;
                }
            }
            for (px, &(x0, x1, fx)) in data.chunks_exact_mut(out).zip(axis_x) {
                let a = &blended[x0 * out..][..out];
                let b = &blended[x1 * out..][..out];
                for ((v, p), q) in px.iter_mut().zip(a).zip(b) {
                    *v += (1.0 - fx) * p + fx * q;
                }
            }
        }
        let values = self.colour_columns.len() / out;
        let mut colour = [0f32; 3 * RGB];
        for (x, px) in data.chunks_exact_mut(out).enumerate() {
            let src = (y * f.width + x) * 2 * RGB;
            colour[..2 * RGB].copy_from_slice(&f.colour[src..src + 2 * RGB]);
            if f.chroma {
                let m = &f.colour[src..src + RGB];
                let brightness = (m[0] + m[1] + m[2]) / 3.0 + CHROMA_FLOOR;
                for ch in 0..RGB {
                    colour[2 * RGB + ch] = m[ch] / brightness / 3.0;
                }
            }
            for (k, &v) in colour[..values].iter().enumerate() {
                let col = &self.colour_columns[k * out..][..out];
                for (o, w) in px.iter_mut().zip(col) {
                    *o += v * w;
                }
            }
        }
    }
}

/// The mean of the rows of `data` (`dim` values each), summed in f64 in row order.
pub(crate) fn mean_rows(data: &[f32], dim: usize) -> Vec<f32> {
    let mut sum = vec![0f64; dim];
    for row in data.chunks_exact(dim) {
        for (s, v) in sum.iter_mut().zip(row) {
            *s += f64::from(*v);
        }
    }
    let n = (data.len() / dim).max(1) as f64;
    sum.into_iter().map(|s| (s / n) as f32).collect()
}

/// Each latent cell minus `centre`, scaled to unit length (a zero cell stays zero).
fn unit_cells(grid: &LatentGrid, centre: &[f32]) -> Vec<f32> {
    let mut cells = grid.data.clone();
    for cell in cells.chunks_exact_mut(grid.c) {
        for (v, m) in cell.iter_mut().zip(centre) {
            *v -= m;
        }
        let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 1e-12 {
            cell.iter_mut().for_each(|v| *v /= norm);
        }
    }
    cells
}

/// The two cells a pixel coordinate lies between (cell centres at `stride (i + 1/2) - 1/2`)
/// and the weight of the second; beyond the outermost centres the edge cell is used.
fn cell_coord(p: usize, n: usize, stride: f32) -> (usize, usize, f32) {
    let u = ((p as f32 + 0.5) / stride - 0.5).clamp(0.0, (n - 1) as f32);
    let i0 = u.floor() as usize;
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, u - i0 as f32)
}

/// Rows of the image the colour features are computed for at a time.
const COLOUR_STRIP_ROWS: usize = 256;

/// The colour block of every pixel: the box-mean RGB over `colour_radius_px` and the RGB
/// standard deviation over `spread_radius_px`, six values per pixel, row-major.
///
/// Computed a strip of rows at a time, each with the rows its boxes reach above and below, so
/// that the working memory is one strip's whatever the image's height. The box sums are f64
/// prefix sums of f32 values, exact at these magnitudes, so a strip gives the values the whole
/// image would (the tests check it bit for bit).
fn colour_features(image: &RgbImage, cfg: &FeatureConfig) -> Vec<f32> {
    let (width, height) = (image.width() as usize, image.height() as usize);
    let reach = cfg.colour_radius_px.max(cfg.spread_radius_px) as usize;
    let raw = image.as_raw();
    let mut colour = Vec::with_capacity(width * height * 2 * RGB);
    for y0 in (0..height).step_by(COLOUR_STRIP_ROWS) {
        let y1 = (y0 + COLOUR_STRIP_ROWS).min(height);
        let (a0, a1) = (y0.saturating_sub(reach), (y1 + reach).min(height));
        let rows = a1 - a0;
        let rgb: Vec<f32> = raw[a0 * width * RGB..a1 * width * RGB]
            .iter()
            .map(|&v| f32::from(v) / 255.0)
            .collect();
        let mean = box_mean(&rgb, width, rows, cfg.colour_radius_px as usize);
        let spread_mean = box_mean(&rgb, width, rows, cfg.spread_radius_px as usize);
        let squares: Vec<f32> = rgb.iter().map(|v| v * v).collect();
        let spread_sq = box_mean(&squares, width, rows, cfg.spread_radius_px as usize);
        for p in (y0 - a0) * width..(y1 - a0) * width {
            let i = p * RGB;
            colour.extend_from_slice(&mean[i..i + RGB]);
            for ch in i..i + RGB {
                colour.push(
                    (spread_sq[ch] - spread_mean[ch] * spread_mean[ch])
                        .max(0.0)
                        .sqrt(),
                );
            }
        }
    }
    colour
}

/// The mean of each channel of an interleaved `width x height x 3` image over a
/// `(2 r + 1)^2` box, clipped at the borders (separable running sums in f64).
pub(crate) fn box_mean(values: &[f32], width: usize, height: usize, radius: usize) -> Vec<f32> {
    if radius == 0 {
        return values.to_vec();
    }
    let mut rows = vec![0f32; values.len()];
    let mut line = vec![0f64; (width + 1) * RGB];
    for y in 0..height {
        let row = &values[y * width * RGB..(y + 1) * width * RGB];
        for x in 0..width {
            for ch in 0..RGB {
                line[(x + 1) * RGB + ch] = line[x * RGB + ch] + f64::from(row[x * RGB + ch]);
            }
        }
        for x in 0..width {
            let lo = x.saturating_sub(radius);
            let hi = (x + radius + 1).min(width);
            for ch in 0..RGB {
                let s = line[hi * RGB + ch] - line[lo * RGB + ch];
                rows[(y * width + x) * RGB + ch] = (s / (hi - lo) as f64) as f32;
            }
        }
    }
    let mut out = vec![0f32; values.len()];
    let mut col = vec![0f64; (height + 1) * RGB];
    for x in 0..width {
        for y in 0..height {
            for ch in 0..RGB {
                col[(y + 1) * RGB + ch] =
                    col[y * RGB + ch] + f64::from(rows[(y * width + x) * RGB + ch]);
            }
        }
        for y in 0..height {
            let lo = y.saturating_sub(radius);
            let hi = (y + radius + 1).min(height);
            for ch in 0..RGB {
                let s = col[hi * RGB + ch] - col[lo * RGB + ch];
                out[(y * width + x) * RGB + ch] = (s / (hi - lo) as f64) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_features_in_strips_equal_the_whole_image_bit_for_bit() {
        let (w, h) = (37usize, 2 * COLOUR_STRIP_ROWS + 41);
        let image = RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let v = (x * 7919 + y * 104_729 + x * y * 31) as u8;
            image::Rgb([v, v.wrapping_mul(3), v.wrapping_add(101)])
        });
        let cfg = FeatureConfig::default();
        let rgb: Vec<f32> = image
            .as_raw()
            .iter()
            .map(|&v| f32::from(v) / 255.0)
            .collect();
        let mean = box_mean(&rgb, w, h, cfg.colour_radius_px as usize);
        let spread_mean = box_mean(&rgb, w, h, cfg.spread_radius_px as usize);
        let squares: Vec<f32> = rgb.iter().map(|v| v * v).collect();
        let spread_sq = box_mean(&squares, w, h, cfg.spread_radius_px as usize);
        let mut whole = Vec::new();
        for p in 0..w * h {
            let i = p * RGB;
            whole.extend_from_slice(&mean[i..i + RGB]);
            for ch in i..i + RGB {
                whole.push(
                    (spread_sq[ch] - spread_mean[ch] * spread_mean[ch])
                        .max(0.0)
                        .sqrt(),
                );
            }
        }
        let strips = colour_features(&image, &cfg);
        assert_eq!(strips.len(), whole.len());
        assert!(strips
            .iter()
            .zip(&whole)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn embedded_features_equal_the_features_times_the_metric() {
        let (w, h, c) = (29usize, 23usize, 4usize);
        let image = RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let v = (x * 7919 + y * 104_729 + x * y * 31) as u8;
            image::Rgb([v, v.wrapping_mul(3), v.wrapping_add(101)])
        });
        let grid = |gw: usize, gh: usize, seed: usize| LatentGrid {
            w: gw,
            h: gh,
            c,
            data: (0..gw * gh * c)
                .map(|i| (((i + seed) * 2_654_435_761) % 1000) as f32 / 500.0 - 1.0)
                .collect(),
        };
        let (g0, g1) = (grid(4, 3, 1), grid(2, 2, 7));
        let centres = [vec![0.1f32; c], vec![-0.2f32; c]];
        for chroma in [false, true] {
            let cfg = FeatureConfig {
                chroma,
                ..FeatureConfig::default()
            };
            let blocks = [
                LatentBlock {
                    grid: &g0,
                    centre: &centres[0],
                    stride_px: 8.0,
                },
                LatentBlock {
                    grid: &g1,
                    centre: &centres[1],
                    stride_px: 16.0,
                },
            ];
            let feats = PixelFeatures::compute(&image, &blocks, &cfg).expect("features");
            let dim = feats.layout().dim();
            let out = 5;
            let metric: Vec<f32> = (0..out * dim)
                .map(|i| ((i * 40_503) % 997) as f32 / 997.0 - 0.5)
                .collect();
            let metric =
                Tensor::from_vec(metric, (out, dim), &candle_core::Device::Cpu).expect("metric");
            let (y0, y1) = (3, 17);
            let x = Tensor::from_vec(
                feats.rows(y0, y1),
                ((y1 - y0) * w, dim),
                &candle_core::Device::Cpu,
            )
            .expect("rows");
            let want = x
                .matmul(&metric.t().expect("t"))
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("product");
            let got = feats.embedded(&metric).expect("embedded").rows(y0, y1);
            assert_eq!(got.len(), want.len());
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-5, "chroma {chroma}: differs by {worst}");
        }
        let wrong = Tensor::zeros((2, 3), candle_core::DType::F32, &candle_core::Device::Cpu)
            .expect("zeros");
        let feats = PixelFeatures::compute(
            &image,
            &[LatentBlock {
                grid: &g0,
                centre: &centres[0],
                stride_px: 8.0,
            }],
            &FeatureConfig::default(),
        )
        .expect("features");
        assert!(feats.embedded(&wrong).is_err());
    }

    #[test]
    fn extra_scales_shrink_with_the_side_between_the_reference_and_its_limit() {
        let mut cfg = FeatureConfig {
            extra_latent_scales: vec![0.5, 0.25],
            ..FeatureConfig::default()
        };
        assert_eq!(cfg.extra_scales_for(1024, 544), vec![0.5, 0.25]);
        cfg.extra_scales_by_side = Some(ExtraScalesBySide {
            reference_px: 256,
            up_to_px: 1024,
        });
        assert_eq!(cfg.extra_scales_for(192, 102), vec![0.5, 0.25]);
        assert_eq!(cfg.extra_scales_for(256, 256), vec![0.5, 0.25]);
        // The longest side counts, whichever it is.
        assert_eq!(cfg.extra_scales_for(272, 512), vec![0.25, 0.125]);
        assert_eq!(cfg.extra_scales_for(1024, 544), vec![0.125, 0.0625]);
        // Beyond the limit the scales stay at the limit's.
        assert_eq!(cfg.extra_scales_for(4096, 4096), vec![0.125, 0.0625]);
    }

    #[test]
    fn the_padded_mirror_puts_each_cell_over_the_pixels_of_the_cell_it_mirrors() {
        // 13 columns pad to 16: the mirror's first 3 columns are the padding (the last
        // column), then the image's columns from the last to the first.
        let image = RgbImage::from_fn(13, 2, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let m = padded_mirror(&image);
        assert_eq!(m.dimensions(), (16, 2));
        for y in 0..2 {
            for x in 0..16 {
                let want = if x < 3 { 12 } else { 15 - x };
                assert_eq!(m.get_pixel(x, y).0, [want as u8, y as u8, 7], "({x}, {y})");
            }
        }
        // The padded image's cell j (pixels 8j..8j+8, the padding repeating column 12) is the
        // mirror's cell 1 - j, read backwards.
        for j in 0..2u32 {
            for k in 0..8u32 {
                let padded = (8 * j + k).min(12);
                assert_eq!(m.get_pixel(8 * (1 - j) + 7 - k, 0).0[0], padded as u8);
            }
        }
        // A width of whole cells is mirrored as it is.
        let whole = RgbImage::from_fn(16, 1, |x, _| image::Rgb([x as u8, 0, 0]));
        assert_eq!(
            padded_mirror(&whole),
            image::imageops::flip_horizontal(&whole)
        );
    }

    #[test]
    fn box_mean_keeps_constants_and_averages_neighbours() {
        let flat = vec![0.25f32; 5 * 4 * RGB];
        assert!(box_mean(&flat, 5, 4, 2)
            .iter()
            .all(|v| (v - 0.25).abs() < 1e-6));
        // One bright pixel in the middle of a 3x3 image: a radius-1 box sees it everywhere.
        let mut spot = vec![0f32; 3 * 3 * RGB];
        spot[4 * RGB] = 9.0;
        let m = box_mean(&spot, 3, 3, 1);
        assert!((m[4 * RGB] - 1.0).abs() < 1e-6, "centre: 9 over 9 pixels");
        assert!(
            (m[0] - 9.0 / 4.0).abs() < 1e-6,
            "corner: 9 over its 4-pixel box"
        );
        assert_eq!(m[1], 0.0, "other channels stay dark");
    }

    #[test]
    fn features_separate_two_colours_and_rects_average_them() {
        // Left half red, right half blue, on a 16x8 image with a 2x1 latent grid.
        let image = RgbImage::from_fn(16, 8, |x, _| {
            if x < 8 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([0, 0, 255])
            }
        });
        let grid = LatentGrid {
            w: 2,
            h: 1,
            c: 2,
            data: vec![1.0, 0.0, 0.0, 1.0],
        };
        let centre = latent_centre(&grid);
        assert_eq!(centre, vec![0.5, 0.5]);
        let cfg = FeatureConfig {
            colour_radius_px: 0,
            spread_radius_px: 1,
            ..FeatureConfig::default()
        };
        let block = LatentBlock {
            grid: &grid,
            centre: &centre,
            stride_px: OWN_STRIDE_PX,
        };
        let f = PixelFeatures::compute(&image, &[block], &cfg).expect("features");
        let layout = f.layout();
        assert_eq!(layout.dim(), 8);
        let left = f.pixel(0);
        let right = f.pixel(15);
        assert_eq!(&left[layout.colour()], &[1.0, 0.0, 0.0]);
        assert_eq!(&right[layout.colour()], &[0.0, 0.0, 1.0]);
        // Centred latents point in opposite directions, at unit length.
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!((left[0] - s).abs() < 1e-6 && (left[1] + s).abs() < 1e-6);
        assert!((right[0] + s).abs() < 1e-6 && (right[1] - s).abs() < 1e-6);
        // Flat regions have no spread; the border between them has some.
        assert!(left[layout.spread()].iter().all(|v| v.abs() < 1e-6));
        assert!(f.pixel(7)[layout.spread()][0] > 0.1);
        let whole = f.rect_mean(0, 0, 16, 8);
        assert!((whole[layout.colour()][0] - 0.5).abs() < 1e-6);
    }
}
