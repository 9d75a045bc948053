//! The frozen TAESD autoencoder: loading the shared taef2 weights, reconstruction quality, weight resolution.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use spacer_model::{TaesdVariant, TinyAutoencoder, VaeSearch, VaeWeights};

/// `SPACER_VAE_DIR`, else `../shared/models/taef2` from the workspace root.
fn vae_dir() -> PathBuf {
    std::env::var_os("SPACER_VAE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/models/taef2")
        })
}

/// `SPACER_TEXTURES`, else `../shared/textures` from the workspace root.
fn textures_dir() -> PathBuf {
    std::env::var_os("SPACER_TEXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/textures")
        })
}

/// A photo as a `(1, size, size, 3)` tensor in [0, 1] (centre crop, then resize).
fn load_photo(path: &std::path::Path, size: u32) -> Tensor {
    let img = image::open(path).expect("test photo decodes").to_rgb8();
    let (w, h) = img.dimensions();
    let s = w.min(h);
    let img = image::imageops::crop_imm(&img, (w - s) / 2, (h - s) / 2, s, s).to_image();
    let img = image::imageops::resize(&img, size, size, image::imageops::FilterType::Triangle);
    let n = size as usize;
    let t = Tensor::from_vec(img.into_raw(), (1, n, n, 3), &Device::Cpu).expect("tensor");
    (t.to_dtype(DType::F32).expect("f32") / 255.0).expect("scale")
}

fn psnr_db(a: &Tensor, b: &Tensor) -> f32 {
    let mse = (a.clamp(0f32, 1f32).expect("clamp") - b)
        .and_then(|d| d.sqr())
        .and_then(|d| d.mean_all())
        .and_then(|d| d.to_scalar::<f32>())
        .expect("mse");
    -10.0 * mse.max(1e-12).log10()
}

#[test]
fn taef2_reconstructs_a_photo_above_22_db() {
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("taef2 weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    assert_eq!(vae.latent_channels(), 32);
    let photo = textures_dir().join("test").join("paving_stones_02.jpg");
    let x = load_photo(&photo, 256);
    let z = vae.encode(&x).expect("encode");
    assert_eq!(z.dims(), &[1, 32, 32, 32]);
    let y = vae.decode(&z).expect("decode");
    assert_eq!(y.dims(), &[1, 256, 256, 3]);
    let psnr = psnr_db(&y, &x);
    println!(
        "taef2 256x256 reconstruction of {}: PSNR {psnr:.2} dB",
        photo.display()
    );
    assert!(psnr > 22.0, "PSNR {psnr:.2} dB is not above 22 dB");
}

#[test]
fn checksums_match_the_upstream_files() {
    let dir = vae_dir();
    for name in ["taef2_encoder.pth", "taef2_decoder.pth"] {
        let sha = spacer_model::sha256_file(&dir.join(name)).expect("hash");
        assert_eq!(sha.len(), 64);
    }
    // `from_dir` verifies the known checksums; a copy with one byte changed must be refused.
    let tmp = tempfile::tempdir().expect("tempdir");
    for name in ["taef2_encoder.pth", "taef2_decoder.pth"] {
        std::fs::copy(dir.join(name), tmp.path().join(name)).expect("copy");
    }
    assert!(VaeWeights::from_dir(tmp.path(), TaesdVariant::Taef2).is_ok());
    let enc = tmp.path().join("taef2_encoder.pth");
    let mut bytes = std::fs::read(&enc).expect("read");
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&enc, bytes).expect("write");
    let err = VaeWeights::from_dir(tmp.path(), TaesdVariant::Taef2).expect_err("corrupt file");
    assert!(err.to_string().contains("sha256"), "{err}");
}

#[test]
fn offline_without_files_says_where_to_put_them() {
    let empty = tempfile::tempdir().expect("tempdir");
    let search = VaeSearch {
        flag: None,
        env_dir: None,
        cache_dir: Some(empty.path().to_path_buf()),
        download: false,
    };
    let err = search
        .resolve(TaesdVariant::Taef2)
        .expect_err("nothing cached");
    let msg = err.to_string();
    assert!(msg.contains("taef2_encoder.pth"), "{msg}");
    assert!(msg.contains(&empty.path().display().to_string()), "{msg}");
    // The flag wins over everything else, the env dir over the cache.
    let search = VaeSearch {
        flag: Some(vae_dir()),
        env_dir: Some(empty.path().to_path_buf()),
        cache_dir: None,
        download: false,
    };
    assert_eq!(
        search.resolve(TaesdVariant::Taef2).expect("flag").encoder(),
        vae_dir().join("taef2_encoder.pth")
    );
    let search = VaeSearch {
        flag: None,
        env_dir: Some(vae_dir()),
        cache_dir: Some(empty.path().to_path_buf()),
        download: false,
    };
    assert!(search.resolve(TaesdVariant::Taef2).is_ok());
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("taef2 weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    let odd = Tensor::zeros((1, 12, 16, 3), DType::F32, &Device::Cpu).expect("zeros");
    assert!(vae.encode(&odd).is_err());
    let wrong_c = Tensor::zeros((1, 2, 2, 16), DType::F32, &Device::Cpu).expect("zeros");
    assert!(vae.decode(&wrong_c).is_err());
    // taef2 files do not fit the 4-channel taesd architecture: a clear error.
    assert!(TinyAutoencoder::load(&weights, TaesdVariant::Taesd, &Device::Cpu).is_err());
}
