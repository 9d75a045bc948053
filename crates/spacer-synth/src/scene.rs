//! One synthetic scene (the paper's "Data Curation" steps 1 to 7): masks, terrains, costs, the
//! image, the target costmap and the scaled preference context.

use image::RgbImage;
use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference, MAX_CONTEXT_PAIRS};

use crate::masks::{generate_label_map, IntegralImage, LabelMap, MaskConfig};
use crate::texture::{to_rgb, AugmentConfig, TextureBank, TextureView};
use crate::{Error, Result};

/// Version of [`SynthConfig`] this build writes and reads.
pub const SYNTH_CONFIG_VERSION: u32 = 1;

/// Where the context patches come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PatchSource {
    /// A square of the scene image lying entirely inside the region, as an operator would click
    /// it ([`Patch::Rect`]).
    Scene,
    /// A separate crop of the region's texture (a fresh random view), written beside the
    /// sample as a PNG ([`Patch::File`]).
    OtherCrop,
}

/// Everything that shapes a synthetic dataset; written beside the data (`config.json`, and
/// inside `manifest.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Config format version ([`SYNTH_CONFIG_VERSION`]).
    pub version: u32,
    /// Side of the square scene, in pixels.
    pub size_px: u32,
    /// Fewest regions (terrains) per scene.
    pub k_min: usize,
    /// Most regions per scene (capped by the number of terrain kinds in the bank).
    pub k_max: usize,
    /// The global cost set G the regions' costs are drawn from, each in [0, 1].
    pub cost_set: Vec<f32>,
    /// Draw the k costs without replacement (no ties) when G is large enough.
    pub distinct_costs: bool,
    /// Bradley-Terry scale: `strength = 2 * sigmoid(beta * gap) - 1`.
    pub beta: f32,
    /// Most pairs per context; each scene draws its length from
    /// `1..=min(max_context_pairs, k * (k - 1) / 2)`.
    pub max_context_pairs: usize,
    /// Smallest diamond-square roughness drawn per scene.
    pub roughness_min: f32,
    /// Largest diamond-square roughness drawn per scene.
    pub roughness_max: f32,
    /// Smallest region area as a fraction of the image.
    pub min_region_frac: f32,
    /// Mask redraws before the equal-area fallback.
    pub mask_attempts: u32,
    /// Side of a context patch, in pixels.
    pub patch_size_px: u32,
    /// Smallest patch side tried when no full-size patch fits inside a region.
    pub min_patch_px: u32,
    /// Where context patches come from.
    pub patch_source: PatchSource,
    /// Blend the textures across region boundaries in the image (labels and costs stay hard).
    pub soft_boundaries: bool,
    /// Half-width of the blending box filter, in pixels.
    pub blend_radius_px: u32,
    /// Texture crop augmentations.
    pub augment: AugmentConfig,
    /// Shorter side textures are downscaled to in memory; 0 means `2 * size_px`.
    pub texture_side_px: u32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            version: SYNTH_CONFIG_VERSION,
            size_px: 128,
            k_min: 2,
            k_max: 6,
            cost_set: (0..=10).map(|i| i as f32 / 10.0).collect(),
            distinct_costs: false,
            beta: 5.0,
            max_context_pairs: 8,
            roughness_min: 0.4,
            roughness_max: 0.65,
            min_region_frac: 0.04,
            mask_attempts: 8,
            patch_size_px: 32,
            min_patch_px: 8,
            patch_source: PatchSource::Scene,
            soft_boundaries: false,
            blend_radius_px: 2,
            augment: AugmentConfig::default(),
            texture_side_px: 0,
        }
    }
}

impl SynthConfig {
    /// Checks every field; the error names the field and the accepted range.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::InvalidConfig { field, reason });
        if self.version != SYNTH_CONFIG_VERSION {
            return bad(
                "version",
                format!(
                    "is {}; this build reads version {SYNTH_CONFIG_VERSION}",
                    self.version
                ),
            );
        }
        if !(16..=4096).contains(&self.size_px) {
            return bad("size_px", format!("is {}; give 16 to 4096", self.size_px));
        }
        if self.k_min < 2 || self.k_max < self.k_min || self.k_max > 255 {
            return bad(
                "k_min/k_max",
                format!(
                    "are {}..={}; give 2 <= k_min <= k_max <= 255",
                    self.k_min, self.k_max
                ),
            );
        }
        if self.cost_set.is_empty() || self.cost_set.iter().any(|c| !(0.0..=1.0).contains(c)) {
            return bad(
                "cost_set",
                format!("is {:?}; give one or more costs in [0, 1]", self.cost_set),
            );
        }
        if !(self.beta.is_finite() && self.beta > 0.0) {
            return bad("beta", format!("is {}; give a finite beta > 0", self.beta));
        }
        if self.max_context_pairs == 0 || self.max_context_pairs > MAX_CONTEXT_PAIRS {
            return bad(
                "max_context_pairs",
                format!(
                    "is {}; give 1 to {MAX_CONTEXT_PAIRS}",
                    self.max_context_pairs
                ),
            );
        }
        let rough_ok = |r: f32| r > 0.0 && r <= 1.0;
        if !rough_ok(self.roughness_min)
            || !rough_ok(self.roughness_max)
            || self.roughness_min > self.roughness_max
        {
            return bad(
                "roughness_min/roughness_max",
                format!(
                    "are {}..{}; give 0 < min <= max <= 1",
                    self.roughness_min, self.roughness_max
                ),
            );
        }
        if !(0.0..=0.5).contains(&self.min_region_frac) {
            return bad(
                "min_region_frac",
                format!("is {}; give a fraction in [0, 0.5]", self.min_region_frac),
            );
        }
        if self.min_patch_px == 0
            || self.patch_size_px < self.min_patch_px
            || self.patch_size_px > self.size_px
        {
            return bad(
                "patch_size_px/min_patch_px",
                format!(
                    "are {} and {}; give 1 <= min_patch_px <= patch_size_px <= size_px",
                    self.patch_size_px, self.min_patch_px
                ),
            );
        }
        let a = &self.augment;
        if !(a.scale_min > 0.0 && a.scale_max >= a.scale_min && a.scale_max.is_finite()) {
            return bad(
                "augment.scale_min/scale_max",
                format!("are {}..{}; give 0 < min <= max", a.scale_min, a.scale_max),
            );
        }
        for (field, j) in [
            ("augment.brightness_jitter", a.brightness_jitter),
            ("augment.contrast_jitter", a.contrast_jitter),
            ("augment.channel_jitter", a.channel_jitter),
        ] {
            if !(0.0..1.0).contains(&j) {
                return bad(field, format!("is {j}; give a value in [0, 1)"));
            }
        }
        Ok(())
    }

    /// The shorter side textures are kept at in memory.
    pub fn texture_side(&self) -> u32 {
        if self.texture_side_px == 0 {
            self.size_px.saturating_mul(2)
        } else {
            self.texture_side_px
        }
    }

    /// The Bradley-Terry model of this config.
    pub fn bradley_terry(&self) -> BradleyTerry {
        BradleyTerry { beta: self.beta }
    }

    /// Patch sides tried in turn: `patch_size_px`, then 3/4 and 1/2 of the previous ones,
    /// down to `min_patch_px`.
    pub fn patch_sides(&self) -> Vec<u32> {
        let mut sides = vec![self.patch_size_px];
        let mut s = self.patch_size_px;
        loop {
            let next = if sides.len() % 2 == 1 {
                s * 3 / 4
            } else {
                s * 2 / 3
            };
            if next < self.min_patch_px || next == s {
                break;
            }
            sides.push(next);
            s = next;
        }
        if *sides.last().unwrap_or(&0) != self.min_patch_px {
            sides.push(self.min_patch_px);
        }
        sides
    }
}

/// A generated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The input image I.
    pub image: RgbImage,
    /// The hard label map S (label `l` is region `l`).
    pub labels: LabelMap,
    /// The target costmap C_T, row-major: `costs_by_label[label]` at each pixel.
    pub costmap: Vec<f32>,
    /// The cost of each region, drawn from G.
    pub costs_by_label: Vec<f32>,
    /// Index (into the bank) of each region's texture.
    pub textures_by_label: Vec<usize>,
    /// The scaled preference context Xi; each pair's terrains are label ids.
    pub context: PreferenceContext,
    /// For [`PatchSource::OtherCrop`]: the `(preferred, other)` patch images of each pair, in
    /// context order; their [`Patch::File`] names are [`patch_file_name`]s. Empty otherwise.
    pub patch_images: Vec<(RgbImage, RgbImage)>,
    /// The diamond-square roughness drawn for this scene.
    pub roughness: f32,
}

/// The file name of a context patch written for [`PatchSource::OtherCrop`], relative to the
/// sample's folder.
pub fn patch_file_name(index: u64, pair: usize, preferred: bool) -> String {
    let side = if preferred { "pref" } else { "other" };
    format!("{index:06}_patch{pair:02}_{side}.png")
}

/// The random stream of sample `index` of a dataset with seed `seed`: independent of the order
/// and the thread the samples are made in, so a resumed or parallel run gives the same bytes.
pub fn sample_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    rng
}

/// A patch side and every top-left position where a square of that side fits in a region.
type Placement = (u32, Vec<(u32, u32)>);

/// The largest of `sides` (tried in order) for which a square fits inside the region, and every
/// top-left position where it fits; `square_sides` is [`LabelMap::square_sides`] of the region.
fn place_patches(square_sides: &[u16], width: u32, sides: &[u32]) -> Option<Placement> {
    let largest = u32::from(square_sides.iter().copied().max().unwrap_or(0));
    let side = sides.iter().copied().find(|&s| s <= largest)?;
    let w = width as usize;
    let positions = square_sides
        .iter()
        .enumerate()
        .filter(|(_, &s)| u32::from(s) >= side)
        .map(|(i, _)| ((i % w) as u32 + 1 - side, (i / w) as u32 + 1 - side))
        .collect();
    Some((side, positions))
}

/// Generates sample `index` of a dataset with seed `seed`.
///
/// `cfg` must be valid ([`SynthConfig::validate`]) and the bank must hold at least `k_min`
/// terrain kinds.
pub fn generate_scene(
    bank: &TextureBank,
    cfg: &SynthConfig,
    seed: u64,
    index: u64,
) -> Result<Scene> {
    cfg.validate()?;
    let n_kinds = bank.kinds().len();
    if n_kinds < cfg.k_min {
        return Err(Error::TooFewKinds {
            available: n_kinds,
            needed: cfg.k_min,
        });
    }
    let mut rng = sample_rng(seed, index);
    let attempts = 8;
    let mut reason = String::new();
    for _ in 0..attempts {
        match try_scene(bank, cfg, index, &mut rng)? {
            Ok(scene) => return Ok(scene),
            Err(why) => reason = why,
        }
    }
    Err(Error::SceneFailed {
        index,
        attempts,
        reason,
    })
}

/// One attempt; the inner `Err` is a recoverable reason to redraw.
fn try_scene(
    bank: &TextureBank,
    cfg: &SynthConfig,
    index: u64,
    rng: &mut ChaCha8Rng,
) -> Result<std::result::Result<Scene, String>> {
    let size = cfg.size_px;
    let n_kinds = bank.kinds().len();
    let k = rng.gen_range(cfg.k_min..=cfg.k_max.min(n_kinds));
    let roughness = if cfg.roughness_max > cfg.roughness_min {
        rng.gen_range(cfg.roughness_min..cfg.roughness_max)
    } else {
        cfg.roughness_min
    };
    // Step 2: k masks.
    let labels = generate_label_map(
        size,
        size,
        &MaskConfig {
            k,
            roughness,
            min_region_frac: cfg.min_region_frac,
            max_attempts: cfg.mask_attempts,
        },
        rng,
    )?;
    // Steps 3-4: k distinct terrain kinds (one texture of each) and k costs from G.
    let (textures_by_label, costs_by_label) = draw_terrains(bank, cfg, k, rng);
    // Step 5: the image and the target costmap.
    let views: Vec<TextureView> = textures_by_label
        .iter()
        .map(|&t| TextureView::random(bank, t, &cfg.augment, rng))
        .collect();
    let image = render_image(bank, &labels, &views, cfg);
    let costmap: Vec<f32> = labels
        .labels()
        .iter()
        .map(|&l| costs_by_label[usize::from(l)])
        .collect();
    // Step 6: the context.
    let (context, patch_images) = match draw_context(
        bank,
        cfg,
        index,
        &labels,
        &textures_by_label,
        &costs_by_label,
        rng,
    ) {
        Ok(drawn) => drawn,
        Err(why) => return Ok(Err(why)),
    };
    Ok(Ok(Scene {
        image,
        labels,
        costmap,
        costs_by_label,
        textures_by_label,
        context,
        patch_images,
        roughness,
    }))
}

/// Steps 3-4 of a scene with `k` regions: `k` distinct terrain kinds (one texture of each)
/// and `k` costs from G; returns the texture and the cost of each label.
fn draw_terrains(
    bank: &TextureBank,
    cfg: &SynthConfig,
    k: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<usize>, Vec<f32>) {
    let n_kinds = bank.kinds().len();
    let kinds = index::sample(rng, n_kinds, k).into_vec();
    let textures_by_label: Vec<usize> = kinds
        .iter()
        .map(|&kind| {
            let of_kind = bank.textures_of_kind(kind);
            of_kind[rng.gen_range(0..of_kind.len())]
        })
        .collect();
    let g = &cfg.cost_set;
    let costs_by_label: Vec<f32> = if cfg.distinct_costs && g.len() >= k {
        index::sample(rng, g.len(), k)
            .into_iter()
            .map(|i| g[i])
            .collect()
    } else {
        (0..k).map(|_| g[rng.gen_range(0..g.len())]).collect()
    };
    (textures_by_label, costs_by_label)
}

/// A drawn context and its patch images, or why the scene cannot hold one.
type ContextDraw = std::result::Result<(PreferenceContext, Vec<(RgbImage, RgbImage)>), String>;

/// Step 6 of a scene: its context (and, for the `other_crop` patch source, the patch images);
/// the `Err` is a recoverable reason to redraw the scene.
fn draw_context(
    bank: &TextureBank,
    cfg: &SynthConfig,
    index: u64,
    labels: &LabelMap,
    textures_by_label: &[usize],
    costs_by_label: &[f32],
    rng: &mut ChaCha8Rng,
) -> ContextDraw {
    let size = cfg.size_px;
    let k = costs_by_label.len();
    // First where each region can hold a patch.
    let sides = cfg.patch_sides();
    let placements: Vec<Option<Placement>> = (0..k)
        .map(|l| place_patches(&labels.square_sides(l as u8), size, &sides))
        .collect();
    let usable: Vec<usize> = (0..k).filter(|&l| placements[l].is_some()).collect();
    if usable.len() < 2 {
        return Err(format!(
            "only {} of {k} regions can hold a {}-pixel patch",
            usable.len(),
            cfg.min_patch_px
        ));
    }
    let mut all_pairs = Vec::new();
    for (i, &a) in usable.iter().enumerate() {
        for &b in &usable[i + 1..] {
            all_pairs.push((a, b));
        }
    }
    let max_len = cfg.max_context_pairs.min(all_pairs.len());
    let len = rng.gen_range(1..=max_len);
    let chosen = index::sample(rng, all_pairs.len(), len).into_vec();
    let bt = cfg.bradley_terry();
    let mut pairs = Vec::with_capacity(len);
    let mut patch_images = Vec::new();
    for (pair_idx, &c) in chosen.iter().enumerate() {
        let (mut a, mut b) = all_pairs[c];
        if costs_by_label[a] > costs_by_label[b]
            || (costs_by_label[a] == costs_by_label[b] && rng.gen_bool(0.5))
        {
            std::mem::swap(&mut a, &mut b);
        }
        let mut patch_for = |label: usize, preferred: bool, rng: &mut ChaCha8Rng| -> Patch {
            let Some((side, positions)) = &placements[label] else {
                unreachable!("usable regions have placements");
            };
            match cfg.patch_source {
                PatchSource::Scene => {
                    let (x, y) = positions[rng.gen_range(0..positions.len())];
                    Patch::rect(x, y, *side, *side)
                }
                PatchSource::OtherCrop => {
                    let view =
                        TextureView::random(bank, textures_by_label[label], &cfg.augment, rng);
                    let img = view.render(bank, cfg.patch_size_px, cfg.patch_size_px);
                    if preferred {
                        patch_images.push((img, RgbImage::new(0, 0)));
                    } else if let Some(last) = patch_images.last_mut() {
                        last.1 = img;
                    }
                    Patch::file(patch_file_name(index, pair_idx, preferred))
                }
            }
        };
        let preferred = patch_for(a, true, rng);
        let other = patch_for(b, false, rng);
        let strength = bt.strength_from_gap(costs_by_label[b] - costs_by_label[a]);
        pairs.push(
            ScaledPreference::new(preferred, other, strength.clamp(0.0, 1.0))
                .with_terrains(a as u32, b as u32),
        );
    }
    Ok((PreferenceContext { pairs }, patch_images))
}

/// Paints every pixel from its region's texture view; with soft boundaries, pixels within
/// `blend_radius_px` of another region mix the views by the share of each label in the
/// surrounding box.
fn render_image(
    bank: &TextureBank,
    labels: &LabelMap,
    views: &[TextureView],
    cfg: &SynthConfig,
) -> RgbImage {
    let (w, h) = (labels.width(), labels.height());
    let r = cfg.blend_radius_px;
    if !cfg.soft_boundaries || r == 0 {
        return RgbImage::from_fn(w, h, |x, y| {
            to_rgb(views[usize::from(labels.get(x, y))].sample(bank, x, y))
        });
    }
    let integrals: Vec<IntegralImage> =
        (0..views.len()).map(|l| labels.integral(l as u8)).collect();
    RgbImage::from_fn(w, h, |x, y| {
        let x0 = x.saturating_sub(r);
        let y0 = y.saturating_sub(r);
        let x1 = (x + r + 1).min(w);
        let y1 = (y + r + 1).min(h);
        let (bw, bh) = ((x1 - x0) as usize, (y1 - y0) as usize);
        let area = (bw * bh) as u32;
        let own = usize::from(labels.get(x, y));
        if integrals[own].rect_sum(x0 as usize, y0 as usize, bw, bh) == area {
            return to_rgb(views[own].sample(bank, x, y));
        }
        let mut acc = [0.0f32; 3];
        for (l, ii) in integrals.iter().enumerate() {
            let count = ii.rect_sum(x0 as usize, y0 as usize, bw, bh);
            if count > 0 {
                let weight = count as f32 / area as f32;
                let c = views[l].sample(bank, x, y);
                for ch in 0..3 {
                    acc[ch] += weight * c[ch];
                }
            }
        }
        to_rgb(acc)
    })
}
