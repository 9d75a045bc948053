//! The frozen TAESD autoencoder: loading the taef2 weights, reconstruction quality, weight resolution (order, checksums, downloads).

use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use spacer_nn::{Error, TaesdVariant, TinyAutoencoder, VaeSearch, VaeWeights, REPO_VAE_DIR};

use crate::fixtures::{textures_dir, vae_dir, workspace_root};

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
        let sha = spacer_nn::sha256_file(&dir.join(name)).expect("hash");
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
        cache_dir: Some(empty.path().to_path_buf()),
        ..no_search()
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
        ..no_search()
    };
    assert_eq!(
        search.resolve(TaesdVariant::Taef2).expect("flag").encoder(),
        vae_dir().join("taef2_encoder.pth")
    );
    let search = VaeSearch {
        env_dir: Some(vae_dir()),
        cache_dir: Some(empty.path().to_path_buf()),
        ..no_search()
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

/// A search that looks nowhere and never downloads; tests set the fields they need.
fn no_search() -> VaeSearch {
    VaeSearch {
        flag: None,
        env_dir: None,
        repo_dir: None,
        cache_dir: None,
        download: false,
        download_urls: Vec::new(),
    }
}

/// `dir` with copies of the taef2 files.
fn copy_weights(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).expect("mkdir");
    for name in ["taef2_encoder.pth", "taef2_decoder.pth"] {
        std::fs::copy(vae_dir().join(name), dir.join(name)).expect("copy weights");
    }
    dir.to_path_buf()
}

fn canonical(p: &Path) -> PathBuf {
    p.canonicalize()
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn the_flag_beats_the_env_dir_beats_the_repository_copy_beats_the_cache() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let [flag, env, repo, cache] =
        ["flag", "env", "repo", "cache"].map(|d| copy_weights(&tmp.path().join(d)));
    let mut search = VaeSearch {
        flag: Some(flag.clone()),
        env_dir: Some(env.clone()),
        repo_dir: Some(repo.clone()),
        cache_dir: Some(cache.clone()),
        ..no_search()
    };
    let found = |s: &VaeSearch| {
        let w = s.resolve(TaesdVariant::Taef2).expect("resolves");
        assert_eq!(w.decoder().parent(), w.encoder().parent());
        w.encoder().to_path_buf()
    };
    let encoder = |dir: &Path| dir.join("taef2_encoder.pth");
    assert_eq!(found(&search), encoder(&flag));
    search.flag = None;
    assert_eq!(found(&search), encoder(&env));
    search.env_dir = None;
    assert_eq!(found(&search), encoder(&repo));
    search.repo_dir = None;
    assert_eq!(found(&search), encoder(&cache));
    // A repository copy without this variant's files is passed over, not an error.
    let taesd_search = VaeSearch {
        repo_dir: Some(tmp.path().join("repo")),
        ..no_search()
    };
    let err = taesd_search
        .resolve(TaesdVariant::Taesd)
        .expect_err("no taesd files anywhere");
    assert!(matches!(err, Error::WeightsMissing { .. }), "{err}");
}

#[test]
fn the_repository_copy_is_found_from_a_folder_below_it() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let copy = copy_weights(&tmp.path().join(REPO_VAE_DIR));
    let below = tmp.path().join("crates/some-crate/src");
    std::fs::create_dir_all(&below).expect("mkdir");
    assert_eq!(spacer_nn::repo_vae_dir(Some(&below)), Some(copy));
    // Outside any clone, the workspace this crate was built in has one.
    let outside = tempfile::tempdir().expect("tempdir");
    let built_in = spacer_nn::repo_vae_dir(Some(outside.path())).expect("built-in copy");
    assert_eq!(
        canonical(&built_in),
        canonical(&workspace_root().join(REPO_VAE_DIR))
    );
}

#[test]
fn without_flag_or_environment_the_repository_copy_is_used() {
    let want = canonical(
        &workspace_root()
            .join(REPO_VAE_DIR)
            .join("taef2_encoder.pth"),
    );
    // The search `VaeWeights::resolve(None)` makes, in an environment with no variables set
    // (no SPACER_VAE_DIR, no HOME, so no cache either), from this crate's folder.
    let cwd = std::env::current_dir().expect("cwd");
    let mut search = VaeSearch::with_env(None, |_| None, Some(&cwd));
    assert_eq!(search.env_dir, None);
    assert_eq!(search.cache_dir, None);
    search.download = false;
    let found = search
        .resolve(TaesdVariant::Taef2)
        .expect("repository copy");
    assert_eq!(canonical(found.encoder()), want);
    if std::env::var_os(spacer_nn::VAE_DIR_ENV).is_none() {
        let found = VaeWeights::resolve(None).expect("repository copy");
        assert_eq!(canonical(found.encoder()), want);
    }
}

#[test]
fn a_truncated_file_is_reported_with_both_checksums() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = copy_weights(tmp.path());
    let enc = dir.join("taef2_encoder.pth");
    let bytes = std::fs::read(&enc).expect("read");
    std::fs::write(&enc, &bytes[..bytes.len() / 2]).expect("truncate");
    let found = spacer_nn::sha256_file(&enc).expect("hash");
    let err = VaeWeights::from_dir(&dir, TaesdVariant::Taef2).expect_err("truncated file");
    let msg = err.to_string();
    assert!(matches!(err, Error::WeightsCorrupt { .. }), "{msg}");
    assert!(msg.contains("truncated or corrupt"), "{msg}");
    assert!(msg.contains(&found), "{msg}");
    assert!(
        msg.contains("10a4e1021e89d7551eaf161352da8dbd0b1aa83872ae28b150c1df1ce2f147b6"),
        "{msg}"
    );
    assert!(!msg.contains("checkpoint"), "{msg}");
    // In the cache, with downloads off, the same error: not "missing".
    let search = VaeSearch {
        cache_dir: Some(dir),
        ..no_search()
    };
    let err = search
        .resolve(TaesdVariant::Taef2)
        .expect_err("corrupt cache");
    assert!(matches!(err, Error::WeightsCorrupt { .. }), "{err}");
}

#[test]
fn a_failed_download_names_the_address_and_where_to_put_the_files() {
    let cache = tempfile::tempdir().expect("tempdir");
    // Port 9 (discard) on the loopback: refused at once, no network involved.
    let search = VaeSearch {
        cache_dir: Some(cache.path().to_path_buf()),
        download: true,
        download_urls: vec!["http://127.0.0.1:9".to_owned()],
        ..no_search()
    };
    let err = search
        .resolve(TaesdVariant::Taef2)
        .expect_err("nothing listens");
    let msg = err.to_string();
    assert!(matches!(err, Error::WeightsDownload { .. }), "{msg}");
    assert!(
        msg.starts_with(
            "could not download the autoencoder weights from http://127.0.0.1:9/taef2_encoder.pth ("
        ),
        "{msg}"
    );
    let put = format!(
        "put taef2_encoder.pth and taef2_decoder.pth in {} or set SPACER_VAE_DIR",
        cache.path().display()
    );
    assert!(msg.ends_with(&put), "{msg}");
    assert!(std::error::Error::source(&err).is_some(), "{msg}");
    let left: Vec<_> = std::fs::read_dir(cache.path()).expect("ls").collect();
    assert!(left.is_empty(), "the failed download left files behind");
}

/// Serves `count` requests on the loopback, each answered with `body` for the file it names
/// (`bodies`, by file name; 404 for any other). Returns the base address.
fn serve(bodies: Vec<(&'static str, Vec<u8>)>, count: usize) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr");
    std::thread::spawn(move || {
        for stream in listener.incoming().take(count) {
            let Ok(mut stream) = stream else { continue };
            let mut request = Vec::new();
            let mut byte = [0u8; 1];
            while !request.ends_with(b"\r\n\r\n") && stream.read(&mut byte).unwrap_or(0) == 1 {
                request.push(byte[0]);
            }
            let line = String::from_utf8_lossy(&request).into_owned();
            let path = line
                .split_whitespace()
                .nth(1)
                .unwrap_or_default()
                .to_owned();
            let body = bodies
                .iter()
                .find(|(name, _)| path == format!("/{name}"))
                .map(|(_, b)| b.as_slice());
            let (status, body) = match body {
                Some(b) => ("200 OK", b),
                None => ("404 Not Found", &b""[..]),
            };
            let head = format!(
                "HTTP/1.1 {status}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = stream.write_all(head.as_bytes());
            let _ = stream.write_all(body);
        }
    });
    format!("http://{addr}")
}

#[test]
fn a_download_is_verified_and_renamed_into_the_cache() {
    let file = |name: &str| std::fs::read(vae_dir().join(name)).expect("read weights");
    let (enc, dec) = (file("taef2_encoder.pth"), file("taef2_decoder.pth"));
    // The first address serves a truncated encoder, the second the real files.
    let bad = serve(vec![("taef2_encoder.pth", enc[..1000].to_vec())], 1);
    let good = serve(
        vec![
            ("taef2_encoder.pth", enc.clone()),
            ("taef2_decoder.pth", dec),
        ],
        2,
    );
    let cache = tempfile::tempdir().expect("tempdir");
    let search = VaeSearch {
        cache_dir: Some(cache.path().join("taef2")),
        download: true,
        download_urls: vec![bad.clone(), good],
        ..no_search()
    };
    let w = search.resolve(TaesdVariant::Taef2).expect("downloaded");
    assert_eq!(w.encoder(), cache.path().join("taef2/taef2_encoder.pth"));
    assert_eq!(std::fs::read(w.encoder()).expect("read"), enc);
    let mut names: Vec<String> = std::fs::read_dir(cache.path().join("taef2"))
        .expect("ls")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["taef2_decoder.pth", "taef2_encoder.pth"],
        "no temporary files left"
    );

    // Only a truncated file on offer: the error says so, with both checksums.
    let bad = serve(vec![("taef2_encoder.pth", enc[..1000].to_vec())], 1);
    let empty = tempfile::tempdir().expect("tempdir");
    let search = VaeSearch {
        cache_dir: Some(empty.path().to_path_buf()),
        download: true,
        download_urls: vec![bad],
        ..no_search()
    };
    let msg = search
        .resolve(TaesdVariant::Taef2)
        .expect_err("truncated download")
        .to_string();
    assert!(msg.contains("truncated"), "{msg}");
    assert!(
        msg.contains("10a4e1021e89d7551eaf161352da8dbd0b1aa83872ae28b150c1df1ce2f147b6"),
        "{msg}"
    );
    assert!(std::fs::read_dir(empty.path())
        .expect("ls")
        .next()
        .is_none());
}

#[test]
fn tiled_encoding_is_whole_below_the_threshold_and_close_above_it() {
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    let x = load_photo(&textures_dir().join("test/paving_stones_02.jpg"), 192);
    let whole = vae.encode(&x).expect("whole");
    // 24 cells a side: encoded whole under the default tiles, bit for bit.
    let same = vae
        .encode_tiled(&x, spacer_nn::EncodeTiles::default())
        .expect("default tiles");
    let a: Vec<f32> = whole
        .flatten_all()
        .expect("flat")
        .to_vec1()
        .expect("whole values");
    let b: Vec<f32> = same
        .flatten_all()
        .expect("flat")
        .to_vec1()
        .expect("tiled values");
    assert!(a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()));
    // Forced into 2 x 2 tiles (working sets of 20 cells with an 8-cell halo): the same shape,
    // and close to the whole.
    let small = spacer_nn::EncodeTiles {
        whole_cells: 4,
        working_cells: 20,
        halo_cells: 8,
    };
    let tiled = vae.encode_tiled(&x, small).expect("tiled");
    assert_eq!(tiled.dims(), whole.dims());
    let diff = (&tiled - &whole).expect("diff").abs().expect("abs");
    let mean = diff
        .mean_all()
        .expect("mean")
        .to_scalar::<f32>()
        .expect("scalar");
    let spread = whole
        .abs()
        .expect("abs")
        .mean_all()
        .expect("mean")
        .to_scalar::<f32>()
        .expect("scalar");
    assert!(
        mean < 0.1 * spread,
        "tiled latents differ by {mean} on average (latents average {spread})"
    );
    assert!(mean > 0.0, "the forced tiles were not used");
}

#[test]
fn a_wide_image_encoded_on_strips_of_rows_gives_the_bits_of_the_whole_forward() {
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    // 1,152 px wide: the full-resolution steps run on strips of 64 rows of their output (16
    // per row of their 4-row radius), so a 480 px tall image is four strips, the last one
    // partial. (The half-resolution steps run whole: their 120 rows are fewer than a strip's
    // 144; `nn::frozen_net`'s tests cover strips there.)
    let photo = load_photo(&textures_dir().join("test/paving_stones_02.jpg"), 1152);
    let x = photo.narrow(1, 300, 480).expect("a band of rows");
    let precisions: &[spacer_nn::FrozenPrecision] = if spacer_nn::bf16_supported() {
        &[
            spacer_nn::FrozenPrecision::F32,
            spacer_nn::FrozenPrecision::Bf16,
        ]
    } else {
        &[spacer_nn::FrozenPrecision::F32]
    };
    for &p in precisions {
        let bits = |t: Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().expect("flat").to_vec1().expect("values");
            v.into_iter().map(f32::to_bits).collect()
        };
        let striped = spacer_nn::with_frozen_precision(p, || vae.encode(&x)).expect("encode");
        // An input that tracks gradients keeps a tape, and a forward with a tape runs whole.
        let var = candle_core::Var::from_tensor(&x).expect("var");
        let whole = spacer_nn::with_frozen_precision(p, || vae.encode(var.as_tensor()))
            .expect("encode with a tape");
        assert_eq!(striped.dims(), &[1, 60, 144, 32]);
        assert!(
            bits(striped) == bits(whole),
            "{p:?}: the strips changed the latents"
        );
    }
}

#[test]
fn the_int8_encoder_stays_close_to_f32_and_keeps_the_bits_of_whole_forwards_on_strips() {
    if !spacer_nn::int8_supported() {
        eprintln!("skipped: this CPU has no AVX-512 VNNI");
        return;
    }
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    // A test photo (never calibrated on), 1,152 px wide so that the full-resolution steps run
    // on strips.
    let photo = load_photo(&textures_dir().join("test/paving_stones_02.jpg"), 1152);
    let x = photo.narrow(1, 300, 480).expect("a band of rows");
    let run = |p| spacer_nn::with_frozen_precision(p, || vae.encode(&x)).expect("encode");
    let values = |t: &Tensor| -> Vec<f32> { t.flatten_all().expect("flat").to_vec1().expect("v") };
    let f32_latents = values(&run(spacer_nn::FrozenPrecision::F32));
    let int8_latents = values(&run(spacer_nn::FrozenPrecision::Int8));
    let n = f32_latents.len() as f32;
    let spread = f32_latents.iter().map(|v| v.abs()).sum::<f32>() / n;
    let mean = f32_latents
        .iter()
        .zip(&int8_latents)
        .map(|(a, b)| (a - b).abs())
        .sum::<f32>()
        / n;
    // With the built-in ranges int8 moves this photo's latents by about 9 % of their mean
    // size (the costmaps on the validation sets by at most 0.0005 MAE: docs/KERNELS.md).
    assert!(mean > 0.0, "the int8 forward did not run");
    assert!(
        mean < 0.12 * spread,
        "int8 latents differ by {mean} on average (latents average {spread})"
    );
    // The integer products are exact, so strips give the whole forward's bits.
    let var = candle_core::Var::from_tensor(&x).expect("var");
    let whole = spacer_nn::with_frozen_precision(spacer_nn::FrozenPrecision::Int8, || {
        vae.encode(var.as_tensor())
    })
    .expect("encode with a tape");
    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
    assert!(
        bits(&values(&whole)) == bits(&int8_latents),
        "the strips changed the int8 latents"
    );
}

#[test]
fn the_built_in_int8_ranges_fit_the_taef2_encoder_and_calibration_measures_each_input() {
    let weights = VaeWeights::from_dir(&vae_dir(), TaesdVariant::Taef2).expect("weights");
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("src/taef2_int8_ranges.json"),
    )
    .expect("the built-in table");
    let table: spacer_nn::Int8Ranges = serde_json::from_str(&text).expect("it parses");
    let convs = vae.encoder_net().conv_count();
    assert_eq!(table.ranges.len(), convs);
    assert_eq!(
        table.encoder_sha256,
        spacer_nn::sha256_file(weights.encoder()).expect("checksum")
    );
    // Calibration on one photo: a range per convolution, each holding zero; the first one's
    // input is the image itself, in [0, 1].
    let photo = load_photo(&textures_dir().join("test/paving_stones_02.jpg"), 128);
    let ranges = vae.encoder_input_ranges(&[photo]).expect("ranges");
    assert_eq!(ranges.len(), convs);
    assert!(ranges.iter().all(|&(lo, hi)| lo <= 0.0 && 0.0 < hi));
    assert!(ranges[0].0 == 0.0 && ranges[0].1 <= 1.0);
    // Every input of this photo lies inside the built-in ranges.
    for (i, (m, b)) in ranges.iter().zip(&table.ranges).enumerate() {
        assert!(
            m.0 >= b.0 && m.1 <= b.1,
            "convolution {i}: {m:?} outside {b:?}"
        );
    }
    assert!(
        vae.with_int8_encoder(&ranges[1..]).is_err(),
        "one range short"
    );
}
