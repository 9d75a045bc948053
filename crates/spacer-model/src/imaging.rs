//! Images as tensors: the NHWC layout the networks take, patch crops, batched encoding.

use candle_core::{Device, Tensor};
use image::RgbImage;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::Patch;

use crate::{Error, Result};

/// An RGB image as a `(1, h, w, 3)` NHWC tensor in [0, 1].
pub fn image_to_tensor(image: &RgbImage, device: &Device) -> candle_core::Result<Tensor> {
    let (w, h) = image.dimensions();
    let data: Vec<f32> = image
        .as_raw()
        .iter()
        .map(|&v| f32::from(v) / 255.0)
        .collect();
    Tensor::from_vec(data, (1, h as usize, w as usize, 3), device)
}

/// The patch image of `patch`: a rectangle cropped from `image` or a file, resized to
/// `side x side` (bilinear).
pub fn patch_image(patch: &Patch, image: &RgbImage, side: u32) -> Result<RgbImage> {
    let crop = match patch {
        Patch::Rect {
            x,
            y,
            width,
            height,
        } => {
            let (iw, ih) = image.dimensions();
            if *width == 0
                || *height == 0
                || x.saturating_add(*width) > iw
                || y.saturating_add(*height) > ih
            {
                return Err(Error::Input(format!(
                    "patch rectangle x={x} y={y} {width}x{height} lies outside the {iw}x{ih} image"
                )));
            }
            image::imageops::crop_imm(image, *x, *y, *width, *height).to_image()
        }
        Patch::File { path } => image::open(path)
            .map_err(|source| Error::Image {
                path: path.clone(),
                source,
            })?
            .to_rgb8(),
    };
    if crop.dimensions() == (side, side) {
        Ok(crop)
    } else {
        Ok(image::imageops::resize(
            &crop,
            side,
            side,
            image::imageops::FilterType::Triangle,
        ))
    }
}

/// Encodes images (all the same size) with the frozen encoder, `chunk` at a time:
/// `(n, h / 8, w / 8, c)`.
pub fn encode_images(
    vae: &TinyAutoencoder,
    images: &[RgbImage],
    chunk: usize,
    device: &Device,
) -> Result<Tensor> {
    let mut out = Vec::new();
    for part in images.chunks(chunk.max(1)) {
        let ts = part
            .iter()
            .map(|im| image_to_tensor(im, device))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let batch = Tensor::cat(&ts, 0)?;
        out.push(vae.encode(&batch)?.detach());
    }
    Ok(Tensor::cat(&out, 0)?)
}
