//! `SpacerNet`: the trainable part of SPACER (context encoder, latent UNet, optional light head) and the costmap head on top of the frozen decoder.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::{HeadKind, ModelConfig};
use crate::context_encoder::{ContextBatch, ContextEncoder};
use crate::unet::{LatentUnet, LightHead};
use spacer_nn::TinyAutoencoder;

/// The trainable network: `U[F_I(I), F_Xi(Xi)]` and, for the light head, the head.
#[derive(Debug, Clone)]
pub struct SpacerNet {
    context: ContextEncoder,
    unet: LatentUnet,
    light: Option<LightHead>,
}

impl SpacerNet {
    /// Builds the network of `cfg` from `vb` (a [`crate::ParamStore`] to train, or loaded
    /// weights).
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let light = match cfg.head {
            HeadKind::Light => Some(LightHead::new(vb.pp("light_head"), cfg)?),
            HeadKind::Decoder => None,
        };
        Ok(Self {
            context: ContextEncoder::new(vb.pp("context"), cfg)?,
            unet: LatentUnet::new(vb.pp("unet"), cfg)?,
            light,
        })
    }

    /// Output latents `(b, h, w, latent_channels)` for image latents of the same shape.
    pub fn output_latents(&self, image_latents: &Tensor, ctx: &ContextBatch) -> Result<Tensor> {
        let tokens = self.context.forward(ctx)?;
        self.unet.forward(image_latents, &tokens)
    }

    /// Costmap `(b, 8h, 8w)` from output latents: the frozen decoder's output averaged over its
    /// three channels, or the light head. The decoder is needed for [`HeadKind::Decoder`].
    pub fn costmap_from_latents(
        &self,
        latents: &Tensor,
        decoder: Option<&TinyAutoencoder>,
    ) -> Result<Tensor> {
        match (&self.light, decoder) {
            (Some(head), _) => head.forward(latents),
            (None, Some(vae)) => vae.decode(latents)?.mean(D::Minus1),
            (None, None) => candle_core::bail!(
                "this model decodes with the frozen taef2 decoder, but none was given"
            ),
        }
    }
}
