//! Training-free nearest-patch costmap: every latent cell takes the Bradley-Terry cost of the
//! context patch whose mean frozen-encoder latent is most similar (cosine) to it.
//!
//! The baseline of the evaluation (and a fallback for the CLI when no checkpoint exists). It uses
//! the same frozen encoder as SPACER but learns nothing:
//! 1. The context's terrains get costs from spacer-prefs' context-level inverse
//!    ([`spacer_prefs::infer_costs`], least squares), each linked group's cheapest terrain at 0
//!    so that the gaps are the ones the strengths ask for (a group wider than 1 scaled to end at
//!    1). A side without a terrain id is its own terrain (identical patches share one).
//! 2. Each patch is described by the mean of its latent cells: for a [`Patch::Rect`] the cells of
//!    the image's own latents that the rectangle overlaps (so the patch is seen in context, not
//!    encoded as a tiny crop whose borders would dominate), for a [`Patch::File`] the mean of the
//!    file's latents.
//! 3. Each latent cell of the image takes the cost of the patch of highest cosine similarity
//!    (ties to the earlier patch), and the cell grid is upsampled bilinearly (cell centres) to
//!    the image size.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use image::RgbImage;
use spacer_prefs::{
    infer_costs, BradleyTerry, InferenceConfig, Patch, PreferenceContext, ScaledPreference,
};

use crate::error::{Error, Result};
use crate::Costmap;
use spacer_nn::TinyAutoencoder;

/// The stride of the frozen encoder: one latent cell per 8x8 pixels.
pub(crate) const LATENT_STRIDE: usize = 8;

/// The nearest-patch costmap of `image` under `context`, at the image's size.
///
/// Errors when the context is invalid for this image (see [`PreferenceContext::validate`]), a
/// file patch cannot be read, or the encoder fails.
pub fn nearest_patch_costmap(
    vae: &TinyAutoencoder,
    image: &RgbImage,
    context: &PreferenceContext,
    bt: &BradleyTerry,
) -> Result<Costmap> {
    context.validate(Some(image.dimensions()))?;
    let prepared = NearestPatchPrepared::new(vae, image)?;
    nearest_patch_costmap_prepared(vae, &prepared, context, bt)
}

/// [`nearest_patch_costmap`] for an image whose latents `(1, h8, w8, c)` are already computed
/// (the evaluation encodes each image once for several methods). `image_size` is the image's
/// `(width, height)` in pixels; the latents must cover it (`h8 = ceil(height / 8)`, same for
/// the width).
pub fn nearest_patch_costmap_from_latents(
    vae: &TinyAutoencoder,
    latents: &Tensor,
    image_size: (u32, u32),
    context: &PreferenceContext,
    bt: &BradleyTerry,
) -> Result<Costmap> {
    context.validate(Some(image_size))?;
    let prepared = NearestPatchPrepared::from_latents(latents, image_size)?;
    nearest_patch_costmap_prepared(vae, &prepared, context, bt)
}

/// The image-only work of the nearest-patch costmap: the image's frozen latents (32 values per
/// 8 x 8 pixels). [`nearest_patch_costmap_prepared`] turns it and a context into a costmap, bit
/// for bit the one [`nearest_patch_costmap`] makes, without running the encoder.
pub struct NearestPatchPrepared {
    width: u32,
    height: u32,
    grid: LatentGrid,
}

impl std::fmt::Debug for NearestPatchPrepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NearestPatchPrepared")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("cells", &(self.grid.w, self.grid.h, self.grid.c))
            .finish()
    }
}

impl NearestPatchPrepared {
    /// Encodes `image` with the frozen encoder.
    pub fn new(vae: &TinyAutoencoder, image: &RgbImage) -> Result<Self> {
        let latents = encode_image(vae, image)?;
        Self::from_latents(&latents, image.dimensions())
    }

    /// The prepared work of an image of `image_size` `(width, height)` pixels whose latents
    /// `(1, h8, w8, c)` are known; they must cover it.
    pub fn from_latents(latents: &Tensor, image_size: (u32, u32)) -> Result<Self> {
        let grid = LatentGrid::covering(latents, image_size)?;
        Ok(Self {
            width: image_size.0,
            height: image_size.1,
            grid,
        })
    }

    /// The image's `(width, height)` in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The bytes it holds on the heap.
    pub fn bytes(&self) -> usize {
        self.grid.data.len() * std::mem::size_of::<f32>()
    }
}

/// The nearest-patch costmap of a prepared image under `context`; `vae` encodes file patches
/// only.
pub fn nearest_patch_costmap_prepared(
    vae: &TinyAutoencoder,
    prepared: &NearestPatchPrepared,
    context: &PreferenceContext,
    bt: &BradleyTerry,
) -> Result<Costmap> {
    let (width, height) = prepared.dimensions();
    context.validate(Some((width, height)))?;
    let grid = &prepared.grid;
    let PatchCosts {
        patches,
        costs: patch_cost,
    } = patch_costs(context, bt)?;

    // Mean latent of each patch, L2-normalised.
    let mut descriptors = Vec::with_capacity(patches.len());
    for patch in &patches {
        descriptors.push(normalised(grid.patch_mean(Some(vae), patch)?));
    }

    // Nearest patch per cell.
    let mut cell_cost = vec![0f32; grid.w * grid.h];
    for (cell, cost) in cell_cost.iter_mut().enumerate() {
        let v = grid.cell(cell);
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, d) in descriptors.iter().enumerate() {
            let sim = v.iter().zip(d).map(|(a, b)| a * b).sum::<f32>() / norm;
            if sim > best.0 {
                best = (sim, i);
            }
        }
        *cost = patch_cost[best.1];
    }
    let costs = upsample_latent_grid(&cell_cost, grid.w, grid.h, width as usize, height as usize);
    Costmap::new(width, height, costs)
}

/// The distinct patches of a context and the [0, 1] cost of each one's terrain: the
/// context-level inverse ([`spacer_prefs::infer_costs`], least squares) of its pairs, with the
/// gaps its strengths ask for (`context_costs`: each linked group's cheapest terrain at 0, 0
/// everywhere when every cost is equal). A side without a terrain id is its own terrain;
/// identical patches share one. What the training-free costmaps start from.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchCosts {
    /// The distinct patches, in order of first appearance.
    pub patches: Vec<Patch>,
    /// The cost of each patch's terrain.
    pub costs: Vec<f32>,
}

/// The [`PatchCosts`] of a context under `bt`.
pub fn patch_costs(context: &PreferenceContext, bt: &BradleyTerry) -> Result<PatchCosts> {
    let nodes = ContextNodes::of(context);
    let unit = context_costs(&nodes.terrain_pairs, bt)?;
    let costs = nodes
        .patch_terrain
        .iter()
        .map(|t| unit.get(t).copied().unwrap_or(0.5))
        .collect();
    Ok(PatchCosts {
        patches: nodes.patches,
        costs,
    })
}

/// What an operator should know about `context` before trusting a costmap made from it, one
/// sentence each; empty for a context whose pairs are linked and consistent.
///
/// - Pairs that no chain of pairs links form separate groups: the Bradley-Terry inverse fixes
///   each group's costs only up to its own constant, so the costmap's levels between groups
///   are arbitrary.
/// - Pairs whose orderings go round a loop (each preferring the next terrain) contradict each
///   other: their costs are a least-squares compromise that cannot order them all as asked.
///
/// Terrains are linked as the costmaps link them ([`patch_costs`]): by the terrain ids of the
/// pairs, or else by a patch used in more than one pair.
pub fn context_warnings(context: &PreferenceContext) -> Result<Vec<String>> {
    let nodes = ContextNodes::of(context);
    let estimate = infer_costs(
        &nodes.terrain_pairs,
        &BradleyTerry::default(),
        &InferenceConfig::default(),
    )?;
    let mut warnings = Vec::new();
    if estimate.components.len() > 1 {
        let groups: Vec<String> = estimate
            .components
            .iter()
            .map(|component| {
                let pairs: Vec<usize> = nodes
                    .terrain_pairs
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| {
                        p.preferred_terrain
                            .is_some_and(|t| component.binary_search(&t).is_ok())
                    })
                    .map(|(i, _)| i)
                    .collect();
                pair_list(&pairs)
            })
            .collect();
        warnings.push(format!(
            "the pairs form {} groups that no pair links ({}): costs are compared only within a \
             group, so the costmap's levels between groups are arbitrary; add a pair between \
             the groups, use one patch in two pairs, or give the clicks of one terrain the same \
             `preferred_terrain` / `other_terrain` id",
            estimate.components.len(),
            groups.join("; ")
        ));
    }
    for cycle in &estimate.cycles {
        let mut pairs = cycle.pairs.clone();
        pairs.sort_unstable();
        pairs.dedup();
        if let [pair] = pairs[..] {
            warnings.push(format!(
                "pair {pair} prefers a terrain to itself (both sides have one terrain id), \
                 which no costs can meet; check its terrain ids"
            ));
            continue;
        }
        warnings.push(format!(
            "{} contradict each other (each prefers the next terrain round a loop): their costs \
             are a least-squares compromise that cannot order them all as asked; check which \
             side of each is preferred",
            pair_list(&pairs)
        ));
    }
    Ok(warnings)
}

/// "pair 3" or "pairs 0, 2, 5" (indices into the context).
fn pair_list(pairs: &[usize]) -> String {
    let list: Vec<String> = pairs.iter().map(usize::to_string).collect();
    match list.len() {
        1 => format!("pair {}", list[0]),
        _ => format!("pairs {}", list.join(", ")),
    }
}

/// The terrain nodes of a context: its distinct patches, the terrain of each, and the pairs
/// with a terrain id on both sides. A side without a terrain id is its own terrain, numbered
/// above every given id; identical patches without ids share one terrain.
pub(crate) struct ContextNodes {
    /// The distinct patches, in order of first appearance.
    pub(crate) patches: Vec<Patch>,
    /// The terrain id of each patch.
    pub(crate) patch_terrain: Vec<u32>,
    /// The context's pairs, with both terrain ids set.
    pub(crate) terrain_pairs: Vec<ScaledPreference>,
}

impl ContextNodes {
    pub(crate) fn of(context: &PreferenceContext) -> Self {
        let mut patches: Vec<Patch> = Vec::new();
        let mut patch_terrain: Vec<u32> = Vec::new();
        let mut terrain_pairs: Vec<ScaledPreference> = Vec::with_capacity(context.len());
        let mut next_free = context
            .iter()
            .flat_map(|p| [p.preferred_terrain, p.other_terrain])
            .flatten()
            .max()
            .map_or(0, |m| m.saturating_add(1));
        let mut terrain_of = |patch: &Patch, given: Option<u32>, patches: &mut Vec<Patch>| -> u32 {
            if let Some(i) = patches.iter().position(|p| p == patch) {
                if given.is_none() || given == Some(patch_terrain[i]) {
                    return patch_terrain[i];
                }
            }
            let t = given.unwrap_or_else(|| {
                let t = next_free;
                next_free = next_free.saturating_add(1);
                t
            });
            patches.push(patch.clone());
            patch_terrain.push(t);
            t
        };
        for pair in context.iter() {
            let a = terrain_of(&pair.preferred, pair.preferred_terrain, &mut patches);
            let b = terrain_of(&pair.other, pair.other_terrain, &mut patches);
            terrain_pairs.push(pair.clone().with_terrains(a, b));
        }
        Self {
            patches,
            patch_terrain,
            terrain_pairs,
        }
    }
}

/// The [0, 1] cost of each terrain of `pairs` (terrain ids on both sides) under `bt`: the
/// context-level inverse's costs with each linked group's cheapest terrain at 0, so that every
/// gap is the one its strength asks for, `logit((alpha + 1) / 2) / beta`. Only a group whose
/// costs span more than 1 is scaled to end at 1 ([`spacer_prefs::CostEstimate::unit_costs`]).
/// What the costmaps of a context are made from: a stronger preference is a larger gap, even
/// in a context of a single pair.
pub(crate) fn context_costs(
    pairs: &[ScaledPreference],
    bt: &BradleyTerry,
) -> Result<BTreeMap<u32, f32>> {
    let config = InferenceConfig {
        map_to_unit: true,
        ..InferenceConfig::default()
    };
    let estimate = infer_costs(pairs, bt, &config)?;
    let Some(unit) = estimate.unit_costs else {
        return Err(Error::Input(
            "the context-level inverse gave no unit costs".into(),
        ));
    };
    Ok(estimate
        .terrains
        .iter()
        .zip(unit)
        .map(|(&t, c)| (t, c as f32))
        .collect())
}

/// Min/max maps terrain costs to [0, 1] (all 0.5 when every cost is equal): the costs the
/// anchored metric is trained against.
pub(crate) fn unit_costs(terrains: &[u32], costs: &[f64]) -> BTreeMap<u32, f32> {
    let min = costs.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = costs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let range = max - min;
    terrains
        .iter()
        .zip(costs)
        .map(|(&t, &c)| {
            let u = if range > 1e-12 {
                (c - min) / range
            } else {
                0.5
            };
            (t, u as f32)
        })
        .collect()
}

pub(crate) fn normalised(mut v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 1e-12 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

/// Latents `(1, h, w, c)` copied to a row-major `h x w x c` buffer.
#[derive(Clone)]
pub(crate) struct LatentGrid {
    pub(crate) w: usize,
    pub(crate) h: usize,
    pub(crate) c: usize,
    pub(crate) data: Vec<f32>,
}

impl LatentGrid {
    pub(crate) fn from_tensor(latents: &Tensor) -> Result<Self> {
        let (b, h, w, c) = latents.dims4()?;
        if b != 1 || h == 0 || w == 0 || c == 0 {
            return Err(Error::Input(format!(
                "expected latents of shape (1, h, w, c), got {:?}",
                latents.dims()
            )));
        }
        let data = latents
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Ok(Self { w, h, c, data })
    }

    /// [`LatentGrid::from_tensor`], checked to cover an image of `(width, height)` pixels
    /// (`ceil(side / 8)` cells per axis).
    pub(crate) fn covering(latents: &Tensor, (width, height): (u32, u32)) -> Result<Self> {
        let grid = Self::from_tensor(latents)?;
        let want = (
            (width as usize).div_ceil(LATENT_STRIDE),
            (height as usize).div_ceil(LATENT_STRIDE),
        );
        if (grid.w, grid.h) != want {
            return Err(Error::Input(format!(
                "latents are {}x{} cells but an image of {width}x{height} needs {}x{}",
                grid.w, grid.h, want.0, want.1
            )));
        }
        Ok(grid)
    }

    /// The grid mirrored left-right: each row's cells in reverse order.
    pub(crate) fn flip_columns(&mut self) {
        let (w, c) = (self.w, self.c);
        for row in self.data.chunks_exact_mut(w * c) {
            for x in 0..w / 2 {
                let (a, b) = row.split_at_mut((w - 1 - x) * c);
                a[x * c..(x + 1) * c].swap_with_slice(&mut b[..c]);
            }
        }
    }

    /// Each value replaced by its mean with `other`'s, a grid of the same shape.
    pub(crate) fn average_with(&mut self, other: &Self) -> Result<()> {
        if (self.w, self.h, self.c) != (other.w, other.h, other.c) {
            return Err(Error::Input(format!(
                "cannot average latents of {}x{}x{} with {}x{}x{}",
                self.w, self.h, self.c, other.w, other.h, other.c
            )));
        }
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a = 0.5 * (*a + b);
        }
        Ok(())
    }

    pub(crate) fn cell(&self, idx: usize) -> &[f32] {
        &self.data[idx * self.c..(idx + 1) * self.c]
    }

    /// The mean latent of a patch: over the cells a rectangle overlaps, or of a file's own
    /// latents.
    /// A file patch needs the frozen encoder (`vae`).
    pub(crate) fn patch_mean(
        &self,
        vae: Option<&TinyAutoencoder>,
        patch: &Patch,
    ) -> Result<Vec<f32>> {
        match patch {
            Patch::Rect {
                x,
                y,
                width,
                height,
            } => Ok(self.rect_mean(*x as usize, *y as usize, *width as usize, *height as usize)),
            Patch::File { path } => match vae {
                Some(vae) => file_mean(vae, path),
                None => Err(Error::Input(format!(
                    "the file patch {} needs the frozen encoder to be described",
                    path.display()
                ))),
            },
        }
    }

    /// Mean over the cells that the pixel rectangle overlaps (at least one cell).
    fn rect_mean(&self, x: usize, y: usize, width: usize, height: usize) -> Vec<f32> {
        let x0 = (x / LATENT_STRIDE).min(self.w - 1);
        let y0 = (y / LATENT_STRIDE).min(self.h - 1);
        let x1 = (x + width).div_ceil(LATENT_STRIDE).clamp(x0 + 1, self.w);
        let y1 = (y + height).div_ceil(LATENT_STRIDE).clamp(y0 + 1, self.h);
        let mut mean = vec![0f32; self.c];
        for cy in y0..y1 {
            for cx in x0..x1 {
                for (m, v) in mean.iter_mut().zip(self.cell(cy * self.w + cx)) {
                    *m += v;
                }
            }
        }
        let n = ((x1 - x0) * (y1 - y0)) as f32;
        mean.iter_mut().for_each(|m| *m /= n);
        mean
    }
}

/// An image file as RGB.
pub(crate) fn read_rgb(path: &Path) -> Result<RgbImage> {
    Ok(image::open(path)
        .map_err(|source| Error::Image {
            path: path.to_path_buf(),
            source,
        })?
        .to_rgb8())
}

/// Mean latent of an image file.
fn file_mean(vae: &TinyAutoencoder, path: &Path) -> Result<Vec<f32>> {
    let img = read_rgb(path)?;
    let latents = encode_image(vae, &img)?;
    let grid = LatentGrid::from_tensor(&latents)?;
    Ok(grid.rect_mean(0, 0, grid.w * LATENT_STRIDE, grid.h * LATENT_STRIDE))
}

/// Encodes an RGB image with the frozen encoder: `(1, ceil(h/8), ceil(w/8), c)`. Sizes that are
/// not multiples of 8 are padded by repeating the last row and column. An image above 1,024
/// pixels a side is encoded in tiles built straight from the image
/// ([`spacer_nn::EncodeTiles::default`]), so that neither it nor its activations are ever whole
/// in memory.
pub fn encode_image(vae: &TinyAutoencoder, image: &RgbImage) -> Result<Tensor> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::Input("cannot encode an empty image".into()));
    }
    let (lw, lh) = (w.div_ceil(LATENT_STRIDE), h.div_ceil(LATENT_STRIDE));
    // The pixels of latent rows y0..y1 and columns x0..x1, the last row and column repeated
    // past the image's edge.
    let pixels = |(y0, y1): (usize, usize), (x0, x1): (usize, usize)| {
        let mut data =
            Vec::with_capacity((y1 - y0) * (x1 - x0) * LATENT_STRIDE * LATENT_STRIDE * 3);
        for y in y0 * LATENT_STRIDE..y1 * LATENT_STRIDE {
            for x in x0 * LATENT_STRIDE..x1 * LATENT_STRIDE {
                let p = image.get_pixel(x.min(w - 1) as u32, y.min(h - 1) as u32);
                data.extend(p.0.iter().map(|&v| f32::from(v) / 255.0));
            }
        }
        let shape = (1, (y1 - y0) * LATENT_STRIDE, (x1 - x0) * LATENT_STRIDE, 3);
        Tensor::from_vec(data, shape, &Device::Cpu)
    };
    let tiles = spacer_nn::EncodeTiles::default();
    if lw <= tiles.whole_cells && lh <= tiles.whole_cells {
        return Ok(vae.encode(&pixels((0, lh), (0, lw))?)?);
    }
    Ok(vae.encode_tiles_from((lh, lw), tiles, pixels)?)
}

/// Bilinear upsampling of a latent-cell grid `w x h` (values at cell centres, one cell per 8x8
/// pixels) to `(out_w, out_h)` pixels; pixels beyond the outermost centres take the edge value.
pub fn upsample_latent_grid(
    cells: &[f32],
    w: usize,
    h: usize,
    out_w: usize,
    out_h: usize,
) -> Vec<f32> {
    assert_eq!(cells.len(), w * h, "cell grid size mismatch");
    let stride = LATENT_STRIDE as f32;
    let coord = |p: usize, n: usize| -> (usize, usize, f32) {
        let u = ((p as f32 + 0.5) / stride - 0.5).clamp(0.0, (n - 1) as f32);
        let i0 = u.floor() as usize;
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, u - i0 as f32)
    };
    let mut out = Vec::with_capacity(out_w * out_h);
    for y in 0..out_h {
        let (y0, y1, fy) = coord(y, h);
        for x in 0..out_w {
            let (x0, x1, fx) = coord(x, w);
            let top = cells[y0 * w + x0] * (1.0 - fx) + cells[y0 * w + x1] * fx;
            let bottom = cells[y1 * w + x0] * (1.0 - fx) + cells[y1 * w + x1] * fx;
            out.push(top * (1.0 - fy) + bottom * fy);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x: u32) -> Patch {
        Patch::Rect {
            x,
            y: 0,
            width: 4,
            height: 4,
        }
    }

    /// A context of pairs `(preferred patch, other patch, strength)`, patches by their x.
    fn context(pairs: &[(u32, u32, f32)]) -> PreferenceContext {
        PreferenceContext::new(
            pairs
                .iter()
                .map(|&(a, b, s)| ScaledPreference::new(rect(a), rect(b), s))
                .collect(),
        )
        .expect("a valid context")
    }

    #[test]
    fn a_linked_consistent_context_has_no_warning() {
        // A chain through shared patches, and a redundant pair that agrees with it.
        let chain = context(&[(0, 10, 0.5), (10, 20, 0.5), (0, 20, 0.8)]);
        assert_eq!(
            context_warnings(&chain).expect("checked"),
            Vec::<String>::new()
        );
        // Distinct clicks linked by their terrain ids.
        let ids = PreferenceContext::new(vec![
            ScaledPreference::new(rect(0), rect(10), 0.5).with_terrains(1, 2),
            ScaledPreference::new(rect(30), rect(20), 0.5).with_terrains(2, 3),
        ])
        .expect("a valid context");
        assert_eq!(
            context_warnings(&ids).expect("checked"),
            Vec::<String>::new()
        );
    }

    #[test]
    fn unlinked_pairs_are_named_group_by_group() {
        // Pairs 0 and 2 share patch 10; pair 1 shares nothing.
        let warnings = context_warnings(&context(&[(0, 10, 0.5), (30, 40, 0.5), (10, 20, 0.5)]))
            .expect("checked");
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0]
                .starts_with("the pairs form 2 groups that no pair links (pairs 0, 2; pair 1)"),
            "{}",
            warnings[0]
        );
    }

    #[test]
    fn a_loop_of_orderings_names_its_pairs() {
        let warnings = context_warnings(&context(&[(0, 10, 0.5), (10, 20, 0.3), (20, 0, 0.4)]))
            .expect("checked");
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].starts_with("pairs 0, 1, 2 contradict each other"),
            "{}",
            warnings[0]
        );
        // The same terrain id on both sides of a pair.
        let same = PreferenceContext::new(vec![
            ScaledPreference::new(rect(0), rect(10), 0.5).with_terrains(1, 2),
            ScaledPreference::new(rect(20), rect(30), 0.5).with_terrains(2, 2),
        ])
        .expect("a valid context");
        let warnings = context_warnings(&same).expect("checked");
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].starts_with("pair 1 prefers a terrain to itself"),
            "{}",
            warnings[0]
        );
    }

    #[test]
    fn a_flipped_grid_reverses_each_row_of_cells_and_averages_cell_by_cell() {
        // 3 x 2 cells of 2 channels: cell (x, y) holds (10 y + x, -(10 y + x)).
        let data: Vec<f32> = (0..2)
            .flat_map(|y| (0..3).flat_map(move |x| [(10 * y + x) as f32, -((10 * y + x) as f32)]))
            .collect();
        let grid = LatentGrid {
            w: 3,
            h: 2,
            c: 2,
            data,
        };
        let mut flipped = grid.clone();
        flipped.flip_columns();
        assert_eq!(flipped.cell(0), &[2.0, -2.0]);
        assert_eq!(flipped.cell(1), &[1.0, -1.0]);
        assert_eq!(flipped.cell(5), &[10.0, -10.0]);
        let mut mean = grid.clone();
        mean.average_with(&flipped).expect("same shape");
        // Each row's mean with its reverse is its middle cell everywhere.
        assert!(mean
            .data
            .chunks_exact(6)
            .all(|row| row[0..2] == row[2..4] && row[2..4] == row[4..6]));
        flipped.flip_columns();
        assert_eq!(flipped.data, grid.data);
        let other = LatentGrid {
            w: 2,
            h: 3,
            c: 2,
            data: vec![0.0; 12],
        };
        let err = mean.average_with(&other).expect_err("shapes differ");
        assert!(err.to_string().contains("3x2x2 with 2x3x2"), "{err}");
    }

    #[test]
    fn bilinear_keeps_constant_and_interpolates() {
        let cells = vec![0.0, 1.0];
        let up = upsample_latent_grid(&cells, 2, 1, 16, 8);
        assert_eq!(up.len(), 16 * 8);
        // Left cell centre at pixel 3.5, right at 11.5: pixels at or before 3 are 0, after 12 are 1.
        assert!(up[0].abs() < 1e-6 && (up[15] - 1.0).abs() < 1e-6);
        assert!(up[7] > 0.0 && up[7] < 1.0);
        let flat = upsample_latent_grid(&[0.3; 4], 2, 2, 13, 11);
        assert!(flat.iter().all(|v| (v - 0.3).abs() < 1e-6));
    }

    #[test]
    fn rect_mean_covers_overlapped_cells() {
        let grid = LatentGrid {
            w: 2,
            h: 1,
            c: 1,
            data: vec![1.0, 3.0],
        };
        assert_eq!(grid.rect_mean(0, 0, 8, 8), vec![1.0]);
        assert_eq!(grid.rect_mean(4, 0, 8, 8), vec![2.0]);
        assert_eq!(grid.rect_mean(12, 0, 4, 4), vec![3.0]);
    }

    #[test]
    fn unit_costs_span_zero_to_one() {
        let u = unit_costs(&[3, 7, 9], &[-0.2, 0.0, 0.3]);
        assert_eq!(u[&3], 0.0);
        assert_eq!(u[&9], 1.0);
        assert!((u[&7] - 0.4).abs() < 1e-6);
    }
}
