//! The simulated operator: seeded patch "clicks" inside ground-truth class regions, turned into a
//! scaled preference context consistent with a setting's costs.

use image::GrayImage;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use spacer_prefs::{Patch, PreferenceContext, ScaledPreference};

use crate::error::{Error, Result};
use crate::prefs_bridge;
use crate::settings::ClassCosts;

/// How the operator clicks.
#[derive(Debug, Clone, Copy)]
pub struct ClickConfig {
    /// Side of a clicked square patch in working-resolution pixels (the largest tried first).
    pub patch_px: u32,
    /// Smallest side tried when no window of `patch_px` is pure enough.
    pub min_patch_px: u32,
    /// Fraction of a patch's pixels that must carry the clicked class.
    pub min_purity: f32,
    /// Step between candidate window positions in pixels.
    pub stride_px: u32,
}

impl Default for ClickConfig {
    fn default() -> Self {
        ClickConfig {
            patch_px: 32,
            min_patch_px: 8,
            min_purity: 0.9,
            stride_px: 4,
        }
    }
}

/// One clicked patch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Click {
    /// The class the operator meant (read from the labels; never shown to a method except as
    /// the terrain id of the context and, for the methods given more information, its cost).
    pub class_id: u8,
    /// Left column in pixels.
    pub x: u32,
    /// Top row in pixels.
    pub y: u32,
    /// Side of the square in pixels.
    pub size: u32,
}

/// How many pairs the operator gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ContextLength {
    /// One pair per adjacent couple of the present ordering (n - 1 pairs for n classes).
    Chain,
    /// Exactly this many pairs: the chain first (truncated if longer), then pairs two, three, ...
    /// steps apart in the ordering, each with freshly clicked patches; capped at the context
    /// maximum of spacer-prefs.
    Pairs(usize),
}

/// A pair as the simulated operator states it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ClickedPair {
    /// The patch of the preferred (cheaper) class.
    pub preferred: Click,
    /// The patch of the other class.
    pub other: Click,
    /// The strength, from the Bradley-Terry forward model on the raw costs of the two classes.
    pub strength: f32,
}

/// A simulated operator's context.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SimulatedContext {
    /// The classes the operator could click, most preferred first.
    pub present: Vec<u8>,
    /// The pairs.
    pub pairs: Vec<ClickedPair>,
}

impl SimulatedContext {
    /// The same pairs with every strength set to `strength` (1 for the ordering-only baseline).
    pub(crate) fn with_uniform_strength(&self, strength: f32) -> SimulatedContext {
        SimulatedContext {
            present: self.present.clone(),
            pairs: self
                .pairs
                .iter()
                .map(|p| ClickedPair { strength, ..*p })
                .collect(),
        }
    }

    /// Every distinct click of the context with its class.
    pub(crate) fn clicks(&self) -> Vec<Click> {
        let mut out: Vec<Click> = Vec::new();
        for p in &self.pairs {
            for c in [p.preferred, p.other] {
                if !out.contains(&c) {
                    out.push(c);
                }
            }
        }
        out
    }
}

/// Summed-area table of one class's indicator over a label image.
struct ClassIntegral {
    w: usize,
    sums: Vec<u32>,
}

impl ClassIntegral {
    fn new(labels: &GrayImage, class_id: u8) -> Self {
        let (w, h) = (labels.width() as usize, labels.height() as usize);
        let mut sums = vec![0u32; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0u32;
            for x in 0..w {
                row += u32::from(labels.get_pixel(x as u32, y as u32).0[0] == class_id);
                sums[(y + 1) * (w + 1) + x + 1] = sums[y * (w + 1) + x + 1] + row;
            }
        }
        ClassIntegral { w, sums }
    }

    fn count(&self, x: u32, y: u32, size: u32) -> u32 {
        let stride = self.w + 1;
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = (x0 + size as usize, y0 + size as usize);
        self.sums[y1 * stride + x1] + self.sums[y0 * stride + x0]
            - self.sums[y0 * stride + x1]
            - self.sums[y1 * stride + x0]
    }
}

/// All window positions of side `size` whose purity for the class reaches `min_purity`,
/// row-major.
fn pure_windows(
    integral: &ClassIntegral,
    w: u32,
    h: u32,
    size: u32,
    stride: u32,
    min_purity: f32,
) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    if size > w || size > h {
        return out;
    }
    let need = (min_purity * (size * size) as f32).ceil() as u32;
    let mut y = 0;
    while y + size <= h {
        let mut x = 0;
        while x + size <= w {
            if integral.count(x, y, size) >= need {
                out.push((x, y));
            }
            x += stride.max(1);
        }
        y += stride.max(1);
    }
    out
}

/// Where one class can be clicked.
#[derive(Debug, Clone)]
pub struct ClassSites {
    /// The class.
    pub class_id: u8,
    /// The largest patch side with a pure window.
    pub size: u32,
    /// Top-left corners of the pure windows of that side, row-major.
    pub windows: Vec<(u32, u32)>,
}

/// Where the operator can click each class: per class, the largest patch size with a pure
/// window and the windows at that size.
#[derive(Debug, Clone)]
pub struct ClickSites {
    /// The classes that have at least one window.
    pub sites: Vec<ClassSites>,
}

impl ClickSites {
    /// Finds the click sites of the given classes in a label image.
    pub fn find(labels: &GrayImage, classes: &[u8], cfg: &ClickConfig) -> Self {
        let (w, h) = labels.dimensions();
        let mut sites = Vec::new();
        for &c in classes {
            let integral = ClassIntegral::new(labels, c);
            let mut size = cfg.patch_px;
            while size >= cfg.min_patch_px.max(1) {
                let windows = pure_windows(&integral, w, h, size, cfg.stride_px, cfg.min_purity);
                if !windows.is_empty() {
                    sites.push(ClassSites {
                        class_id: c,
                        size,
                        windows,
                    });
                    break;
                }
                size /= 2;
            }
        }
        ClickSites { sites }
    }

    /// The classes that can be clicked.
    pub fn classes(&self) -> Vec<u8> {
        self.sites.iter().map(|s| s.class_id).collect()
    }

    fn click(&self, class_id: u8, rng: &mut ChaCha8Rng) -> Option<Click> {
        let site = self.sites.iter().find(|s| s.class_id == class_id)?;
        let (x, y) = site.windows[rng.gen_range(0..site.windows.len())];
        Some(Click {
            class_id,
            x,
            y,
            size: site.size,
        })
    }
}

/// Simulates an operator who knows the setting's costs and clicks patches of the classes visible
/// in the image. Returns `None` when fewer than two classes can be clicked.
pub(crate) fn simulate_operator(
    sites: &ClickSites,
    costs: &ClassCosts,
    length: ContextLength,
    bt: &spacer_prefs::BradleyTerry,
    rng: &mut ChaCha8Rng,
) -> Option<SimulatedContext> {
    // The present classes in the ordering's order (most preferred first).
    let clickable = sites.classes();
    let present: Vec<u8> = costs
        .class_ids
        .iter()
        .copied()
        .filter(|c| clickable.contains(c))
        .collect();
    if present.len() < 2 {
        return None;
    }
    let n = present.len();
    let max_pairs = prefs_bridge::max_context_pairs();
    let wanted = match length {
        ContextLength::Chain => n - 1,
        ContextLength::Pairs(k) => k.max(1),
    }
    .min(max_pairs);
    // Candidate couples: adjacent first, then two apart, ... then cycle again with new clicks.
    let mut couples = Vec::new();
    for step in 1..n {
        for i in 0..n - step {
            couples.push((i, i + step));
        }
    }
    let mut pairs = Vec::with_capacity(wanted);
    let mut k = 0;
    while pairs.len() < wanted {
        let (i, j) = couples[k % couples.len()];
        k += 1;
        let (a, b) = (present[i], present[j]);
        let (Some(pa), Some(pb)) = (sites.click(a, rng), sites.click(b, rng)) else {
            return None;
        };
        let (Some(ha), Some(hb)) = (costs.raw_cost(a), costs.raw_cost(b)) else {
            return None;
        };
        let strength = prefs_bridge::strength_from_gap(bt, (hb - ha) as f32);
        pairs.push(ClickedPair {
            preferred: pa,
            other: pb,
            strength,
        });
    }
    Some(SimulatedContext { present, pairs })
}

/// The operator's context as spacer-prefs sees it: rectangle patches in the image, with the
/// clicked class ids as terrain ids.
pub(crate) fn to_preference_context(sim: &SimulatedContext) -> Result<PreferenceContext> {
    let pairs = sim
        .pairs
        .iter()
        .map(|p| {
            let rect = |c: &Click| Patch::rect(c.x, c.y, c.size, c.size);
            ScaledPreference::new(rect(&p.preferred), rect(&p.other), p.strength)
                .with_terrains(u32::from(p.preferred.class_id), u32::from(p.other.class_id))
        })
        .collect();
    PreferenceContext::new(pairs).map_err(|source| Error::Prefs {
        what: "the simulated operator's context is invalid",
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn two_class_labels() -> GrayImage {
        GrayImage::from_fn(64, 64, |x, _| image::Luma([if x < 40 { 1 } else { 2 }]))
    }

    #[test]
    fn windows_are_pure() {
        let labels = two_class_labels();
        let sites = ClickSites::find(&labels, &[1, 2, 3], &ClickConfig::default());
        assert_eq!(sites.classes(), vec![1, 2]);
        for site in &sites.sites {
            let (c, size) = (&site.class_id, site.size);
            for &(x, y) in &site.windows {
                let mut n = 0;
                for yy in y..y + size {
                    for xx in x..x + size {
                        n += u32::from(labels.get_pixel(xx, yy).0[0] == *c);
                    }
                }
                assert!(n as f32 >= 0.9 * (size * size) as f32);
            }
        }
        // class 2 is 24 px wide: a 32 px window cannot be 90 % pure, 16 px can.
        assert_eq!(sites.sites[1].size, 16);
    }

    #[test]
    fn clicks_are_seeded() {
        let labels = two_class_labels();
        let sites = ClickSites::find(&labels, &[1, 2], &ClickConfig::default());
        let pick = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..5).map(|_| sites.click(1, &mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(pick(7), pick(7));
        assert_ne!(pick(7), pick(8));
    }
}
