//! Diamond-square fractal heightmaps (Fournier, Fussell and Carpenter 1982).

use rand::Rng;

/// A square heightmap of side `2^level + 1`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Heightmap {
    side: usize,
    values: Vec<f32>,
}

impl Heightmap {
    /// Side length in samples (`2^level + 1`).
    pub fn side(&self) -> usize {
        self.side
    }

    /// The height at column `x`, row `y`.
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.values[y * self.side + x]
    }

    /// All heights, row-major.
    pub fn values(&self) -> &[f32] {
        &self.values
    }
}

/// A uniform draw in [-1, 1) from 24 random bits (one `u32` per draw; cheaper than
/// `gen_range`, which dominates diamond-square's cost otherwise).
#[inline]
fn unit_noise(rng: &mut impl Rng) -> f32 {
    (rng.next_u32() >> 8) as f32 * (2.0 / 16_777_216.0) - 1.0
}

/// The smallest level `n` such that `2^n + 1 >= side_px`.
pub fn level_for_side(side_px: usize) -> u32 {
    let mut level = 0u32;
    while (1usize << level) + 1 < side_px {
        level += 1;
    }
    level
}

/// Runs diamond-square on a grid of side `2^level + 1`.
///
/// The four corners start uniform in [-1, 1]; at each halving of the step the random
/// displacement's amplitude is multiplied by `roughness` (in (0, 1]), so a higher roughness keeps
/// more energy at fine scales and gives more ragged contours.
pub fn diamond_square(level: u32, roughness: f32, rng: &mut impl Rng) -> Heightmap {
    assert!(level <= 14, "diamond-square level {level} is too large");
    let side = (1usize << level) + 1;
    let mut values = vec![0.0f32; side * side];
    let last = side - 1;
    for &(x, y) in &[(0, 0), (last, 0), (0, last), (last, last)] {
        values[y * side + x] = unit_noise(rng);
    }
    let mut step = last;
    let mut amplitude = 1.0f32;
    while step > 1 {
        let half = step / 2;
        // Square step: centre of each square = mean of its corners + noise.
        let mut y = 0;
        while y < last {
            let mut x = 0;
            while x < last {
                let mean = 0.25
                    * (values[y * side + x]
                        + values[y * side + x + step]
                        + values[(y + step) * side + x]
                        + values[(y + step) * side + x + step]);
                values[(y + half) * side + x + half] = mean + amplitude * unit_noise(rng);
                x += step;
            }
            y += step;
        }
        // Diamond step: edge midpoints = mean of the (up to four) diamond neighbours + noise.
        let mut y = 0;
        while y <= last {
            let mut x = if (y / half).is_multiple_of(2) {
                half
            } else {
                0
            };
            while x <= last {
                let mut sum = 0.0f32;
                let mut n = 0.0f32;
                if x >= half {
                    sum += values[y * side + x - half];
                    n += 1.0;
                }
                if x + half <= last {
                    sum += values[y * side + x + half];
                    n += 1.0;
                }
                if y >= half {
                    sum += values[(y - half) * side + x];
                    n += 1.0;
                }
                if y + half <= last {
                    sum += values[(y + half) * side + x];
                    n += 1.0;
                }
                values[y * side + x] = sum / n + amplitude * unit_noise(rng);
                x += step;
            }
            y += half;
        }
        step = half;
        amplitude *= roughness;
    }
    Heightmap { side, values }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn level_covers_side() {
        assert_eq!(level_for_side(129), 7);
        assert_eq!(level_for_side(128), 7);
        assert_eq!(level_for_side(130), 8);
        assert_eq!(level_for_side(2), 0);
    }

    #[test]
    fn every_sample_is_written_and_finite() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let map = diamond_square(5, 0.6, &mut rng);
        assert_eq!(map.side(), 33);
        assert!(map.values().iter().all(|v| v.is_finite()));
        // Not a constant field.
        let first = map.get(0, 0);
        assert!(map.values().iter().any(|&v| (v - first).abs() > 1e-3));
    }
}
