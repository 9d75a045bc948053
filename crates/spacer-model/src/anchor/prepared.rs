//! The image-only work of the context-anchored costmap, kept so that a costmap under a changed
//! context runs no encoder.

use super::features::{FeatureConfig, PixelFeatures};
use image::RgbImage;

/// What [`crate::AnchorNet::prepare`] keeps of an image: the unit latent cells at every scale
/// the features use, their centres, and the image's colour statistics (six values a pixel).
/// [`crate::AnchorNet::costmap_prepared`] turns it and a context into a costmap, bit for bit
/// the one [`crate::AnchorNet::costmap`] makes.
///
/// The per-pixel feature vectors themselves are not kept: they are built a block of rows at a
/// time from these (about 100 values a pixel, 400 MB at 1024 x 1024).
#[derive(Debug, Clone)]
pub struct AnchorPrepared {
    /// The feature config the image was described with.
    pub(super) features_config: FeatureConfig,
    /// The image's width in pixels.
    pub(super) width: u32,
    /// The image's height in pixels.
    pub(super) height: u32,
    /// The image's features (latent cells and colour statistics).
    pub(super) features: PixelFeatures,
    /// The origin each latent block is centred on (file patches are centred on them too).
    pub(super) centres: Vec<Vec<f32>>,
    /// Whether the latent cells are the mean of the image's and its mirror's.
    pub(super) mirrored_latents: bool,
    /// The mirrored image's features, when the model averages its assignments over the mirror.
    pub(super) mirror: Option<Box<MirrorWork>>,
    /// The image itself, which guides the edge-aware smoothing.
    pub(super) image: RgbImage,
}

/// The features of an image's left-right mirror and their latent centres.
#[derive(Debug, Clone)]
pub(super) struct MirrorWork {
    pub(super) features: PixelFeatures,
    pub(super) centres: Vec<Vec<f32>>,
}

impl AnchorPrepared {
    /// The image's `(width, height)` in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The bytes it holds on the heap (what a cache of prepared images counts).
    pub fn bytes(&self) -> usize {
        let mirror = self
            .mirror
            .as_ref()
            .map_or(0, |m| features_bytes(&m.features, &m.centres));
        features_bytes(&self.features, &self.centres) + mirror + self.image.as_raw().len()
    }
}

/// The heap bytes of an image's features and their latent centres.
fn features_bytes(features: &PixelFeatures, centres: &[Vec<f32>]) -> usize {
    let centres: usize = centres.iter().map(|c| c.len()).sum();
    features.bytes() + centres * std::mem::size_of::<f32>()
}
