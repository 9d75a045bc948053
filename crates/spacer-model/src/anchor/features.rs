//! Per-pixel features of the context-anchored costmap: the frozen encoder's latent (centred on
//! the image's mean latent, unit length per cell, bilinear at the pixel), the local mean colour
//! and the local colour spread, all at full resolution.

use candle_core::Tensor;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::autoencoder::TinyAutoencoder;
use crate::nearest_patch::encode_image;
use crate::nearest_patch::{LatentGrid, LATENT_STRIDE};

/// Image pixels per latent cell at the image's own scale.
pub(crate) const OWN_STRIDE_PX: f32 = LATENT_STRIDE as f32;
use crate::{Error, Result};

/// Colour channels of the colour and spread blocks.
const RGB: usize = 3;

/// Which features each pixel gets, and their windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureConfig {
    /// Further scales the image is encoded at, each giving one more latent block (0.5: the
    /// image at half size, so each latent sees twice the context; 2: twice the detail).
    #[serde(default)]
    pub extra_latent_scales: Vec<f32>,
    /// Half-width of the box over which the colour block averages RGB (0: the pixel itself).
    pub colour_radius_px: u32,
    /// Half-width of the box over which the spread block takes each channel's standard
    /// deviation (a texture cue: grass and gravel are rough, water and road are smooth).
    pub spread_radius_px: u32,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            extra_latent_scales: Vec::new(),
            colour_radius_px: 1,
            spread_radius_px: 3,
        }
    }
}

/// Where each block sits in a feature vector of `latent_blocks * latent_dim + 6` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeatureLayout {
    /// Channels of the frozen latent (32 for taef2).
    pub latent_dim: usize,
    /// Latent blocks: the image's own scale first, then each extra scale.
    pub latent_blocks: usize,
}

impl FeatureLayout {
    /// Values per pixel.
    pub fn dim(&self) -> usize {
        self.latents_end() + 2 * RGB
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

/// The features of every pixel of an image, row-major, [`FeatureLayout::dim`] values each.
#[derive(Debug, Clone)]
pub struct PixelFeatures {
    width: usize,
    height: usize,
    layout: FeatureLayout,
    data: Vec<f32>,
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
/// encoded with `vae`. Each latent block is centred on `centres` (one per block, e.g. those of
/// the image a patch file belongs to) or, without them, on the block's own mean cell; the
/// centres used are returned.
pub(crate) fn describe(
    vae: &TinyAutoencoder,
    image: &RgbImage,
    latents: &Tensor,
    cfg: &FeatureConfig,
    centres: Option<&[Vec<f32>]>,
) -> Result<(PixelFeatures, Vec<Vec<f32>>)> {
    let mut grids = vec![(LatentGrid::from_tensor(latents)?, OWN_STRIDE_PX)];
    for &scale in &cfg.extra_latent_scales {
        let w = ((image.width() as f32 * scale).round() as u32).max(LATENT_STRIDE as u32);
        let h = ((image.height() as f32 * scale).round() as u32).max(LATENT_STRIDE as u32);
        let resized = image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle);
        let z = encode_image(vae, &resized)?;
        let stride = OWN_STRIDE_PX * image.width() as f32 / w as f32;
        grids.push((LatentGrid::from_tensor(&z)?, stride));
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
        };
        let dim = layout.dim();
        let rgb: Vec<f32> = image
            .as_raw()
            .iter()
            .map(|&v| f32::from(v) / 255.0)
            .collect();
        let mean = box_mean(&rgb, width, height, cfg.colour_radius_px as usize);
        let spread_mean = box_mean(&rgb, width, height, cfg.spread_radius_px as usize);
        let squares: Vec<f32> = rgb.iter().map(|v| v * v).collect();
        let spread_sq = box_mean(&squares, width, height, cfg.spread_radius_px as usize);

        let mut data = vec![0f32; width * height * dim];
        for (b, block) in blocks.iter().enumerate() {
            let grid = block.grid;
            let cells = unit_cells(grid, block.centre);
            let off = layout.latent(b).start;
            let axis_x: Vec<_> = (0..width)
                .map(|x| cell_coord(x, grid.w, block.stride_px))
                .collect();
            for y in 0..height {
                let (y0, y1, fy) = cell_coord(y, grid.h, block.stride_px);
                for (x, &(x0, x1, fx)) in axis_x.iter().enumerate() {
                    let p = y * width + x;
                    let out = &mut data[p * dim + off..p * dim + off + c];
                    let corners = [
                        (y0 * grid.w + x0, (1.0 - fx) * (1.0 - fy)),
                        (y0 * grid.w + x1, fx * (1.0 - fy)),
                        (y1 * grid.w + x0, (1.0 - fx) * fy),
                        (y1 * grid.w + x1, fx * fy),
                    ];
                    for (cell, wgt) in corners {
                        if wgt == 0.0 {
                            continue;
                        }
                        for (o, v) in out.iter_mut().zip(&cells[cell * c..(cell + 1) * c]) {
                            *o += wgt * v;
                        }
                    }
                }
            }
        }
        let (colour, spread) = (layout.colour().start, layout.spread().start);
        for p in 0..width * height {
            let out = &mut data[p * dim..(p + 1) * dim];
            for ch in 0..RGB {
                let i = p * RGB + ch;
                out[colour + ch] = mean[i];
                let var = (spread_sq[i] - spread_mean[i] * spread_mean[i]).max(0.0);
                out[spread + ch] = var.sqrt();
            }
        }
        Ok(Self {
            width,
            height,
            layout,
            data,
        })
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

    /// All features, row-major, [`FeatureLayout::dim`] values per pixel.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The features of pixel `idx` (`y * width + x`).
    pub fn pixel(&self, idx: usize) -> &[f32] {
        let dim = self.layout.dim();
        &self.data[idx * dim..(idx + 1) * dim]
    }

    /// The mean feature over a pixel rectangle, clipped to the image (at least one pixel).
    pub fn rect_mean(&self, x: usize, y: usize, width: usize, height: usize) -> Vec<f32> {
        let x0 = x.min(self.width - 1);
        let y0 = y.min(self.height - 1);
        let x1 = (x + width).clamp(x0 + 1, self.width);
        let y1 = (y + height).clamp(y0 + 1, self.height);
        let dim = self.layout.dim();
        let mut sum = vec![0f64; dim];
        for yy in y0..y1 {
            for xx in x0..x1 {
                for (s, v) in sum.iter_mut().zip(self.pixel(yy * self.width + xx)) {
                    *s += f64::from(*v);
                }
            }
        }
        let n = ((x1 - x0) * (y1 - y0)) as f64;
        sum.into_iter().map(|s| (s / n) as f32).collect()
    }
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
            extra_latent_scales: Vec::new(),
            colour_radius_px: 0,
            spread_radius_px: 1,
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
