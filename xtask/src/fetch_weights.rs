//! `cargo xtask fetch-weights [--vae DIR]`: resolve the taef2 autoencoder weights (flag, `SPACER_VAE_DIR`, the repository's `data/models/taef2`, cache, download), verify their checksums and check that they load.

use std::path::PathBuf;

use anyhow::{Context, Result};
use spacer_nn::{sha256_file, TaesdVariant, TinyAutoencoder, VaeWeights};

/// Arguments of this task.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Directory holding taef2_encoder.pth and taef2_decoder.pth (else SPACER_VAE_DIR, then
    /// the repository's data/models/taef2, then the cache ~/.cache/spacer/taef2, then a
    /// download into the cache).
    #[arg(long)]
    vae: Option<PathBuf>,
}

pub(crate) fn run(args: Args) -> Result<()> {
    let weights =
        VaeWeights::resolve(args.vae.as_deref()).context("resolving the taef2 weights")?;
    for path in [weights.encoder(), weights.decoder()] {
        let sha = sha256_file(path)?;
        println!("{}  {}", sha, path.display());
    }
    TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &candle_core::Device::Cpu)
        .context("the resolved weights do not load")?;
    println!("taef2 weights verified and loadable");
    Ok(())
}
