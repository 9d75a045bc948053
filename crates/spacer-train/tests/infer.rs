//! Inference: loading a checkpoint, any image size, rectangle and file patches, the context refinement, test-time views, the multi-scale tiling without seams.

use image::RgbImage;
use spacer_model::{Costmap, HeadKind, MultiscaleConfig, RefineConfig, Spacer, View};
use spacer_prefs::{Patch, PreferenceContext, ScaledPreference};
use spacer_train::TrainJob;

use crate::fixtures::{textures_dir, tiny_dataset, tiny_train, vae, vae_weights};

/// Trains a tiny decoder-head model for two steps and returns its final checkpoint.
fn tiny_checkpoint(dir: &std::path::Path) -> std::path::PathBuf {
    let data = dir.join("data");
    tiny_dataset(&data, 4, 32, 3);
    let mut cfg = tiny_train(HeadKind::Decoder, 2);
    cfg.val_every = 0;
    let job = TrainJob {
        data,
        val: None,
        config: cfg,
        out: dir.join("run"),
        cache: None,
        resume: false,
        stop_at: None,
        progress: false,
    };
    let report = spacer_train::train_on_datasets(&job, &vae()).expect("tiny training");
    report.final_checkpoint.expect("final checkpoint")
}

fn texture(name: &str, w: u32, h: u32) -> RgbImage {
    let img = image::open(textures_dir().join("test").join(name))
        .expect("test texture decodes")
        .to_rgb8();
    image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
}

/// The cost at `(x, y)`, which the test knows is inside the costmap.
fn at(c: &Costmap, x: u32, y: u32) -> f32 {
    c.get(x, y).expect("a cell of the costmap")
}

/// Left half one texture, right half another.
fn two_terrain_image(w: u32, h: u32) -> RgbImage {
    let a = texture("grass_05.jpg", w, h);
    let b = texture("asphalt_02.jpg", w, h);
    RgbImage::from_fn(w, h, |x, y| {
        if x < w / 2 {
            *a.get_pixel(x, y)
        } else {
            *b.get_pixel(x, y)
        }
    })
}

fn context(w: u32, h: u32) -> PreferenceContext {
    PreferenceContext::new(vec![ScaledPreference::new(
        Patch::rect(2, 2, (w / 2 - 4).min(32), (h - 4).min(32)),
        Patch::rect(w / 2 + 2, 2, (w / 2 - 4).min(32), (h - 4).min(32)),
        0.8,
    )])
    .expect("valid context")
}

#[test]
fn costmaps_for_any_size_and_both_patch_kinds() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let ck = tiny_checkpoint(tmp.path());
    let spacer = Spacer::load(&ck, &vae_weights()).expect("checkpoint loads");
    for (w, h) in [(45, 37), (64, 64), (100, 20)] {
        let img = two_terrain_image(w, h);
        let c = spacer.costmap(&img, &context(w, h)).expect("costmap");
        assert_eq!((c.width(), c.height()), (w, h));
        assert_eq!(c.costs().len(), (w * h) as usize);
        assert!(c.costs().iter().all(|v| v.is_finite()));
        // The refined costmap: the same size, and the two halves' gap closer to the asked one.
        let r = spacer
            .costmap_refined(&img, &context(w, h), &RefineConfig::default())
            .expect("refined costmap");
        assert_eq!((r.width(), r.height()), (w, h));
        assert!(r.costs().iter().all(|v| v.is_finite()));
        let halves = |c: &Costmap| {
            let mean = |left: bool| {
                let v: Vec<f32> = (0..h)
                    .flat_map(|y| (0..w).map(move |x| (x, y)))
                    .filter(|&(x, _)| (x < w / 2) == left)
                    .filter_map(|(x, y)| c.get(x, y))
                    .collect();
                f64::from(v.iter().sum::<f32>()) / v.len() as f64
            };
            mean(false) - mean(true)
        };
        let want = spacer_prefs::BradleyTerry::new(spacer.config().beta)
            .expect("beta")
            .gap_from_strength_f64(0.8);
        assert!(
            (halves(&r) - want).abs() < (halves(&c) - want).abs(),
            "{w}x{h}: gap {:.3} raw, {:.3} refined, {want:.3} asked",
            halves(&c),
            halves(&r)
        );
    }
    // File patches: the same pair given as image files.
    let img = two_terrain_image(64, 64);
    let pa = tmp.path().join("a.png");
    let pb = tmp.path().join("b.png");
    image::imageops::crop_imm(&img, 2, 2, 28, 28)
        .to_image()
        .save(&pa)
        .expect("save");
    image::imageops::crop_imm(&img, 34, 2, 28, 28)
        .to_image()
        .save(&pb)
        .expect("save");
    let files = PreferenceContext::new(vec![ScaledPreference::new(
        Patch::file(&pa),
        Patch::file(&pb),
        0.8,
    )])
    .expect("context");
    let rects = PreferenceContext::new(vec![ScaledPreference::new(
        Patch::rect(2, 2, 28, 28),
        Patch::rect(34, 2, 28, 28),
        0.8,
    )])
    .expect("context");
    let refined = spacer
        .costmap_refined(&img, &files, &RefineConfig::default())
        .expect("refined with file patches");
    assert!(refined.costs().iter().all(|v| v.is_finite()));
    let a = spacer.costmap(&img, &files).expect("file patches");
    let b = spacer.costmap(&img, &rects).expect("rect patches");
    let worst = a
        .costs()
        .iter()
        .zip(b.costs())
        .map(|(p, q)| (p - q).abs())
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-3,
        "file and rectangle patches of the same pixels differ by {worst}"
    );
    // A patch outside the image is an error, not a panic.
    let bad = PreferenceContext::new(vec![ScaledPreference::new(
        Patch::rect(60, 60, 32, 32),
        Patch::rect(0, 0, 8, 8),
        0.5,
    )])
    .expect("context");
    assert!(spacer.costmap(&img, &bad).is_err());

    // Test-time views: the identity alone is the plain costmap; a non-square image goes through
    // the axis-swapping views and comes back at its own size; the mean of two views is the mean
    // of each view's restored costmap.
    let img = two_terrain_image(64, 32);
    let ctx = context(64, 32);
    let plain = spacer.costmap(&img, &ctx).expect("costmap");
    let one = spacer
        .costmap_views(&img, &ctx, &[View::Identity])
        .expect("identity view");
    assert_eq!(one, plain);
    let all = spacer
        .costmap_views(&img, &ctx, View::first(8).expect("8 views"))
        .expect("eight views");
    assert_eq!((all.width(), all.height()), (64, 32));
    assert!(all.costs().iter().all(|v| v.is_finite()));
    let rot = spacer
        .costmap_views(&img, &ctx, &[View::Rot90])
        .expect("rotated view");
    let both = spacer
        .costmap_views(&img, &ctx, &[View::Identity, View::Rot90])
        .expect("two views");
    for ((b, p), r) in both.costs().iter().zip(plain.costs()).zip(rot.costs()) {
        assert!((b - (p + r) / 2.0).abs() < 1e-5);
    }
    assert_ne!(
        rot.costs(),
        plain.costs(),
        "a rotated view is a different input"
    );
    assert!(spacer.costmap_views(&img, &ctx, &[]).is_err());
}

#[test]
fn multiscale_tiles_leave_no_seams() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let ck = tiny_checkpoint(tmp.path());
    let spacer = Spacer::load(&ck, &vae_weights()).expect("checkpoint loads");
    let (w, h) = (150u32, 150u32);
    let img = two_terrain_image(w, h);
    let ctx = context(w, h);
    let cfg = MultiscaleConfig {
        max_tile_px: 64,
        ..MultiscaleConfig::default()
    };
    let c = spacer
        .costmap_multiscale(&img, &ctx, &cfg)
        .expect("multiscale");
    assert_eq!((c.width(), c.height()), (w, h));
    // Jump between neighbouring rows, averaged along the row, excluding the terrain boundary
    // column band: at the tile boundaries of the 1/3 and 1/5 grids it must look like anywhere else.
    let row_jump = |y: u32| -> f64 {
        (0..w)
            .filter(|x| x.abs_diff(w / 2) > 8)
            .map(|x| f64::from((at(&c, x, y + 1) - at(&c, x, y)).abs()))
            .sum::<f64>()
            / f64::from(w - 17)
    };
    let seams: Vec<u32> = [3u32, 5]
        .iter()
        .flat_map(|&n| (1..n).map(move |i| h * i / n - 1))
        .collect();
    let typical: Vec<f64> = (0..h - 1)
        .filter(|y| seams.iter().all(|s| s.abs_diff(*y) > 3))
        .map(row_jump)
        .collect();
    let mut sorted = typical.clone();
    sorted.sort_by(f64::total_cmp);
    let p90 = sorted[sorted.len() * 9 / 10];
    for &s in &seams {
        let j = row_jump(s);
        assert!(
            j <= 2.0 * p90 + 1e-4,
            "seam at row {s}: jump {j:.5} vs typical p90 {p90:.5}"
        );
    }
}
