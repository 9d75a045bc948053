//! Deterministic fractal costmaps (octaves of bilinear value noise) for benchmarks, tests and
//! the scikit-image comparison.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{CostGrid, Result};

/// A `width x height` fractal costmap with costs in `[0.05, 1]` (cell size 1 m): octaves of
/// bilinear value noise at periods 128, 64, ..., 2 cells with amplitude halving per octave,
/// normalised to `[0, 1]`, squared for contrast and mapped to `0.05 + 0.95 v`. Same seed and
/// size, same bytes (only IEEE arithmetic, no transcendental functions).
pub fn fractal_costmap(width: usize, height: usize, seed: u64) -> Result<CostGrid> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut acc = vec![0.0f64; width * height];
    let mut period = 128usize;
    let mut amplitude = 1.0f64;
    while period >= 2 {
        let (nx, ny) = (width / period + 2, height / period + 2);
        let knots: Vec<f64> = (0..nx * ny).map(|_| rng.gen::<f64>()).collect();
        let inv = 1.0 / period as f64;
        for y in 0..height {
            let (ky, fy) = (y / period, (y % period) as f64 * inv);
            for x in 0..width {
                let (kx, fx) = (x / period, (x % period) as f64 * inv);
                let k00 = knots[ky * nx + kx];
                let k10 = knots[ky * nx + kx + 1];
                let k01 = knots[(ky + 1) * nx + kx];
                let k11 = knots[(ky + 1) * nx + kx + 1];
                let top = k00 + (k10 - k00) * fx;
                let bottom = k01 + (k11 - k01) * fx;
                acc[y * width + x] += amplitude * (top + (bottom - top) * fy);
            }
        }
        period /= 2;
        amplitude *= 0.5;
    }
    let (lo, hi) = acc
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let span = if hi > lo { hi - lo } else { 1.0 };
    let costs = acc
        .iter()
        .map(|&v| {
            let n = (v - lo) / span;
            (0.05 + 0.95 * n * n) as f32
        })
        .collect();
    CostGrid::new(width, height, costs, 1.0)
}
