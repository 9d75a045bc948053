//! The context-anchored costmap: properties of the shipped checkpoint
//! (`data/checkpoints/spacer-anchored`: strength monotonicity, pair swap, the mirror average's
//! symmetry and its size limit).

use image::RgbImage;
use proptest::prelude::*;
use spacer_model::{AnchorNet, Costmap};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};

use crate::fixtures::{vae, workspace_root};
use crate::properties::{gap, held_out_scene, labels, runner};

fn shipped() -> AnchorNet {
    AnchorNet::load(&workspace_root().join("data/checkpoints/spacer-anchored"))
        .expect("the shipped anchored checkpoint loads")
}

#[test]
fn raising_a_strength_of_the_default_never_shrinks_that_gap() {
    let net = shipped();
    let vae = vae();
    let bt = BradleyTerry::default();
    let mut runner = runner();
    let strategy = (0u64..1000, 0usize..8, 0.05f32..0.6, 0.1f32..0.4);
    runner
        .run(&strategy, |(index, pick, low, raise)| {
            let scene = held_out_scene(index);
            let labels = labels(&scene);
            let i = pick % scene.context.pairs.len();
            let mut ctx = scene.context.clone();
            ctx.pairs[i].strength = low;
            let weak = net.costmap(&vae, &scene.image, &ctx, &bt).expect("costmap");
            ctx.pairs[i].strength = (low + raise).min(1.0);
            let strong = net.costmap(&vae, &scene.image, &ctx, &bt).expect("costmap");
            let (g0, g1) = (
                gap(&weak, &labels, &ctx.pairs[i]),
                gap(&strong, &labels, &ctx.pairs[i]),
            );
            // Only the context's costs change: the relative gap of this pair grows. With one
            // pair both ends map to 0 and 1 whatever the strength, so compare relative to the
            // costmap's spread.
            let spread = |c: &Costmap| {
                let (lo, hi) = c
                    .costs()
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                        (a.min(v), b.max(v))
                    });
                f64::from(hi - lo).max(1e-9)
            };
            prop_assert!(
                g1 / spread(&strong) >= g0 / spread(&weak) - 1e-4,
                "scene {index} pair {i}: strength {low} -> {} changed the gap {g0:.4} -> {g1:.4}",
                low + raise
            );
            Ok(())
        })
        .expect("strength monotonicity");
}

#[test]
fn swapping_a_pair_flips_the_sign_of_its_gap_in_the_default() {
    let net = shipped();
    let vae = vae();
    let bt = BradleyTerry::default();
    let mut runner = runner();
    let strategy = (0u64..1000, 0usize..8, 0.4f32..0.95);
    runner
        .run(&strategy, |(index, pick, strength)| {
            let scene = held_out_scene(index);
            let labels = labels(&scene);
            let p = &scene.context.pairs[pick % scene.context.pairs.len()];
            let mut forward = p.clone();
            forward.strength = strength;
            let mut swapped = forward.clone();
            std::mem::swap(&mut swapped.preferred, &mut swapped.other);
            std::mem::swap(&mut swapped.preferred_terrain, &mut swapped.other_terrain);
            let one =
                |q: &ScaledPreference| PreferenceContext::new(vec![q.clone()]).expect("context");
            let a = net
                .costmap(&vae, &scene.image, &one(&forward), &bt)
                .expect("costmap");
            let b = net
                .costmap(&vae, &scene.image, &one(&swapped), &bt)
                .expect("costmap");
            let (ga, gb) = (gap(&a, &labels, &forward), gap(&b, &labels, &forward));
            prop_assert!(
                ga > 0.0 && gb < 0.0,
                "scene {index}: gap {ga:.4} forward, {gb:.4} swapped"
            );
            Ok(())
        })
        .expect("swap flips the gap");
}

/// The context with every rectangle patch mirrored left-right in an image `width` wide.
fn mirrored(context: &PreferenceContext, width: u32) -> PreferenceContext {
    let flip = |p: &Patch| match p {
        Patch::Rect {
            x,
            y,
            width: w,
            height,
        } => Patch::rect(width - x - w, *y, *w, *height),
        other => other.clone(),
    };
    let pairs = context
        .pairs
        .iter()
        .map(|q| {
            let mut m = q.clone();
            m.preferred = flip(&q.preferred);
            m.other = flip(&q.other);
            m
        })
        .collect();
    PreferenceContext::new(pairs).expect("mirrored context")
}

fn mirror_costs(c: &Costmap) -> Vec<f32> {
    let w = c.width() as usize;
    c.costs()
        .chunks_exact(w)
        .flat_map(|row| row.iter().rev().copied())
        .collect()
}

#[test]
fn the_default_gives_a_mirrored_image_the_mirrored_costmap() {
    let net = shipped();
    assert!(
        net.config().mirror_max_pixels > 0,
        "the shipped default averages over the mirror"
    );
    let vae = vae();
    let bt = BradleyTerry::default();
    for index in [3u64, 17] {
        let scene = held_out_scene(index);
        let (w, _) = scene.image.dimensions();
        let flipped: RgbImage = image::imageops::flip_horizontal(&scene.image);
        // How far `net`'s costmap of the mirrored scene is from the mirrored costmap.
        let asymmetry = |net: &AnchorNet| {
            let a = net
                .costmap(&vae, &scene.image, &scene.context, &bt)
                .expect("costmap");
            let b = net
                .costmap(&vae, &flipped, &mirrored(&scene.context, w), &bt)
                .expect("mirrored costmap");
            mirror_costs(&a)
                .iter()
                .zip(b.costs())
                .map(|(p, q)| (p - q).abs())
                .fold(0f32, f32::max)
        };
        // The two assignments are the same numbers in either order; only the edge-aware
        // smoothing sums its window in the other direction.
        let worst = asymmetry(&net);
        assert!(
            worst < 1e-4,
            "scene {index}: mirrored costmaps differ by {worst}"
        );
        // Without the mirror average the encoder breaks the symmetry.
        let mut cfg = net.config().clone();
        cfg.mirror_max_pixels = 0;
        let plain = AnchorNet::from_parts(cfg, net.metric().clone()).expect("parts");
        let worst = asymmetry(&plain);
        assert!(
            worst > 1e-3,
            "scene {index}: unmirrored costmaps agree to {worst}"
        );
    }
}

#[test]
fn an_image_above_the_mirror_limit_is_costed_unmirrored() {
    let net = shipped();
    let vae = vae();
    let bt = BradleyTerry::default();
    let scene = held_out_scene(5);
    let (w, h) = scene.image.dimensions();
    let pixels = u64::from(w) * u64::from(h);
    let with_limit = |limit: u64| {
        let mut cfg = net.config().clone();
        cfg.mirror_max_pixels = limit;
        AnchorNet::from_parts(cfg, net.metric().clone()).expect("parts")
    };
    let (at, below, off) = (with_limit(pixels), with_limit(pixels - 1), with_limit(0));
    let prepared = |n: &AnchorNet| n.prepare(&vae, &scene.image).expect("prepare");
    // The mirror keeps the mirrored image's features too.
    assert!(prepared(&at).bytes() > prepared(&below).bytes());
    let costs = |n: &AnchorNet| {
        n.costmap(&vae, &scene.image, &scene.context, &bt)
            .expect("costmap")
            .into_costs()
    };
    assert_eq!(costs(&below), costs(&off));
    assert_ne!(costs(&at), costs(&off));
}
