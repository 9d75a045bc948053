//! The built-in procedural texture bank: fractal value noise through per-kind colour palettes,
//! so that synthesis works on a fresh machine with no photos.

use image::RgbImage;

use crate::texture::{sha256_hex, to_rgb, Texture, TextureBank};
use crate::Result;

/// One procedural terrain kind.
struct KindSpec {
    name: &'static str,
    /// Dark, middle and light colours the noise value runs through.
    palette: [[f32; 3]; 3],
    /// Lattice cells across the texture at the coarsest octave.
    base_cells: f32,
    /// Octaves of value noise.
    octaves: u32,
    /// Amplitude kept per octave.
    persistence: f32,
    /// Fraction of cells of a fine lattice that carry a stone or leaf speckle.
    speckle: f32,
    /// Colour of the speckles.
    speckle_colour: [f32; 3],
    /// Spacing, in pixels, of a dark grid (paving joints); 0 for none.
    grid_px: u32,
    /// Stretch of the noise along x (ripples, tracks); 1 for isotropic.
    stretch: f32,
}

const KINDS: &[KindSpec] = &[
    KindSpec {
        name: "grass",
        palette: [
            [40.0, 80.0, 25.0],
            [75.0, 125.0, 40.0],
            [130.0, 170.0, 70.0],
        ],
        base_cells: 6.0,
        octaves: 6,
        persistence: 0.65,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "sand",
        palette: [
            [170.0, 145.0, 100.0],
            [205.0, 180.0, 135.0],
            [230.0, 210.0, 170.0],
        ],
        base_cells: 3.0,
        octaves: 5,
        persistence: 0.45,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 6.0,
    },
    KindSpec {
        name: "snow",
        palette: [
            [185.0, 195.0, 210.0],
            [225.0, 232.0, 240.0],
            [250.0, 252.0, 255.0],
        ],
        base_cells: 3.0,
        octaves: 4,
        persistence: 0.4,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "mud",
        palette: [[45.0, 32.0, 22.0], [80.0, 60.0, 40.0], [115.0, 95.0, 70.0]],
        base_cells: 4.0,
        octaves: 5,
        persistence: 0.55,
        speckle: 0.02,
        speckle_colour: [130.0, 120.0, 100.0],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "rock",
        palette: [
            [70.0, 68.0, 66.0],
            [120.0, 117.0, 112.0],
            [175.0, 170.0, 162.0],
        ],
        base_cells: 5.0,
        octaves: 7,
        persistence: 0.7,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "gravel",
        palette: [
            [95.0, 90.0, 85.0],
            [140.0, 135.0, 128.0],
            [185.0, 180.0, 172.0],
        ],
        base_cells: 24.0,
        octaves: 3,
        persistence: 0.6,
        speckle: 0.35,
        speckle_colour: [205.0, 200.0, 190.0],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "asphalt",
        palette: [[35.0, 35.0, 38.0], [58.0, 58.0, 62.0], [85.0, 85.0, 90.0]],
        base_cells: 40.0,
        octaves: 3,
        persistence: 0.5,
        speckle: 0.1,
        speckle_colour: [110.0, 110.0, 112.0],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "clay",
        palette: [
            [140.0, 70.0, 40.0],
            [180.0, 100.0, 60.0],
            [210.0, 140.0, 95.0],
        ],
        base_cells: 4.0,
        octaves: 4,
        persistence: 0.5,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "moss",
        palette: [
            [50.0, 65.0, 20.0],
            [95.0, 115.0, 35.0],
            [150.0, 160.0, 60.0],
        ],
        base_cells: 10.0,
        octaves: 5,
        persistence: 0.6,
        speckle: 0.05,
        speckle_colour: [170.0, 175.0, 90.0],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "dry_leaves",
        palette: [
            [90.0, 50.0, 20.0],
            [150.0, 90.0, 35.0],
            [200.0, 140.0, 60.0],
        ],
        base_cells: 16.0,
        octaves: 4,
        persistence: 0.7,
        speckle: 0.25,
        speckle_colour: [185.0, 110.0, 30.0],
        grid_px: 0,
        stretch: 1.0,
    },
    KindSpec {
        name: "paving_stones",
        palette: [
            [120.0, 112.0, 105.0],
            [155.0, 148.0, 138.0],
            [185.0, 178.0, 168.0],
        ],
        base_cells: 8.0,
        octaves: 4,
        persistence: 0.5,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 24,
        stretch: 1.0,
    },
    KindSpec {
        name: "water",
        palette: [
            [20.0, 45.0, 70.0],
            [35.0, 75.0, 105.0],
            [70.0, 115.0, 140.0],
        ],
        base_cells: 2.0,
        octaves: 4,
        persistence: 0.5,
        speckle: 0.0,
        speckle_colour: [0.0; 3],
        grid_px: 0,
        stretch: 3.0,
    },
];

/// Names of the procedural kinds, in bank order.
pub fn procedural_kind_names() -> Vec<&'static str> {
    KINDS.iter().map(|k| k.name).collect()
}

/// A 32-bit integer hash of a lattice point (the "lowbias32" finaliser of Chris Wellons).
#[inline]
fn hash(x: i32, y: i32, salt: u32) -> u32 {
    let mut h = (x as u32)
        .wrapping_mul(0x8da6_b343)
        .wrapping_add((y as u32).wrapping_mul(0xd816_3841))
        .wrapping_add(salt.wrapping_mul(0xcb1a_b31f));
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

#[inline]
fn unit(h: u32) -> f32 {
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Smoothly interpolated lattice noise in [0, 1].
fn value_noise(x: f32, y: f32, salt: u32) -> f32 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i32, y0 as i32);
    let a = unit(hash(ix, iy, salt));
    let b = unit(hash(ix + 1, iy, salt));
    let c = unit(hash(ix, iy + 1, salt));
    let d = unit(hash(ix + 1, iy + 1, salt));
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn render_kind(spec: &KindSpec, side_px: u32, salt: u32) -> RgbImage {
    let side = side_px as f32;
    RgbImage::from_fn(side_px, side_px, |x, y| {
        let (fx, fy) = (x as f32 / side, y as f32 / side);
        let mut value = 0.0;
        let mut amplitude = 1.0;
        let mut total = 0.0;
        let mut cells = spec.base_cells;
        for octave in 0..spec.octaves {
            value += amplitude
                * value_noise(
                    fx * cells / spec.stretch,
                    fy * cells,
                    salt.wrapping_add(octave),
                );
            total += amplitude;
            amplitude *= spec.persistence;
            cells *= 2.0;
        }
        let t = (value / total).clamp(0.0, 1.0);
        // Stretch the contrast around the middle so the palette's ends are reached.
        let t = ((t - 0.5) * 1.8 + 0.5).clamp(0.0, 1.0);
        let mut colour = if t < 0.5 {
            lerp3(spec.palette[0], spec.palette[1], t * 2.0)
        } else {
            lerp3(spec.palette[1], spec.palette[2], t * 2.0 - 2.0 * 0.5)
        };
        if spec.speckle > 0.0 {
            // A fine lattice of cells, some of which hold a round speckle.
            let cell_px = 5.0f32;
            let (cx, cy) = ((x as f32 / cell_px).floor(), (y as f32 / cell_px).floor());
            let h = hash(cx as i32, cy as i32, salt ^ 0x5bd1_e995);
            if unit(h) < spec.speckle {
                let ox = (cx + 0.2 + 0.6 * unit(hash(cx as i32, cy as i32, salt ^ 1))) * cell_px;
                let oy = (cy + 0.2 + 0.6 * unit(hash(cx as i32, cy as i32, salt ^ 2))) * cell_px;
                let (dx, dy) = (x as f32 + 0.5 - ox, y as f32 + 0.5 - oy);
                let r = 1.0 + 1.5 * unit(hash(cx as i32, cy as i32, salt ^ 3));
                if dx * dx + dy * dy < r * r {
                    colour = lerp3(colour, spec.speckle_colour, 0.8);
                }
            }
        }
        if let Some(row) = y.checked_div(spec.grid_px) {
            // Running bond: every other row is offset by half a stone.
            let xo = x + (row % 2) * spec.grid_px / 2;
            if y % spec.grid_px < 2 || xo % (spec.grid_px * 3 / 2) < 2 {
                colour = lerp3(colour, [60.0, 55.0, 50.0], 0.85);
            }
        }
        to_rgb(colour)
    })
}

/// The procedural bank: one `side_px x side_px` texture per kind (12 kinds), named `KIND_01`.
/// `seed` varies the noise; the same seed gives the same pixels.
pub fn procedural_bank(side_px: u32, seed: u64) -> Result<TextureBank> {
    let textures = KINDS
        .iter()
        .enumerate()
        .map(|(i, spec)| {
            let salt = (seed as u32) ^ ((seed >> 32) as u32).rotate_left(7) ^ (i as u32 * 7919);
            let image = render_kind(spec, side_px.max(8), salt);
            Texture {
                name: format!("{}_01", spec.name),
                kind: spec.name.to_owned(),
                file: None,
                sha256: sha256_hex(image.as_raw()),
                source_size: (image.width(), image.height()),
                image,
            }
        })
        .collect();
    TextureBank::from_textures(textures)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bank_has_at_least_eight_distinct_kinds() {
        let bank = procedural_bank(64, 1).expect("bank");
        assert!(bank.kinds().len() >= 8);
        // Kinds differ in mean colour.
        let means: Vec<[f32; 3]> = bank
            .textures()
            .iter()
            .map(|t| {
                let n = (t.image.width() * t.image.height()) as f32;
                let mut m = [0.0f32; 3];
                for p in t.image.pixels() {
                    for (mc, &pc) in m.iter_mut().zip(&p.0) {
                        *mc += f32::from(pc) / n;
                    }
                }
                m
            })
            .collect();
        for i in 0..means.len() {
            for j in i + 1..means.len() {
                let d: f32 = (0..3).map(|c| (means[i][c] - means[j][c]).abs()).sum();
                assert!(d > 10.0, "kinds {i} and {j} look alike");
            }
        }
    }

    #[test]
    fn same_seed_same_pixels() {
        let a = procedural_bank(32, 5).expect("bank");
        let b = procedural_bank(32, 5).expect("bank");
        assert_eq!(a.texture(3).image, b.texture(3).image);
    }
}
