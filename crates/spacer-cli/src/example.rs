//! The shipped demo example, made by this code: a procedural overhead terrain image (grass, an
//! asphalt road, a mud pond, gravel) and a preference context over it. `spacer make-example`
//! regenerates `data/examples/demo/` byte for byte from a seed.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spacer_prefs::{Patch, PreferenceContext, ScaledPreference};

/// Terrain classes of the example image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExampleTerrain {
    /// Short grass.
    Grass,
    /// An asphalt road.
    Asphalt,
    /// Wet mud.
    Mud,
    /// Loose gravel.
    Gravel,
}

/// The example: image, per-pixel terrain labels, preference context and a start and goal.
#[derive(Debug, Clone)]
pub struct Example {
    /// The terrain image.
    pub image: RgbImage,
    /// Row-major terrain label of each pixel.
    pub labels: Vec<ExampleTerrain>,
    /// Preferences over the example's terrains (patch rectangles in the image).
    pub context: PreferenceContext,
    /// Start pixel `(x, y)` of the demo plan.
    pub start_px: (u32, u32),
    /// Goal pixel `(x, y)` of the demo plan.
    pub goal_px: (u32, u32),
}

/// Parameters of the example.
#[derive(Debug, Clone, Copy)]
pub struct ExampleConfig {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Seed of the textures.
    pub seed: u64,
}

impl Default for ExampleConfig {
    fn default() -> Self {
        Self {
            width: 256,
            height: 256,
            seed: 7,
        }
    }
}

/// Smooth value noise on a lattice of `cell` pixels, values in [0, 1].
struct ValueNoise {
    lattice: Vec<f32>,
    n: usize,
    cell: f32,
}

impl ValueNoise {
    fn new(rng: &mut ChaCha8Rng, size: u32, cell: f32) -> Self {
        let n = (size as f32 / cell).ceil() as usize + 2;
        let lattice = (0..n * n).map(|_| rng.gen::<f32>()).collect();
        Self { lattice, n, cell }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let (gx, gy) = (x / self.cell, y / self.cell);
        let (ix, iy) = (gx.floor() as usize, gy.floor() as usize);
        let (fx, fy) = (gx - ix as f32, gy - iy as f32);
        let s = |t: f32| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (s(fx), s(fy));
        let v = |i: usize, j: usize| self.lattice[(j.min(self.n - 1)) * self.n + i.min(self.n - 1)];
        let top = v(ix, iy) + sx * (v(ix + 1, iy) - v(ix, iy));
        let bottom = v(ix, iy + 1) + sx * (v(ix + 1, iy + 1) - v(ix, iy + 1));
        top + sy * (bottom - top)
    }
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + t * (b[0] - a[0]),
        a[1] + t * (b[1] - a[1]),
        a[2] + t * (b[2] - a[2]),
    ]
}

/// Builds the example. Same config, same image (pixel for pixel).
pub fn build_example(cfg: &ExampleConfig) -> Example {
    let (w, h) = (cfg.width.max(64), cfg.height.max(64));
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let size = w.max(h);
    let coarse = ValueNoise::new(&mut rng, size, 24.0);
    let medium = ValueNoise::new(&mut rng, size, 7.0);
    let fine = ValueNoise::new(&mut rng, size, 2.0);
    let (wf, hf) = (w as f32, h as f32);
    // The road: a band along a cubic-ish curve from the bottom-left to the top-right corner
    // that bows out to the left and top, around the pond.
    let road_y_at = |x: f32| -> f32 {
        let t = x / wf;
        hf * (0.92 - 0.55 * t.powf(0.45) - 0.25 * t)
    };
    let pond_c = (0.6 * wf, 0.62 * hf);
    let pond_r = 0.26 * wf.min(hf);
    let gravel_c = (0.2 * wf, 0.25 * hf);
    let gravel_r = 0.13 * wf.min(hf);
    let road_half = 0.045 * hf;

    let mut labels = Vec::with_capacity((w * h) as usize);
    let image = RgbImage::from_fn(w, h, |x, y| {
        let (xf, yf) = (x as f32 + 0.5, y as f32 + 0.5);
        let c = coarse.at(xf, yf);
        let m = medium.at(xf, yf);
        let f = fine.at(xf, yf);
        let wobble = 10.0 * (c - 0.5);
        let pond_d = ((xf - pond_c.0).powi(2) + (yf - pond_c.1).powi(2)).sqrt() + wobble * 1.6;
        let gravel_d = ((xf - gravel_c.0).powi(2) + (yf - gravel_c.1).powi(2)).sqrt() + wobble;
        let road_d = (yf - road_y_at(xf)).abs();
        let (label, rgb) = if road_d < road_half {
            let base = mix([70.0, 70.0, 74.0], [105.0, 104.0, 108.0], 0.5 * m + 0.5 * f);
            let lane = if road_d < 1.0 && (x / 8) % 2 == 0 {
                1.0
            } else {
                0.0
            };
            (
                ExampleTerrain::Asphalt,
                mix(base, [220.0, 210.0, 150.0], lane * 0.8),
            )
        } else if pond_d < pond_r {
            let wet = ((pond_r - pond_d) / pond_r).clamp(0.0, 1.0);
            let base = mix([112.0, 84.0, 52.0], [74.0, 54.0, 34.0], wet * 0.7 + 0.3 * m);
            (
                ExampleTerrain::Mud,
                mix(base, [50.0, 44.0, 40.0], 0.35 * f * wet),
            )
        } else if gravel_d < gravel_r {
            let speck = if f > 0.62 { 1.0 } else { 0.0 };
            let base = mix([170.0, 160.0, 140.0], [135.0, 126.0, 112.0], m);
            (
                ExampleTerrain::Gravel,
                mix(base, [215.0, 208.0, 195.0], speck * 0.7),
            )
        } else {
            let base = mix([60.0, 118.0, 42.0], [98.0, 150.0, 60.0], c);
            let blades = mix(base, [38.0, 88.0, 30.0], 0.6 * f * (0.5 + m));
            (ExampleTerrain::Grass, blades)
        };
        labels.push(label);
        Rgb([rgb[0] as u8, rgb[1] as u8, rgb[2] as u8])
    });

    let patch = 16u32;
    let rect_at = |cx: f32, cy: f32| {
        let x = (cx as u32).saturating_sub(patch / 2).min(w - patch);
        let y = (cy as u32).saturating_sub(patch / 2).min(h - patch);
        Patch::rect(x, y, patch, patch)
    };
    let road_x = 0.8 * wf;
    let asphalt = rect_at(road_x, road_y_at(road_x));
    let grass = rect_at(0.88 * wf, 0.85 * hf);
    let mud = rect_at(pond_c.0, pond_c.1);
    let gravel = rect_at(gravel_c.0, gravel_c.1);
    let context = PreferenceContext {
        pairs: vec![
            ScaledPreference::new(asphalt.clone(), grass.clone(), 0.6),
            ScaledPreference::new(grass.clone(), mud.clone(), 0.9),
            ScaledPreference::new(gravel, mud, 0.7),
        ],
    };
    Example {
        image,
        labels,
        context,
        start_px: ((0.08 * wf) as u32, (0.9 * hf) as u32),
        goal_px: ((0.92 * wf) as u32, (0.12 * hf) as u32),
    }
}
