//! Atomic file writes and PNG encoding/decoding helpers.

use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageBuffer, Luma, RgbImage};

use crate::{Error, Result};

/// Writes `bytes` to `path` atomically ([`spacer_io::write_atomic`]).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(spacer_io::write_atomic(path, bytes)?)
}

fn encode_png(image: DynamicImage, path: &Path) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let encoder =
        PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, FilterType::Adaptive);
    image
        .write_with_encoder(encoder)
        .map_err(|source| Error::ImageEncode {
            path: path.to_owned(),
            source,
        })?;
    Ok(bytes)
}

/// Writes an RGB PNG atomically.
pub(crate) fn write_rgb_png(path: &Path, image: &RgbImage) -> Result<()> {
    let bytes = encode_png(DynamicImage::ImageRgb8(image.clone()), path)?;
    write_atomic(path, &bytes)
}

/// Writes an 8-bit grey PNG atomically.
pub(crate) fn write_gray8_png(path: &Path, width: u32, height: u32, data: Vec<u8>) -> Result<()> {
    let Some(buf) = ImageBuffer::<Luma<u8>, Vec<u8>>::from_raw(width, height, data) else {
        return Err(Error::InvalidConfig {
            field: "labels",
            reason: format!("do not fill a {width} x {height} image"),
        });
    };
    let bytes = encode_png(DynamicImage::ImageLuma8(buf), path)?;
    write_atomic(path, &bytes)
}

/// Writes a 16-bit grey PNG atomically.
pub(crate) fn write_gray16_png(path: &Path, width: u32, height: u32, data: Vec<u16>) -> Result<()> {
    let Some(buf) = ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(width, height, data) else {
        return Err(Error::InvalidConfig {
            field: "costmap",
            reason: format!("does not fill a {width} x {height} image"),
        });
    };
    let bytes = encode_png(DynamicImage::ImageLuma16(buf), path)?;
    write_atomic(path, &bytes)
}

/// Costs in [0, 1] to 16-bit codes: `round(cost * 65535)`.
pub fn encode_cost(cost: f32) -> u16 {
    (cost.clamp(0.0, 1.0) * 65535.0).round() as u16
}

/// A 16-bit code back to a cost in [0, 1].
pub fn decode_cost(code: u16) -> f32 {
    f32::from(code) / 65535.0
}

/// Decodes an image file; the error says which file and why.
pub(crate) fn read_image(path: &Path) -> std::result::Result<DynamicImage, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|e| format!("cannot decode as PNG: {e}"))
}
