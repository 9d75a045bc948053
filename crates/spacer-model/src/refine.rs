//! Context refinement: a training-free correction of a predicted costmap so that the cost gaps
//! between the context's terrains are the ones its strengths ask for.
//!
//! SPACER's network reads the context through cross-attention and gets the *order* of the
//! terrains right far more often than the *size* of their gaps (on the held-out synthetic scenes,
//! pair accuracy 0.95 against a strength/gap Spearman of 0.78). The refinement keeps everything
//! the network says except those gaps:
//! 1. Each latent cell gets a softmax over the context's patches of
//!    `scale * cos(z(x) - mu, zbar_i - mu)`: the frozen encoder's latent of the cell against the
//!    patch's mean latent, both centred on the image's mean latent `mu` (the similarity of the
//!    network's latent matching). A terrain node (the patches of one terrain id, grouped as in
//!    the nearest-patch baseline) weighs the sum of its patches' weights: a soft mask. An
//!    optional gate adds a "none of these" option of cosine `gate`, so that cells unlike every
//!    patch keep the network's cost.
//! 2. Every node gets the network's level `m_t`: the predicted cost averaged with its soft mask,
//!    as the loss and the Bradley-Terry model are stated on mask means.
//! 3. New levels `c` solve the least-squares problem
//!    `sum_pairs (c_other - c_preferred - g)^2 + lambda * sum_t (c_t - m_t)^2`, with
//!    `g = logit((alpha + 1) / 2) / beta` the gap that each strength asks for. With a small
//!    `lambda` the context sets the gaps within each connected group of terrains and the network
//!    sets the group's level (the `lambda` term keeps the group's mean level, exactly); a terrain
//!    in no pair keeps its level.
//! 4. Each cell takes the correction `sum_t W_t(x) (c_t - m_t)` of the soft masks `W`, upsampled
//!    bilinearly to pixels and added to the costmap. With a detail share `gamma` below 1, the
//!    network's variation around its levels, `sum_t W_t(x) (C(x) - m_t)`, is also scaled by
//!    `gamma`: at 0 each cell is painted with its soft masks' levels `sum_t W_t(x) c_t`.
//! 5. Optionally, the weights reach the pixels by the image's colours instead of bilinearly
//!    (`colour`, joint bilateral upsampling; [`refine_costmap_guided`] takes the image), and/or
//!    each pixel's weights are reweighted by how close the network's cost there is to each
//!    node's level (`sharpen`), so that the borders follow the image's or the network's edges
//!    rather than the 8-pixel latent grid. With gamma 0 the colour guide is the recommended
//!    setting (docs/MODEL.md, "Colour-guided assignment").
//!
//! It needs nothing the network does not get (the image, its frozen latents and the context),
//! learns nothing, and leaves a costmap whose gaps already match the context unchanged.

use candle_core::Tensor;
use image::RgbImage;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::error::{Error, Result};
use crate::nearest_patch::{normalised, ContextNodes, LatentGrid, LATENT_STRIDE};
use crate::{upsample_latent_grid, Costmap};
use spacer_nn::TinyAutoencoder;

/// Settings of [`refine_costmap`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineConfig {
    /// Softmax scale on the centred cosines between a cell and the patches (the network's latent
    /// matching starts at 10; 20 was chosen on training scenes, docs/MODEL.md).
    pub scale: f32,
    /// `lambda`: the weight of the network's own terrain levels against the context's gaps
    /// (each pair weighs 1). Small values let the context set the gaps.
    pub prior_weight: f64,
    /// The cosine of a "none of these" option in the softmax, so that cells unlike every patch
    /// keep the network's cost; `None` spreads every cell's weight over the patches.
    pub gate: Option<f32>,
    /// `gamma`: the share of the network's variation inside each terrain that is kept. 1 only
    /// moves the levels; 0 paints each cell with its soft mask's levels, which removes the
    /// decoder's dots and overshoot along with the network's own detail.
    pub detail: f32,
    /// Pixel-level assignment: with `Some(s)`, each pixel's soft-mask weights (bilinear from the
    /// latent grid) are reweighted by how close the network's own cost at that pixel is to each
    /// terrain's level, `exp(-(C(x) - m_t)^2 / (2 sigma^2))` with `sigma = s * std(C)`, so that
    /// the borders follow the network's pixel edges instead of the 8-pixel latent grid. `None`
    /// keeps the latent grid's weights.
    pub sharpen: Option<f32>,
    /// Colour-guided assignment: with `Some(sigma)`, each pixel's soft-mask weights come from
    /// the nearby latent cells (a Gaussian of one cell) weighted by how close the cell's mean
    /// colour is to the pixel's (a 3x3 mean), `exp(-|I(x) - I(cell)|^2 / (2 sigma^2))` on RGB in
    /// [0, 1] (joint bilateral upsampling), so that the borders follow the image's edges. Needs
    /// the image ([`refine_costmap_guided`]). `None` upsamples the weights bilinearly.
    pub colour: Option<f32>,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            scale: 20.0,
            prior_weight: 0.1,
            gate: None,
            detail: 1.0,
            sharpen: None,
            colour: None,
        }
    }
}

/// Named settings of the refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RefinePreset {
    /// Each terrain painted with its corrected level, its borders following the image's
    /// colours (detail 0, colour 0.05): the lowest costmap error on the synthetic and the real
    /// test sets (`docs/MODEL.md`, "Context refinement"). What `--refine` gives.
    #[default]
    Recommended,
    /// Only the terrains' levels move; the network's variation inside each terrain stays
    /// (detail 1, the latent grid's weights): better planning regrets, higher costmap error.
    Levels,
}

impl RefinePreset {
    /// The preset's name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Recommended => "recommended",
            Self::Levels => "levels",
        }
    }
}

impl std::str::FromStr for RefinePreset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "recommended" => Ok(Self::Recommended),
            "levels" => Ok(Self::Levels),
            other => Err(Error::Config(format!(
                "unknown refinement preset {other:?}; expected recommended or levels"
            ))),
        }
    }
}

impl RefineConfig {
    /// The settings of a preset.
    pub fn preset(preset: RefinePreset) -> Self {
        match preset {
            RefinePreset::Recommended => Self {
                detail: 0.0,
                colour: Some(0.05),
                ..Self::default()
            },
            RefinePreset::Levels => Self::default(),
        }
    }

    /// Checks that every setting is in range, with an error that names the one that is not.
    pub fn validate(&self) -> Result<()> {
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(Error::Input(format!(
                "the refinement scale must be a positive number, got {}",
                self.scale
            )));
        }
        if !(self.prior_weight.is_finite() && self.prior_weight > 0.0) {
            return Err(Error::Input(format!(
                "the refinement prior weight must be a positive number, got {}",
                self.prior_weight
            )));
        }
        if !(0.0..=1.0).contains(&self.detail) {
            return Err(Error::Input(format!(
                "the refinement's detail share must be in [0, 1] (1 keeps the network's detail \
                 inside each terrain, 0 paints each terrain flat), got {}",
                self.detail
            )));
        }
        if let Some(s) = self.sharpen {
            if !(s.is_finite() && s > 0.0) {
                return Err(Error::Input(format!(
                    "the refinement's sharpening width is a share of the costmap's standard \
                     deviation and must be a positive number, got {s}"
                )));
            }
        }
        if let Some(c) = self.colour {
            if !(c.is_finite() && c > 0.0) {
                return Err(Error::Input(format!(
                    "the refinement's colour width is a distance between RGB colours in [0, 1] \
                     and must be a positive number, got {c}"
                )));
            }
        }
        if let Some(g) = self.gate {
            if !(-1.0..=1.0).contains(&g) {
                return Err(Error::Input(format!(
                    "the refinement gate is a cosine and must be in [-1, 1], got {g}"
                )));
            }
        }
        Ok(())
    }
}

/// The refined costmap of an image under `context` (see the module documentation), from the
/// network's `costmap` and the image's frozen-encoder latents `(1, ceil(h/8), ceil(w/8), c)`.
/// `vae` is needed only for file patches.
///
/// Errors when the context is invalid for the costmap's image size, the latents do not cover
/// it, the settings are out of range, or a file patch cannot be read.
pub fn refine_costmap(
    vae: Option<&TinyAutoencoder>,
    latents: &Tensor,
    costmap: &Costmap,
    context: &PreferenceContext,
    bt: &BradleyTerry,
    cfg: &RefineConfig,
) -> Result<Costmap> {
    refine(vae, None, latents, costmap, context, bt, cfg)
}

/// [`refine_costmap`] with the image itself, which the colour-guided assignment
/// ([`RefineConfig::colour`]) reads; the image must have the costmap's size.
pub fn refine_costmap_guided(
    vae: Option<&TinyAutoencoder>,
    image: &RgbImage,
    latents: &Tensor,
    costmap: &Costmap,
    context: &PreferenceContext,
    bt: &BradleyTerry,
    cfg: &RefineConfig,
) -> Result<Costmap> {
    refine(vae, Some(image), latents, costmap, context, bt, cfg)
}

fn refine(
    vae: Option<&TinyAutoencoder>,
    image: Option<&RgbImage>,
    latents: &Tensor,
    costmap: &Costmap,
    context: &PreferenceContext,
    bt: &BradleyTerry,
    cfg: &RefineConfig,
) -> Result<Costmap> {
    let guide = check_inputs(image, costmap, context, bt, cfg)?;
    let size = (costmap.width(), costmap.height());
    let grid = LatentGrid::covering(latents, size)?;
    let nodes = ContextNodes::of(context);
    let weights = soft_assignment(vae, &grid, &nodes, cfg)?;
    let levels = NodeLevels::of(costmap, &grid, &nodes, &weights);
    let delta = solve_levels(&nodes, &levels, bt, cfg)?;
    let costs = spread(costmap, &grid, &levels, &delta, guide, cfg);
    Costmap::new(size.0, size.1, costs)
}

/// Checks the inputs; returns the colour guide (the image and the kernel width) when the
/// colour-guided assignment is on.
fn check_inputs<'a>(
    image: Option<&'a RgbImage>,
    costmap: &Costmap,
    context: &PreferenceContext,
    bt: &BradleyTerry,
    cfg: &RefineConfig,
) -> Result<Option<(&'a RgbImage, f32)>> {
    cfg.validate()?;
    let guide = match (cfg.colour, image) {
        (None, _) => None,
        (Some(_), None) => {
            return Err(Error::Input(
                "the colour-guided refinement needs the image: call refine_costmap_guided, or \
                 leave RefineConfig::colour unset"
                    .into(),
            ))
        }
        (Some(sigma), Some(image)) => {
            if image.dimensions() != (costmap.width(), costmap.height()) {
                return Err(Error::Input(format!(
                    "the image is {}x{} but the costmap is {}x{}; refine a costmap of this image",
                    image.width(),
                    image.height(),
                    costmap.width(),
                    costmap.height()
                )));
            }
            Some((image, sigma))
        }
    };
    bt.validate()?;
    let size = (costmap.width(), costmap.height());
    if context.is_empty() {
        return Err(Error::Input(
            "the preference context is empty; give at least one pair".into(),
        ));
    }
    context.validate(Some(size))?;
    Ok(guide)
}

/// Each cell's softmax assignment to the context's patches over the centred, normalised
/// latents, cell-major: `weights[cell * n_patches + i]`.
fn soft_assignment(
    vae: Option<&TinyAutoencoder>,
    grid: &LatentGrid,
    nodes: &ContextNodes,
    cfg: &RefineConfig,
) -> Result<Vec<f32>> {
    let n_cells = grid.w * grid.h;
    let mut mu = vec![0f32; grid.c];
    for cell in 0..n_cells {
        for (m, v) in mu.iter_mut().zip(grid.cell(cell)) {
            *m += v / n_cells as f32;
        }
    }
    let centred = |v: &[f32]| normalised(v.iter().zip(&mu).map(|(a, b)| a - b).collect());
    let cells: Vec<Vec<f32>> = (0..n_cells).map(|i| centred(grid.cell(i))).collect();
    let mut descriptors = Vec::with_capacity(nodes.patches.len());
    for patch in &nodes.patches {
        descriptors.push(centred(&grid.patch_mean(vae, patch)?));
    }
    let n_patches = descriptors.len();
    let mut weights = vec![0f32; n_cells * n_patches];
    for (cell, v) in cells.iter().enumerate() {
        let w = &mut weights[cell * n_patches..(cell + 1) * n_patches];
        for (wi, d) in w.iter_mut().zip(&descriptors) {
            *wi = cfg.scale * v.iter().zip(d).map(|(a, b)| a * b).sum::<f32>();
        }
        let none = cfg.gate.map(|g| cfg.scale * g);
        let top = w
            .iter()
            .cloned()
            .chain(none)
            .fold(f32::NEG_INFINITY, f32::max);
        let mut total = none.map_or(0.0, |n| (n - top).exp());
        for wi in w.iter_mut() {
            *wi = (*wi - top).exp();
            total += *wi;
        }
        w.iter_mut().for_each(|wi| *wi /= total);
    }
    Ok(weights)
}

/// The context's terrain nodes, each one's weight per cell (the sum over its patches), and the
/// network's level of each node: its cost averaged with those weights, a soft version of the
/// mask mean that the loss and the Bradley-Terry model are stated on.
struct NodeLevels {
    /// The distinct terrains, in the order the nodes are numbered.
    terrains: Vec<u32>,
    /// `weights[cell * k + t]`.
    weights: Vec<f32>,
    /// The network's level of each node.
    levels: Vec<f64>,
}

impl NodeLevels {
    fn of(
        costmap: &Costmap,
        grid: &LatentGrid,
        nodes: &ContextNodes,
        patch_weights: &[f32],
    ) -> Self {
        let n_cells = grid.w * grid.h;
        let n_patches = nodes.patches.len();
        let cell_costs = cell_means(costmap, grid.w, grid.h);
        let terrains = distinct(&nodes.patch_terrain);
        let k = terrains.len();
        let node_of = |t: u32| terrains.iter().position(|&u| u == t).unwrap_or(0);
        let patch_node: Vec<usize> = nodes.patch_terrain.iter().map(|&t| node_of(t)).collect();
        let mut weights = vec![0f32; n_cells * k];
        for cell in 0..n_cells {
            for (i, &t) in patch_node.iter().enumerate() {
                weights[cell * k + t] += patch_weights[cell * n_patches + i];
            }
        }
        let overall = cell_costs.iter().map(|&c| f64::from(c)).sum::<f64>() / n_cells as f64;
        let levels: Vec<f64> = (0..k)
            .map(|t| {
                let (mut s, mut n) = (0f64, 0f64);
                for (cell, &c) in cell_costs.iter().enumerate() {
                    let w = f64::from(weights[cell * k + t]);
                    s += w * f64::from(c);
                    n += w;
                }
                if n > 1e-9 {
                    s / n
                } else {
                    overall
                }
            })
            .collect();
        Self {
            terrains,
            weights,
            levels,
        }
    }

    /// The node of terrain `t`.
    fn node_of(&self, t: u32) -> usize {
        self.terrains.iter().position(|&u| u == t).unwrap_or(0)
    }
}

/// The correction of each node's level, `c - m`, from the least-squares solve
/// `(L + lambda I) c = lambda m + b` of the context's gaps.
fn solve_levels(
    nodes: &ContextNodes,
    levels: &NodeLevels,
    bt: &BradleyTerry,
    cfg: &RefineConfig,
) -> Result<Vec<f32>> {
    let m = &levels.levels;
    let k = m.len();
    let mut a = vec![0f64; k * k];
    let mut rhs: Vec<f64> = m.iter().map(|v| cfg.prior_weight * v).collect();
    for t in 0..k {
        a[t * k + t] = cfg.prior_weight;
    }
    for pair in &nodes.terrain_pairs {
        let (Some(tp), Some(to)) = (pair.preferred_terrain, pair.other_terrain) else {
            continue;
        };
        let (p, o) = (levels.node_of(tp), levels.node_of(to));
        if p == o {
            continue;
        }
        let g = bt.gap_from_strength_f64(f64::from(pair.strength));
        a[p * k + p] += 1.0;
        a[o * k + o] += 1.0;
        a[p * k + o] -= 1.0;
        a[o * k + p] -= 1.0;
        rhs[o] += g;
        rhs[p] -= g;
    }
    let c = solve_spd(a, rhs, k)?;
    Ok(c.iter().zip(m).map(|(c, m)| (c - m) as f32).collect())
}

/// The corrections spread back to the pixels: through per-pixel weights (the pixel-level or
/// the colour-guided assignment) or, by default, through the latent grid's weights.
fn spread(
    costmap: &Costmap,
    grid: &LatentGrid,
    levels: &NodeLevels,
    delta: &[f32],
    guide: Option<(&RgbImage, f32)>,
    cfg: &RefineConfig,
) -> Vec<f32> {
    let (n_cells, k) = (grid.w * grid.h, levels.levels.len());
    let node_weights = &levels.weights;
    let (iw, ih) = (costmap.width() as usize, costmap.height() as usize);
    let up = |f: &[f32]| upsample_latent_grid(f, grid.w, grid.h, iw, ih);
    let flatten = 1.0 - cfg.detail;
    if cfg.sharpen.is_some() || guide.is_some() {
        let pixel_weights: Vec<Vec<f32>> = match guide {
            Some((image, sigma)) => {
                colour_guided_weights(image, node_weights, k, (grid.w, grid.h), sigma)
            }
            None => (0..k)
                .map(|t| {
                    let grid_t: Vec<f32> = (0..n_cells)
                        .map(|cell| node_weights[cell * k + t])
                        .collect();
                    up(&grid_t)
                })
                .collect(),
        };
        let m: Vec<f32> = levels.levels.iter().map(|&v| v as f32).collect();
        return pixel_costs(
            costmap.costs(),
            &pixel_weights,
            &m,
            delta,
            flatten,
            cfg.sharpen,
        );
    }
    // Per cell: the correction `sum_t W_t (c_t - m_t)`, the soft masks' total weight
    // `sum_t W_t` and their network level `sum_t W_t m_t`; upsampled to pixels, the cost
    // becomes `C + sum_t W_t (c_t - m_t) - (1 - gamma) sum_t W_t (C - m_t)`.
    let mut cell_correction = vec![0f32; n_cells];
    let mut cell_weight = vec![0f32; n_cells];
    let mut cell_level = vec![0f32; n_cells];
    for cell in 0..n_cells {
        let w = &node_weights[cell * k..(cell + 1) * k];
        for ((w, d), m) in w.iter().zip(delta).zip(&levels.levels) {
            cell_correction[cell] += w * d;
            cell_weight[cell] += w;
            cell_level[cell] += w * *m as f32;
        }
    }
    let correction = up(&cell_correction);
    if cfg.detail < 1.0 {
        let (weight, level) = (up(&cell_weight), up(&cell_level));
        costmap
            .costs()
            .iter()
            .zip(&correction)
            .zip(weight.iter().zip(&level))
            .map(|((c, d), (w, l))| c + d - flatten * (w * c - l))
            .collect()
    } else {
        costmap
            .costs()
            .iter()
            .zip(&correction)
            .map(|(c, d)| c + d)
            .collect()
    }
}

/// The refined pixel costs from per-pixel node weights (`pixel_weights[t][x]`): with `share`
/// (the pixel-level assignment) each weight is first reweighted by how close the network's cost
/// `C(x)` is to the node's level `m_t`, `exp(-(C(x) - m_t)^2 / (2 sigma^2))` with
/// `sigma = share * std(C)`, keeping its total (so a gated pixel keeps its "none of these"
/// share); then `C + sum_t w_t (c_t - m_t) - flatten * sum_t w_t (C - m_t)`.
fn pixel_costs(
    costs: &[f32],
    pixel_weights: &[Vec<f32>],
    levels: &[f32],
    delta: &[f32],
    flatten: f32,
    share: Option<f32>,
) -> Vec<f32> {
    // Without sharpening the likelihood is flat (`inv` 0) and the costs' spread is not needed.
    let inv = share.map_or(0.0, |share| {
        let n_px = costs.len().max(1) as f64;
        let mean = costs.iter().map(|&c| f64::from(c)).sum::<f64>() / n_px;
        let var = costs
            .iter()
            .map(|&c| (f64::from(c) - mean).powi(2))
            .sum::<f64>()
            / n_px;
        let sigma = (f64::from(share) * var.sqrt()).max(1e-6);
        (1.0 / (2.0 * sigma * sigma)) as f32
    });
    let k = levels.len();
    let mut like = vec![0f32; k];
    costs
        .iter()
        .enumerate()
        .map(|(px, &cost)| {
            let (mut total, mut sharp) = (0f32, 0f32);
            for t in 0..k {
                let w = pixel_weights[t][px];
                let d = cost - levels[t];
                like[t] = w * (-d * d * inv).exp();
                total += w;
                sharp += like[t];
            }
            if sharp <= 1e-12 {
                // Far from every level: keep the latent grid's weights.
                for (l, w) in like.iter_mut().zip(pixel_weights) {
                    *l = w[px];
                }
                sharp = total;
            }
            let norm = if sharp > 0.0 { total / sharp } else { 0.0 };
            let (mut correction, mut variation) = (0f32, 0f32);
            for t in 0..k {
                let w = like[t] * norm;
                correction += w * delta[t];
                variation += w * (cost - levels[t]);
            }
            cost + correction - flatten * variation
        })
        .collect()
}

/// Per-pixel node weights by joint bilateral upsampling of the latent grid's `node_weights`
/// (cell-major, `k` per cell): each pixel averages the 4x4 nearest cells' weights, each cell
/// weighted by a Gaussian of one cell in distance and by
/// `exp(-|I(x) - I(cell)|^2 / (2 sigma^2))`, with `I(x)` the 3x3 mean colour around the pixel and
/// `I(cell)` the cell's mean colour (RGB in [0, 1]). Where every colour is far, the distance
/// weights alone are used.
fn colour_guided_weights(
    image: &RgbImage,
    node_weights: &[f32],
    k: usize,
    (gw, gh): (usize, usize),
    sigma: f32,
) -> Vec<Vec<f32>> {
    let (iw, ih) = (image.width() as usize, image.height() as usize);
    let rgb = |x: usize, y: usize| -> [f32; 3] {
        let p = image.get_pixel(x as u32, y as u32).0;
        [p[0], p[1], p[2]].map(|v| f32::from(v) / 255.0)
    };
    let mut cell_colour = vec![[0f32; 3]; gw * gh];
    let mut cell_count = vec![0f32; gw * gh];
    for y in 0..ih {
        for x in 0..iw {
            let cell = (y / LATENT_STRIDE).min(gh - 1) * gw + (x / LATENT_STRIDE).min(gw - 1);
            for (a, b) in cell_colour[cell].iter_mut().zip(rgb(x, y)) {
                *a += b;
            }
            cell_count[cell] += 1.0;
        }
    }
    for (c, n) in cell_colour.iter_mut().zip(&cell_count) {
        c.iter_mut().for_each(|v| *v /= n.max(1.0));
    }
    let inv_range = 1.0 / (2.0 * sigma * sigma);
    let stride = LATENT_STRIDE as f32;
    let mut out = vec![vec![0f32; iw * ih]; k];
    let mut acc = vec![0f32; k];
    let mut spatial_acc = vec![0f32; k];
    for y in 0..ih {
        for x in 0..iw {
            // The 3x3 mean colour around the pixel.
            let (mut c, mut n) = ([0f32; 3], 0f32);
            for yy in y.saturating_sub(1)..(y + 2).min(ih) {
                for xx in x.saturating_sub(1)..(x + 2).min(iw) {
                    for (a, b) in c.iter_mut().zip(rgb(xx, yy)) {
                        *a += b;
                    }
                    n += 1.0;
                }
            }
            c.iter_mut().for_each(|v| *v /= n);
            let u = (x as f32 + 0.5) / stride - 0.5;
            let v = (y as f32 + 0.5) / stride - 0.5;
            let (cx0, cy0) = (u.floor() as i64 - 1, v.floor() as i64 - 1);
            acc.iter_mut().for_each(|a| *a = 0.0);
            spatial_acc.iter_mut().for_each(|a| *a = 0.0);
            let (mut total, mut spatial_total) = (0f32, 0f32);
            for cy in cy0..cy0 + 4 {
                for cx in cx0..cx0 + 4 {
                    if cx < 0 || cy < 0 || cx >= gw as i64 || cy >= gh as i64 {
                        continue;
                    }
                    let cell = cy as usize * gw + cx as usize;
                    let (du, dv) = (u - cx as f32, v - cy as f32);
                    let spatial = (-(du * du + dv * dv) / 2.0).exp();
                    let d2: f32 = c
                        .iter()
                        .zip(&cell_colour[cell])
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    let w = spatial * (-d2 * inv_range).exp();
                    let nw = &node_weights[cell * k..(cell + 1) * k];
                    for t in 0..k {
                        acc[t] += w * nw[t];
                        spatial_acc[t] += spatial * nw[t];
                    }
                    total += w;
                    spatial_total += spatial;
                }
            }
            let (sum, norm) = if total > 1e-12 {
                (&acc, total)
            } else {
                (&spatial_acc, spatial_total.max(1e-12))
            };
            for t in 0..k {
                out[t][y * iw + x] = sum[t] / norm;
            }
        }
    }
    out
}

/// The distinct values, in order of first appearance.
fn distinct(v: &[u32]) -> Vec<u32> {
    let mut out: Vec<u32> = Vec::new();
    for &x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// Mean cost of each latent cell's pixels (cells at the border cover what the image has).
fn cell_means(costmap: &Costmap, w: usize, h: usize) -> Vec<f32> {
    let (iw, ih) = (costmap.width() as usize, costmap.height() as usize);
    let mut sum = vec![0f64; w * h];
    let mut n = vec![0u32; w * h];
    for y in 0..ih {
        for x in 0..iw {
            let cell = (y / LATENT_STRIDE).min(h - 1) * w + (x / LATENT_STRIDE).min(w - 1);
            sum[cell] += f64::from(costmap.costs()[y * iw + x]);
            n[cell] += 1;
        }
    }
    sum.iter()
        .zip(&n)
        .map(|(s, &n)| (s / f64::from(n.max(1))) as f32)
        .collect()
}

/// Solves the symmetric positive definite `k x k` system `a x = b` (row-major) by Cholesky.
fn solve_spd(mut a: Vec<f64>, mut b: Vec<f64>, k: usize) -> Result<Vec<f64>> {
    for j in 0..k {
        let mut d = a[j * k + j];
        for p in 0..j {
            d -= a[j * k + p] * a[j * k + p];
        }
        if d.is_nan() || d <= 0.0 {
            return Err(Error::Input(
                "the refinement's terrain levels are not determined (non-positive pivot)".into(),
            ));
        }
        let d = d.sqrt();
        a[j * k + j] = d;
        for i in j + 1..k {
            let mut s = a[i * k + j];
            for p in 0..j {
                s -= a[i * k + p] * a[j * k + p];
            }
            a[i * k + j] = s / d;
        }
    }
    for i in 0..k {
        let mut s = b[i];
        for p in 0..i {
            s -= a[i * k + p] * b[p];
        }
        b[i] = s / a[i * k + i];
    }
    for i in (0..k).rev() {
        let mut s = b[i];
        for p in i + 1..k {
            s -= a[p * k + i] * b[p];
        }
        b[i] = s / a[i * k + i];
    }
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use spacer_prefs::{Patch, ScaledPreference};

    /// The cost at `(x, y)`, which the test knows is inside the costmap.
    fn at(c: &Costmap, x: u32, y: u32) -> f32 {
        c.get(x, y).expect("a cell of the costmap")
    }

    #[test]
    fn cholesky_solves_a_small_system() {
        // [[4, 2], [2, 3]] x = [2, 5] -> x = [-0.5, 2].
        let x = solve_spd(vec![4.0, 2.0, 2.0, 3.0], vec![2.0, 5.0], 2).expect("valid");
        assert!(
            (x[0] + 0.5).abs() < 1e-12 && (x[1] - 2.0).abs() < 1e-12,
            "{x:?}"
        );
        assert!(solve_spd(vec![0.0], vec![1.0], 1).is_err());
    }

    /// A 32x16 image of two terrains (left and right halves) plus, optionally, a third in the
    /// bottom-right cell; latents are one-hot per terrain.
    fn two_terrains(third: bool) -> (Tensor, Costmap) {
        let (w8, h8, c) = (4usize, 2usize, 3usize);
        let mut lat = vec![0f32; w8 * h8 * c];
        for cy in 0..h8 {
            for cx in 0..w8 {
                let t = if third && cx == 3 && cy == 1 {
                    2
                } else {
                    usize::from(cx >= 2)
                };
                lat[(cy * w8 + cx) * c + t] = 1.0;
            }
        }
        let latents = Tensor::from_vec(lat, (1, h8, w8, c), &Device::Cpu).expect("valid");
        // The network's costs: 0.4 on the left, 0.5 on the right (a gap of 0.1).
        let costs = (0..16 * 32)
            .map(|i| if i % 32 < 16 { 0.4 } else { 0.5 })
            .collect();
        let costmap = Costmap::new(32, 16, costs).expect("costmap");
        (latents, costmap)
    }

    fn context(strength: f32) -> PreferenceContext {
        PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(0, 0, 8, 8),
            Patch::rect(24, 0, 8, 8),
            strength,
        )])
        .expect("valid")
    }

    #[test]
    fn the_gap_moves_to_the_strengths_and_the_mean_level_stays() {
        let (latents, costmap) = two_terrains(false);
        let bt = BradleyTerry::new(5.0).expect("valid");
        let cfg = RefineConfig {
            scale: 50.0,
            prior_weight: 0.1,
            gate: None,
            detail: 1.0,
            sharpen: None,
            colour: None,
        };
        let out =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &cfg).expect("valid");
        let g = bt.gap_from_strength_f64(0.8);
        // Two nodes: (2 + lambda) gap = 2 g + lambda * 0.1, and the sum of levels is kept.
        let want_gap = (2.0 * g + 0.1 * 0.1) / 2.1;
        let (left, right) = (f64::from(at(&out, 2, 2)), f64::from(at(&out, 29, 13)));
        assert!(
            (right - left - want_gap).abs() < 1e-4,
            "{left} {right} {want_gap}"
        );
        assert!((right + left - 0.9).abs() < 1e-4, "{left} {right}");
        // A context that asks for the network's own gap changes nothing.
        let same = bt.strength_from_gap(0.1);
        let out =
            refine_costmap(None, &latents, &costmap, &context(same), &bt, &cfg).expect("valid");
        for (a, b) in out.costs().iter().zip(costmap.costs()) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    #[test]
    fn detail_zero_paints_the_levels_and_detail_one_keeps_the_variation() {
        let (latents, costmap) = two_terrains(false);
        // Stray pixels inside each half: +-0.2 on a checkerboard of 4x4 blocks.
        let costs = costmap.into_costs().into_iter().enumerate().map(|(i, c)| {
            let (x, y) = (i % 32, i / 32);
            c + if (x / 4 + y / 4) % 2 == 0 { 0.2 } else { -0.2 }
        });
        let costmap = Costmap::new(32, 16, costs.collect()).expect("costmap");
        let bt = BradleyTerry::new(5.0).expect("valid");
        let open = RefineConfig {
            scale: 50.0,
            prior_weight: 0.1,
            gate: None,
            detail: 1.0,
            sharpen: None,
            colour: None,
        };
        let flat = RefineConfig {
            detail: 0.0,
            ..open
        };
        let kept =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &open).expect("valid");
        let painted =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &flat).expect("valid");
        let g = bt.gap_from_strength_f64(0.8);
        let want_gap = (2.0 * g + 0.1 * 0.1) / 2.1;
        let (lo, hi) = ((0.9 - want_gap) / 2.0, (0.9 + want_gap) / 2.0);
        // Away from the border both halves are flat at the refined levels...
        for y in 0..16 {
            for x in (0..10).chain(22..32) {
                let want = if x < 16 { lo } else { hi };
                let got = f64::from(at(&painted, x, y));
                assert!((got - want).abs() < 1e-3, "({x}, {y}): {got} vs {want}");
            }
        }
        // ... while detail 1 keeps the checkerboard on top of the same levels.
        let (a, b) = (f64::from(at(&kept, 2, 2)), f64::from(at(&kept, 6, 2)));
        assert!(
            (a - lo - 0.2).abs() < 1e-3 && (b - lo + 0.2).abs() < 1e-3,
            "{a} {b}"
        );
    }

    #[test]
    fn sharpening_moves_the_painted_border_from_the_latent_grid_to_the_pixels() {
        let (latents, costmap) = two_terrains(false);
        let bt = BradleyTerry::new(5.0).expect("valid");
        let grid = RefineConfig {
            scale: 50.0,
            prior_weight: 0.1,
            gate: None,
            detail: 0.0,
            sharpen: None,
            colour: None,
        };
        let sharp = RefineConfig {
            sharpen: Some(0.5),
            ..grid
        };
        let blurred =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &grid).expect("valid");
        let painted =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &sharp).expect("valid");
        let g = bt.gap_from_strength_f64(0.8);
        let want_gap = (2.0 * g + 0.1 * 0.1) / 2.1;
        let (lo, hi) = ((0.9 - want_gap) / 2.0, (0.9 + want_gap) / 2.0);
        // The network's border is at x = 16; the bilinear latent grid blurs the levels across
        // it, the pixel-level assignment follows it exactly.
        for y in 0..16 {
            for x in 0..32 {
                let want = if x < 16 { lo } else { hi };
                let got = f64::from(at(&painted, x, y));
                assert!((got - want).abs() < 1e-3, "({x}, {y}): {got} vs {want}");
            }
        }
        let near = f64::from(at(&blurred, 15, 4));
        assert!(
            (near - lo).abs() > 0.02,
            "the grid's border pixel: {near} vs {lo}"
        );
        // A costmap that already has the asked gap at its pixels is left as it is.
        let same = bt.strength_from_gap(0.1);
        let kept = RefineConfig {
            detail: 1.0,
            ..sharp
        };
        let out =
            refine_costmap(None, &latents, &costmap, &context(same), &bt, &kept).expect("valid");
        for (a, b) in out.costs().iter().zip(costmap.costs()) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    /// The image of [`two_terrains`]: dark on the left half, light on the right.
    fn two_colours() -> RgbImage {
        RgbImage::from_fn(32, 16, |x, _| {
            if x < 16 {
                image::Rgb([40, 60, 40])
            } else {
                image::Rgb([200, 180, 150])
            }
        })
    }

    #[test]
    fn the_colour_guide_moves_the_painted_border_to_the_image_edge() {
        let (latents, _) = two_terrains(false);
        // The network's own border is blurred over 8 pixels, so the cost cannot place it.
        let costs = (0..32 * 16).map(|i| {
            let x = (i % 32) as f32;
            0.4 + 0.1 * ((x - 12.0) / 8.0).clamp(0.0, 1.0)
        });
        let costmap = Costmap::new(32, 16, costs.collect()).expect("costmap");
        let bt = BradleyTerry::new(5.0).expect("valid");
        let guided = RefineConfig {
            scale: 50.0,
            prior_weight: 0.1,
            gate: None,
            detail: 0.0,
            sharpen: None,
            colour: Some(0.1),
        };
        let image = two_colours();
        let out = refine_costmap_guided(
            None,
            &image,
            &latents,
            &costmap,
            &context(0.8),
            &bt,
            &guided,
        )
        .expect("valid");
        let g = bt.gap_from_strength_f64(0.8);
        // The gap is the asked one, pulled a little towards the network's own by lambda.
        let (lo, hi) = (f64::from(at(&out, 0, 0)), f64::from(at(&out, 31, 15)));
        assert!((hi - lo - g).abs() < 0.03, "{lo} {hi} {g}");
        for y in 0..16 {
            for x in 0..32 {
                let want = if x < 16 { lo } else { hi };
                let got = f64::from(at(&out, x, y));
                assert!((got - want).abs() < 1e-3, "({x}, {y}): {got} vs {want}");
            }
        }
        // The bilinear latent grid blurs the same border.
        let plain = RefineConfig {
            colour: None,
            ..guided
        };
        let blurred =
            refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &plain).expect("valid");
        let near = f64::from(at(&blurred, 15, 4));
        assert!(
            (near - lo).abs() > 0.02,
            "the grid's border pixel: {near} vs {lo}"
        );
        // Without the image it is an error that says what to call; with another size too.
        let err = refine_costmap(None, &latents, &costmap, &context(0.8), &bt, &guided)
            .expect_err("needs the image")
            .to_string();
        assert!(err.contains("refine_costmap_guided"), "{err}");
        let small = RgbImage::new(16, 16);
        assert!(refine_costmap_guided(
            None,
            &small,
            &latents,
            &costmap,
            &context(0.8),
            &bt,
            &guided
        )
        .is_err());
    }

    #[test]
    fn the_gate_keeps_cells_unlike_every_patch() {
        let (latents, costmap) = two_terrains(true);
        let bt = BradleyTerry::new(5.0).expect("valid");
        let gated = RefineConfig {
            scale: 50.0,
            prior_weight: 0.1,
            gate: Some(0.2),
            detail: 1.0,
            sharpen: None,
            colour: None,
        };
        let out =
            refine_costmap(None, &latents, &costmap, &context(0.9), &bt, &gated).expect("valid");
        // The third terrain's cell (bottom right, pixels 24..32 x 8..16) keeps its cost.
        assert!(
            (at(&out, 28, 12) - 0.5).abs() < 1e-3,
            "{}",
            at(&out, 28, 12)
        );
        assert!((at(&out, 20, 2) - 0.5).abs() > 0.05, "{}", at(&out, 20, 2));
        let open = RefineConfig {
            gate: None,
            ..gated
        };
        let out =
            refine_costmap(None, &latents, &costmap, &context(0.9), &bt, &open).expect("valid");
        assert!(
            (at(&out, 28, 12) - 0.5).abs() > 0.01,
            "{}",
            at(&out, 28, 12)
        );
    }

    #[test]
    fn bad_input_is_an_error() {
        let (latents, costmap) = two_terrains(false);
        let bt = BradleyTerry::new(5.0).expect("valid");
        let ok = RefineConfig::default();
        let bad = [
            RefineConfig { scale: 0.0, ..ok },
            RefineConfig {
                prior_weight: f64::NAN,
                ..ok
            },
            RefineConfig {
                gate: Some(2.0),
                ..ok
            },
            RefineConfig { detail: 1.5, ..ok },
            RefineConfig {
                sharpen: Some(0.0),
                ..ok
            },
            RefineConfig {
                colour: Some(-0.1),
                ..ok
            },
        ];
        for cfg in bad {
            assert!(refine_costmap(None, &latents, &costmap, &context(0.5), &bt, &cfg).is_err());
        }
        let small = Costmap::new(16, 16, vec![0.0; 256]).expect("costmap");
        let inside = PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(0, 0, 8, 8),
            Patch::rect(8, 8, 8, 8),
            0.5,
        )])
        .expect("valid");
        let err = refine_costmap(None, &latents, &small, &inside, &bt, &ok).expect_err("an error");
        assert!(err.to_string().contains("cells"), "{err}");
        let outside = PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(0, 0, 8, 8),
            Patch::rect(40, 0, 8, 8),
            0.5,
        )])
        .expect("valid");
        assert!(refine_costmap(None, &latents, &costmap, &outside, &bt, &ok).is_err());
        // A file patch needs the frozen encoder to be described.
        let file = PreferenceContext::new(vec![ScaledPreference::new(
            Patch::rect(0, 0, 8, 8),
            Patch::file("sand.png"),
            0.5,
        )])
        .expect("valid");
        let err = refine_costmap(None, &latents, &costmap, &file, &bt, &ok).expect_err("an error");
        assert!(err.to_string().contains("frozen encoder"), "{err}");
    }
}
