//! Texture banks (terrain photos or procedural textures) and cheap augmented crops of them.

use std::path::{Path, PathBuf};

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::{Error, Result};

/// Smallest side, in pixels, of a texture photo the bank accepts.
pub const MIN_TEXTURE_SIDE_PX: u32 = 32;

/// One texture of a bank, decoded once and kept (downscaled) in memory.
#[derive(Debug, Clone)]
pub struct Texture {
    /// Name, e.g. `grass_01` (the file stem for photos).
    pub name: String,
    /// Terrain kind, e.g. `grass`: the name before its `_NN` suffix.
    pub kind: String,
    /// The source file, `None` for a procedural texture.
    pub file: Option<PathBuf>,
    /// Hex SHA-256 of the file's bytes (of the pixels for a procedural texture).
    pub sha256: String,
    /// Size of the source before downscaling, `(width, height)`.
    pub source_size: (u32, u32),
    /// The pixels kept in memory.
    pub image: RgbImage,
}

/// A set of textures grouped by terrain kind.
#[derive(Debug, Clone)]
pub struct TextureBank {
    textures: Vec<Texture>,
    kinds: Vec<String>,
    by_kind: Vec<Vec<usize>>,
}

/// The terrain kind of a texture file name: the stem before a trailing `_NN` (digits), or the
/// whole stem when it has no such suffix. `grass_01.jpg` -> `grass`, `paving_stones_2.png` ->
/// `paving_stones`.
pub fn kind_from_file_name(file_name: &str) -> String {
    let stem = Path::new(file_name)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    match stem.rsplit_once('_') {
        Some((kind, digits))
            if !kind.is_empty()
                && !digits.is_empty()
                && digits.bytes().all(|b| b.is_ascii_digit()) =>
        {
            kind.to_owned()
        }
        _ => stem,
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

impl TextureBank {
    /// A bank from already built textures (sorted by name); errors when empty.
    pub fn from_textures(mut textures: Vec<Texture>) -> Result<Self> {
        if textures.is_empty() {
            return Err(Error::NoTextures {
                path: PathBuf::from("<empty bank>"),
            });
        }
        textures.sort_by(|a, b| a.name.cmp(&b.name));
        let mut kinds: Vec<String> = textures.iter().map(|t| t.kind.clone()).collect();
        kinds.sort();
        kinds.dedup();
        let by_kind = kinds
            .iter()
            .map(|k| {
                textures
                    .iter()
                    .enumerate()
                    .filter(|(_, t)| &t.kind == k)
                    .map(|(i, _)| i)
                    .collect()
            })
            .collect();
        Ok(Self {
            textures,
            kinds,
            by_kind,
        })
    }

    /// Loads every `.png`, `.jpg` and `.jpeg` file of `dir` (not recursive), decoding each once
    /// and downscaling it so that its shorter side is at most `max_side_px` (never upscaling).
    pub fn from_dir(dir: &Path, max_side_px: u32) -> Result<Self> {
        let entries = std::fs::read_dir(dir).map_err(|source| Error::Io {
            action: "cannot list texture folder",
            path: dir.to_owned(),
            source,
        })?;
        let mut files = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| Error::Io {
                action: "cannot list texture folder",
                path: dir.to_owned(),
                source,
            })?;
            let path = entry.path();
            let ext = path
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase())
                .unwrap_or_default();
            if path.is_file() && matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
                files.push(path);
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(Error::NoTextures {
                path: dir.to_owned(),
            });
        }
        let textures = files
            .iter()
            .map(|path| load_texture(path, max_side_px))
            .collect::<Result<Vec<_>>>()?;
        Self::from_textures(textures)
    }

    /// All textures, sorted by name.
    pub fn textures(&self) -> &[Texture] {
        &self.textures
    }

    /// The distinct terrain kinds, sorted.
    pub fn kinds(&self) -> &[String] {
        &self.kinds
    }

    /// Indices (into [`Self::textures`]) of the textures of kind number `kind_idx`.
    pub fn textures_of_kind(&self, kind_idx: usize) -> &[usize] {
        &self.by_kind[kind_idx]
    }

    /// Texture number `idx`.
    pub fn texture(&self, idx: usize) -> &Texture {
        &self.textures[idx]
    }
}

fn load_texture(path: &Path, max_side_px: u32) -> Result<Texture> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        action: "cannot read texture",
        path: path.to_owned(),
        source,
    })?;
    let decoded = image::load_from_memory(&bytes).map_err(|source| Error::TextureDecode {
        path: path.to_owned(),
        source,
    })?;
    let (width, height) = (decoded.width(), decoded.height());
    if width.min(height) < MIN_TEXTURE_SIDE_PX {
        return Err(Error::TextureTooSmall {
            path: path.to_owned(),
            width,
            height,
            min_side_px: MIN_TEXTURE_SIDE_PX,
        });
    }
    let rgb = decoded.to_rgb8();
    let short = width.min(height);
    let image = if short > max_side_px.max(MIN_TEXTURE_SIDE_PX) {
        let target = max_side_px.max(MIN_TEXTURE_SIDE_PX);
        let new_w = ((u64::from(width) * u64::from(target)) / u64::from(short)).max(1) as u32;
        let new_h = ((u64::from(height) * u64::from(target)) / u64::from(short)).max(1) as u32;
        image::imageops::resize(&rgb, new_w, new_h, image::imageops::FilterType::Triangle)
    } else {
        rgb
    };
    let file_name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(Texture {
        name,
        kind: kind_from_file_name(&file_name),
        file: Some(path.to_owned()),
        sha256: sha256_hex(&bytes),
        source_size: (width, height),
        image,
    })
}

/// Augmentations applied to each crop of a texture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Smallest zoom: texture pixels per scene pixel.
    pub scale_min: f32,
    /// Largest zoom: texture pixels per scene pixel.
    pub scale_max: f32,
    /// Random horizontal flips.
    pub flips: bool,
    /// Random 90-degree rotations.
    pub rotations: bool,
    /// Brightness factor drawn from `1 +- brightness_jitter`.
    pub brightness_jitter: f32,
    /// Contrast factor drawn from `1 +- contrast_jitter`.
    pub contrast_jitter: f32,
    /// Per-channel gain drawn from `1 +- channel_jitter` (a mild colour shift).
    pub channel_jitter: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            scale_min: 0.75,
            scale_max: 1.5,
            flips: true,
            rotations: true,
            brightness_jitter: 0.1,
            contrast_jitter: 0.1,
            channel_jitter: 0.04,
        }
    }
}

/// One augmented crop of a texture, evaluated lazily pixel by pixel: a scene pixel `(x, y)` maps
/// through a flip, a 90-degree rotation and a zoom to texture coordinates, read bilinearly with
/// mirrored repeat (so no crop ever runs off the texture), then through a colour jitter.
#[derive(Debug, Clone, Copy)]
pub struct TextureView {
    texture_idx: usize,
    origin: (f32, f32),
    scale: f32,
    rotation: u8,
    flip: bool,
    gain: [f32; 3],
    contrast: f32,
}

impl TextureView {
    /// Draws a random view of texture `texture_idx` of `bank`.
    pub fn random(
        bank: &TextureBank,
        texture_idx: usize,
        aug: &AugmentConfig,
        rng: &mut impl Rng,
    ) -> Self {
        let tex = &bank.texture(texture_idx).image;
        let origin = (
            rng.gen_range(0.0..tex.width() as f32),
            rng.gen_range(0.0..tex.height() as f32),
        );
        let scale = if aug.scale_max > aug.scale_min {
            rng.gen_range(aug.scale_min..aug.scale_max)
        } else {
            aug.scale_min
        };
        let rotation = if aug.rotations {
            rng.gen_range(0..4u8)
        } else {
            0
        };
        let flip = aug.flips && rng.gen_bool(0.5);
        let jitter = |rng: &mut dyn rand::RngCore, j: f32| {
            if j > 0.0 {
                1.0 + rng.gen_range(-j..j)
            } else {
                1.0
            }
        };
        let brightness = jitter(rng, aug.brightness_jitter);
        let contrast = jitter(rng, aug.contrast_jitter);
        let gain = [
            brightness * jitter(rng, aug.channel_jitter),
            brightness * jitter(rng, aug.channel_jitter),
            brightness * jitter(rng, aug.channel_jitter),
        ];
        Self {
            texture_idx,
            origin,
            scale,
            rotation,
            flip,
            gain,
            contrast,
        }
    }

    /// The texture this view reads.
    pub fn texture_idx(&self) -> usize {
        self.texture_idx
    }

    /// The view's colour at scene pixel `(x, y)`.
    #[inline]
    pub fn sample(&self, bank: &TextureBank, x: u32, y: u32) -> [f32; 3] {
        let tex = &bank.texture(self.texture_idx).image;
        let (mut u, v) = (x as f32 + 0.5, y as f32 + 0.5);
        if self.flip {
            u = -u;
        }
        let (u, v) = match self.rotation {
            0 => (u, v),
            1 => (v, -u),
            2 => (-u, -v),
            _ => (-v, u),
        };
        let tu = self.origin.0 + u * self.scale - 0.5;
        let tv = self.origin.1 + v * self.scale - 0.5;
        let rgb = bilinear_mirrored(tex, tu, tv);
        let mut out = [0.0f32; 3];
        for c in 0..3 {
            out[c] = ((rgb[c] - 128.0) * self.contrast + 128.0) * self.gain[c];
        }
        out
    }

    /// Renders the view into a `width x height` image.
    pub fn render(&self, bank: &TextureBank, width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| to_rgb(self.sample(bank, x, y)))
    }
}

/// Rounds and clamps a float colour to 8 bits.
#[inline]
pub(crate) fn to_rgb(c: [f32; 3]) -> image::Rgb<u8> {
    // Clamp first, then round half up by truncation (the values are non-negative).
    image::Rgb([
        (c[0].clamp(0.0, 255.0) + 0.5) as u8,
        (c[1].clamp(0.0, 255.0) + 0.5) as u8,
        (c[2].clamp(0.0, 255.0) + 0.5) as u8,
    ])
}

/// `floor` without the libm call (`f32::floor` is not inlined without SSE4.1).
#[inline]
fn floor_i64(v: f32) -> i64 {
    let t = v as i64;
    if (t as f32) > v {
        t - 1
    } else {
        t
    }
}

#[inline]
fn mirror(i: i64, n: i64) -> u32 {
    if (0..n).contains(&i) {
        return i as u32;
    }
    let period = 2 * n;
    let m = i.rem_euclid(period);
    (if m >= n { period - 1 - m } else { m }) as u32
}

#[inline]
fn bilinear_mirrored(tex: &RgbImage, u: f32, v: f32) -> [f32; 3] {
    let (w, h) = (i64::from(tex.width()), i64::from(tex.height()));
    let (x0, y0) = (floor_i64(u), floor_i64(v));
    let fx = u - x0 as f32;
    let fy = v - y0 as f32;
    let stride = tex.width() as usize * 3;
    let xa = mirror(x0, w) as usize * 3;
    let xb = mirror(x0 + 1, w) as usize * 3;
    let ya = mirror(y0, h) as usize * stride;
    let yb = mirror(y0 + 1, h) as usize * stride;
    let raw = tex.as_raw();
    let (p00, p10, p01, p11) = (
        &raw[ya + xa..ya + xa + 3],
        &raw[ya + xb..ya + xb + 3],
        &raw[yb + xa..yb + xa + 3],
        &raw[yb + xb..yb + xb + 3],
    );
    let mut out = [0.0f32; 3];
    for c in 0..3 {
        let top = f32::from(p00[c]) * (1.0 - fx) + f32::from(p10[c]) * fx;
        let bottom = f32::from(p01[c]) * (1.0 - fx) + f32::from(p11[c]) * fx;
        out[c] = top * (1.0 - fy) + bottom * fy;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_from_names() {
        assert_eq!(kind_from_file_name("grass_01.jpg"), "grass");
        assert_eq!(kind_from_file_name("paving_stones_02.png"), "paving_stones");
        assert_eq!(kind_from_file_name("rocky_grass_1.jpg"), "rocky_grass");
        assert_eq!(kind_from_file_name("snow.jpg"), "snow");
        assert_eq!(kind_from_file_name("dry_leaves.jpg"), "dry_leaves");
    }

    #[test]
    fn floor_matches_std() {
        for v in [-2.5f32, -2.0, -0.1, 0.0, 0.3, 1.0, 7.9, -1e-7] {
            assert_eq!(floor_i64(v), v.floor() as i64, "{v}");
        }
    }

    #[test]
    fn mirrored_addressing_stays_inside() {
        for i in -20..20 {
            assert!(mirror(i, 5) < 5);
        }
        assert_eq!(mirror(-1, 5), 0);
        assert_eq!(mirror(5, 5), 4);
        assert_eq!(mirror(6, 5), 3);
    }
}
