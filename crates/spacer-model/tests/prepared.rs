//! The image-only work of each method, prepared once: a costmap from it equals the one-shot
//! costmap bit for bit, for every context, and a preparation refuses what does not fit it.

use image::RgbImage;
use spacer_model::{
    AnchorNet, Costmap, MultiscaleConfig, NearestPatchPrepared, RefineConfig, Spacer,
};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};

use crate::fixtures::{vae, vae_weights, workspace_root};

/// The shipped example's terrain cut to `width x height` (sides that are not multiples of 8
/// exercise the encoder's padding).
fn terrain(width: u32, height: u32) -> RgbImage {
    let path = workspace_root().join("data/examples/demo/terrain.png");
    let image = image::open(&path).expect("the example terrain").to_rgb8();
    image::imageops::crop_imm(&image, 0, 0, width, height).to_image()
}

/// Three pairs of 12-pixel patches at fixed fractions of a `width x height` image, the first
/// at `strength`.
fn context(width: u32, height: u32, strength: f32) -> PreferenceContext {
    let at = |fx: f32, fy: f32| {
        Patch::rect(
            (fx * width as f32) as u32,
            (fy * height as f32) as u32,
            12,
            12,
        )
    };
    PreferenceContext::new(vec![
        ScaledPreference::new(at(0.1, 0.1), at(0.6, 0.6), strength),
        ScaledPreference::new(at(0.6, 0.6), at(0.1, 0.7), 0.3),
        ScaledPreference::new(at(0.7, 0.1), at(0.1, 0.7), 0.8),
    ])
    .expect("context")
}

fn assert_same_bits(a: &Costmap, b: &Costmap, what: &str) {
    assert_eq!(
        (a.width(), a.height()),
        (b.width(), b.height()),
        "{what}: size"
    );
    let differ = a
        .costs()
        .iter()
        .zip(b.costs())
        .filter(|(p, q)| p.to_bits() != q.to_bits())
        .count();
    assert_eq!(differ, 0, "{what}: {differ} costs differ");
}

#[test]
fn anchored_costmaps_from_a_prepared_image_equal_the_one_shot_ones() {
    let net = AnchorNet::load(&workspace_root().join("data/checkpoints/spacer-anchored"))
        .expect("the shipped anchored checkpoint");
    let vae = vae();
    let bt = BradleyTerry::default();
    let dir = tempfile::tempdir().expect("tmp");
    for (w, h) in [(256, 256), (203, 141)] {
        let image = terrain(w, h);
        let prepared = net.prepare(&vae, &image).expect("prepare");
        assert_eq!(prepared.dimensions(), (w, h));
        // The latents at three scales and six colour values a pixel.
        assert!(
            prepared.bytes() >= (w * h) as usize * 6 * 4,
            "{}",
            prepared.bytes()
        );
        // A file patch is described against this image's latent centres.
        let file = dir.path().join(format!("patch-{w}.png"));
        image::imageops::crop_imm(&image, 40, 30, 24, 24)
            .to_image()
            .save(&file)
            .expect("patch file");
        let mut with_file = context(w, h, 0.5);
        with_file.pairs.push(ScaledPreference::new(
            Patch::file(&file),
            Patch::rect(0, 0, 8, 8),
            0.4,
        ));
        for ctx in [context(w, h, 0.2), context(w, h, 0.9), with_file] {
            let once = net.costmap(&vae, &image, &ctx, &bt).expect("one-shot");
            let again = net
                .costmap_prepared(&vae, &prepared, &ctx, &bt)
                .expect("from the prepared image");
            assert_same_bits(&once, &again, &format!("anchored {w}x{h}"));
        }
    }
}

#[test]
fn nearest_patch_costmaps_from_a_prepared_image_equal_the_one_shot_ones() {
    let vae = vae();
    let bt = BradleyTerry::default();
    for (w, h) in [(256, 256), (203, 141)] {
        let image = terrain(w, h);
        let prepared = NearestPatchPrepared::new(&vae, &image).expect("prepare");
        assert_eq!(
            prepared.bytes(),
            (w.div_ceil(8) * h.div_ceil(8)) as usize * 32 * 4
        );
        for strength in [0.2, 0.9] {
            let ctx = context(w, h, strength);
            let once =
                spacer_model::nearest_patch_costmap(&vae, &image, &ctx, &bt).expect("one-shot");
            let again = spacer_model::nearest_patch_costmap_prepared(&vae, &prepared, &ctx, &bt)
                .expect("from the prepared image");
            assert_same_bits(&once, &again, &format!("nearest patch {w}x{h}"));
        }
    }
}

#[test]
fn paper_network_costmaps_from_a_prepared_image_equal_the_one_shot_ones() {
    let model = Spacer::load(
        workspace_root().join("data/checkpoints/spacer-default"),
        &vae_weights(),
    )
    .expect("the shipped paper checkpoint");
    let (w, h) = (203, 141);
    let image = terrain(w, h);
    let whole = model.prepare(&image).expect("prepare");
    assert!(!whole.is_multiscale() && whole.bytes() > 0);
    let tiles = MultiscaleConfig {
        scales: vec![1.0, 0.5],
        max_tile_px: 64,
        overlap: 0.25,
    };
    let multiscale = model.prepare_multiscale(&image, &tiles).expect("tiles");
    assert!(multiscale.is_multiscale());
    let refine = RefineConfig::default();
    for strength in [0.2, 0.9] {
        let ctx = context(w, h, strength);
        assert_same_bits(
            &model.costmap(&image, &ctx).expect("one-shot"),
            &model
                .costmap_prepared(&image, &whole, &ctx)
                .expect("prepared"),
            "paper network",
        );
        assert_same_bits(
            &model
                .costmap_refined(&image, &ctx, &refine)
                .expect("one-shot"),
            &model
                .costmap_refined_prepared(&image, &whole, &ctx, &refine)
                .expect("prepared"),
            "paper network, refined",
        );
        assert_same_bits(
            &model
                .costmap_multiscale(&image, &ctx, &tiles)
                .expect("one-shot"),
            &model
                .costmap_prepared(&image, &multiscale, &ctx)
                .expect("prepared"),
            "paper network, multiscale",
        );
    }
    // A multiscale preparation has no whole-image latents to refine with.
    assert!(model
        .costmap_refined_prepared(&image, &multiscale, &context(w, h, 0.5), &refine)
        .is_err());
}

#[test]
fn a_prepared_image_refuses_what_does_not_fit_it() {
    let net = AnchorNet::load(&workspace_root().join("data/checkpoints/spacer-anchored"))
        .expect("the shipped anchored checkpoint");
    let vae = vae();
    let bt = BradleyTerry::default();
    let small = terrain(64, 48);
    let prepared = net.prepare(&vae, &small).expect("prepare");
    // A context made for a larger image reaches outside this one.
    let outside = context(256, 256, 0.5);
    let err = net
        .costmap_prepared(&vae, &prepared, &outside, &bt)
        .expect_err("a patch outside the prepared image");
    assert!(err.to_string().contains("outside"), "{err}");
    let np = NearestPatchPrepared::new(&vae, &small).expect("prepare");
    assert!(spacer_model::nearest_patch_costmap_prepared(&vae, &np, &outside, &bt).is_err());
    // An anchored model with other features cannot use this preparation.
    let mut cfg = net.config().clone();
    cfg.features.extra_latent_scales = vec![0.5];
    let other = AnchorNet::init(cfg).expect("init");
    let err = other
        .costmap_prepared(&vae, &prepared, &context(64, 48, 0.5), &bt)
        .expect_err("other features");
    assert!(err.to_string().contains("prepare it again"), "{err}");
    // Nor can one that mirrors where this one did not, or the other way round.
    let mut cfg = net.config().clone();
    cfg.mirror_max_pixels = if cfg.mirror_max_pixels == 0 {
        u64::MAX
    } else {
        0
    };
    let other = AnchorNet::from_parts(cfg, net.metric().clone()).expect("parts");
    let err = other
        .costmap_prepared(&vae, &prepared, &context(64, 48, 0.5), &bt)
        .expect_err("other mirroring");
    assert!(err.to_string().contains("mirroring"), "{err}");
    // Nor one that averages something else over the mirror.
    let mut cfg = net.config().clone();
    cfg.mirror_max_pixels = u64::MAX;
    let with_average = |average| {
        let mut c = cfg.clone();
        c.mirror_average = average;
        AnchorNet::from_parts(c, net.metric().clone()).expect("parts")
    };
    let (latents, assignment) = (
        with_average(spacer_model::MirrorAverage::Latents),
        with_average(spacer_model::MirrorAverage::Assignment),
    );
    let by_latents = latents.prepare(&vae, &small).expect("prepare");
    let err = assignment
        .costmap_prepared(&vae, &by_latents, &context(64, 48, 0.5), &bt)
        .expect_err("the other mirror");
    assert!(err.to_string().contains("mirroring"), "{err}");
    // The paper network's preparation is for an image of its size only.
    let model = Spacer::load(
        workspace_root().join("data/checkpoints/spacer-default"),
        &vae_weights(),
    )
    .expect("the shipped paper checkpoint");
    let whole = model.prepare(&small).expect("prepare");
    let larger = terrain(96, 48);
    assert!(model
        .costmap_prepared(&larger, &whole, &context(64, 48, 0.5))
        .is_err());
}
