//! The SPACER model in candle: frozen tiny autoencoder, preference context encoder, latent UNet,
//! loss, training and inference.
#![deny(missing_docs)]
