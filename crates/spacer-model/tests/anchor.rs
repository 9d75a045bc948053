//! The context-anchored costmap: properties of the shipped checkpoint
//! (`data/checkpoints/spacer-anchored`: strength monotonicity and pair swap of its costmaps
//! and of the costmaps it gives a planner, the mirror average's symmetry and its size limit,
//! the extra scales' reference side).

use image::RgbImage;
use proptest::prelude::*;
use spacer_model::{AnchorNet, Costmap, ExtraScalesBySide, MirrorAverage};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext, ScaledPreference};

use crate::fixtures::{vae, workspace_root};
use crate::properties::{gap, held_out_scene, labels, runner};

fn shipped() -> AnchorNet {
    AnchorNet::load(&workspace_root().join("data/checkpoints/spacer-anchored"))
        .expect("the shipped anchored checkpoint loads")
}

/// The shipped checkpoint's two defaults: its costmaps and the costmaps it gives a planner.
fn shipped_defaults() -> [(&'static str, AnchorNet); 2] {
    let net = shipped();
    let planning = net.for_planning();
    [("costmap", net), ("planning", planning)]
}

#[test]
fn raising_a_strength_of_the_default_never_shrinks_that_gap() {
    for (kind, net) in shipped_defaults() {
        raising_a_strength_never_shrinks_that_gap(kind, &net);
    }
}

fn raising_a_strength_never_shrinks_that_gap(kind: &str, net: &AnchorNet) {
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
            // Only the context's costs change: the relative gap of this pair grows. A context
            // whose costs span more than 1 is scaled to end at 1, so compare relative to the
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
                "{kind}, scene {index} pair {i}: strength {low} -> {} changed the gap {g0:.4} -> {g1:.4}",
                low + raise
            );
            Ok(())
        })
        .expect("strength monotonicity");
}

/// With a single pair the costmap's range is the gap the strength asks for: the terrains cost
/// 0 and `logit((alpha + 1) / 2) / beta`, and every pixel a mix of the two. So a stronger
/// preference is a costlier other terrain, and a planner detours further for it.
#[test]
fn one_pair_spans_the_gap_its_strength_asks_for() {
    let vae = vae();
    let scene = held_out_scene(3);
    let labels = labels(&scene);
    let bt = BradleyTerry { beta: 5.0 };
    for (kind, net) in shipped_defaults() {
        let mut last_gap = 0.0;
        for strength in [0.1f32, 0.4, 0.7, 0.95] {
            let mut pair = scene.context.pairs[0].clone();
            pair.strength = strength;
            let ctx = PreferenceContext::new(vec![pair.clone()]).expect("context");
            let costmap = net.costmap(&vae, &scene.image, &ctx, &bt).expect("costmap");
            let want = bt.gap_from_strength(strength);
            let (lo, hi) = costmap
                .costs()
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            assert!(
                lo >= 0.0 && hi <= want * (1.0 + 1e-5),
                "{kind}, strength {strength}: costs {lo}..{hi}, the terrains cost 0 and {want}"
            );
            let g = gap(&costmap, &labels, &pair);
            assert!(
                g > last_gap && g < f64::from(want),
                "{kind}, strength {strength}: gap {g}, the one before {last_gap}, asked {want}"
            );
            last_gap = g;
        }
    }
}

#[test]
fn swapping_a_pair_flips_the_sign_of_its_gap_in_the_default() {
    for (kind, net) in shipped_defaults() {
        swapping_a_pair_flips_the_sign_of_its_gap(kind, &net);
    }
}

fn swapping_a_pair_flips_the_sign_of_its_gap(kind: &str, net: &AnchorNet) {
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
                "{kind}, scene {index}: gap {ga:.4} forward, {gb:.4} swapped"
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

/// The largest difference between `net`'s costmap of the mirrored scene and its mirrored
/// costmap of the scene.
fn asymmetry(net: &AnchorNet, index: u64) -> f32 {
    let vae = vae();
    let bt = BradleyTerry::default();
    let scene = held_out_scene(index);
    let (w, _) = scene.image.dimensions();
    let flipped: RgbImage = image::imageops::flip_horizontal(&scene.image);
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
}

/// The shipped metric with the mirror's size limit and kind set.
fn with_mirror(net: &AnchorNet, limit: u64, average: MirrorAverage) -> AnchorNet {
    let mut cfg = net.config().clone();
    cfg.mirror_max_pixels = limit;
    cfg.mirror_average = average;
    AnchorNet::from_parts(cfg, net.metric().clone()).expect("parts")
}

#[test]
fn the_default_gives_a_mirrored_image_the_mirrored_costmap() {
    let net = shipped();
    let cfg = net.config();
    assert!(
        cfg.mirror_max_pixels > 0,
        "the shipped default averages over the mirror"
    );
    // Either mirror makes the costmap symmetric. The assignments' averages two assignments,
    // the same numbers in either order, up to the order in which the box means and the
    // edge-aware smoothing sum their windows. The latents' averages two encodings, which on a
    // scene of whole cells are the same cells in either order at the image's own scale; at
    // the extra scales the resizing of the mirrored image can round a few pixels the other
    // way, which moves a few costs by a little under 1e-3 (against about 0.4 unmirrored).
    let latent_bound = 2e-3;
    let variants = [
        ("shipped", net.clone(), latent_bound),
        (
            "assignment",
            with_mirror(&net, u64::MAX, MirrorAverage::Assignment),
            1e-4,
        ),
        (
            "latents",
            with_mirror(&net, u64::MAX, MirrorAverage::Latents),
            latent_bound,
        ),
    ];
    for index in [3u64, 17] {
        for (name, n, bound) in &variants {
            let worst = asymmetry(n, index);

            assert!(
                worst < *bound,
                "scene {index}, {name} mirror: mirrored costmaps differ by {worst}"
            );
        }
        // Without a mirror the encoder breaks the symmetry.
        let worst = asymmetry(&with_mirror(&net, 0, MirrorAverage::Latents), index);
        assert!(
            worst > 0.1,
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
    for average in [MirrorAverage::Assignment, MirrorAverage::Latents] {
        let (at, below, off) = (
            with_mirror(&net, pixels, average),
            with_mirror(&net, pixels - 1, average),
            with_mirror(&net, 0, average),
        );
        let prepared = |n: &AnchorNet| n.prepare(&vae, &scene.image).expect("prepare");
        let (mirrored, plain) = (prepared(&at).bytes(), prepared(&below).bytes());
        match average {
            // The assignments' mirror keeps the mirrored image's features too.
            MirrorAverage::Assignment => assert!(mirrored > plain, "{mirrored} <= {plain}"),
            // The latents' mirror keeps one set of cells.
            MirrorAverage::Latents => assert_eq!(mirrored, plain),
        }
        let costs = |n: &AnchorNet| {
            n.costmap(&vae, &scene.image, &scene.context, &bt)
                .expect("costmap")
                .into_costs()
        };
        assert_eq!(costs(&below), costs(&off), "{average:?}");
        assert_ne!(costs(&at), costs(&off), "{average:?}");
    }
}

#[test]
fn the_planning_costmap_is_the_softer_one_from_the_same_prepared_image() {
    let net = shipped();
    let planning = net.for_planning();
    assert!(
        planning.config().sharpness < net.config().sharpness,
        "the shipped planning sharpness is below the costmap's"
    );
    let vae = vae();
    let bt = BradleyTerry::default();
    for index in [3, 11] {
        let scene = held_out_scene(index);
        let prepared = net.prepare(&vae, &scene.image).expect("prepare");
        let sharp = net
            .costmap_prepared(&vae, &prepared, &scene.context, &bt)
            .expect("costmap");
        let soft = planning
            .costmap_prepared(&vae, &prepared, &scene.context, &bt)
            .expect("planning costmap");
        let fresh = planning
            .costmap(&vae, &scene.image, &scene.context, &bt)
            .expect("planning costmap");
        assert_eq!(soft.costs(), fresh.costs(), "scene {index}");
        let (pair_sharp, pair_soft) = net
            .costmap_pair_prepared(&vae, &prepared, &scene.context, &bt)
            .expect("both costmaps");
        assert_eq!(
            pair_sharp.costs(),
            sharp.costs(),
            "scene {index}: one pass, costmap"
        );
        assert_eq!(
            pair_soft.costs(),
            soft.costs(),
            "scene {index}: one pass, planning"
        );
        // Softer assignments pull every pixel towards the mean of the terrains' costs, so
        // the costs spread less around their mean.
        let spread = |c: &Costmap| {
            let n = c.costs().len() as f64;
            let mean = c.costs().iter().map(|&v| f64::from(v)).sum::<f64>() / n;
            c.costs()
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / n
        };
        assert!(
            spread(&soft) < spread(&sharp),
            "scene {index}: variance {} planning against {} costmap",
            spread(&soft),
            spread(&sharp)
        );
    }
}

/// The shipped checkpoint with its extra scales replaced by `scales`, shrinking with the side
/// above `reference` px (`None`: the scales as they are at every size).
fn with_scales(net: &AnchorNet, scales: &[f32], reference: Option<u32>) -> AnchorNet {
    let mut cfg = net.config().clone();
    cfg.features.extra_latent_scales = scales.to_vec();
    cfg.features.extra_scales_by_side = reference.map(|reference_px| ExtraScalesBySide {
        reference_px,
        up_to_px: 4 * reference_px,
    });
    AnchorNet::from_parts(cfg, net.metric().clone()).expect("parts")
}

#[test]
fn an_image_above_the_reference_side_is_encoded_at_the_scaled_extra_scales() {
    let net = shipped();
    let scales = net.config().features.extra_latent_scales.clone();
    let vae = vae();
    let bt = BradleyTerry::default();
    // A held-out scene with a reference side of half its own (an even side): the extra
    // scales are encoded at half of what they say.
    let scene = held_out_scene(3);
    let side = scene.image.width().max(scene.image.height());
    let costs = |n: &AnchorNet| {
        n.costmap(&vae, &scene.image, &scene.context, &bt)
            .expect("costmap")
            .into_costs()
    };
    let halved: Vec<f32> = scales.iter().map(|s| s * 0.5).collect();
    let referenced = costs(&with_scales(&net, &scales, Some(side / 2)));
    assert_eq!(referenced, costs(&with_scales(&net, &halved, None)));
    assert_ne!(referenced, costs(&with_scales(&net, &scales, None)));
    // At or above the image's side the reference changes nothing.
    assert_eq!(
        costs(&with_scales(&net, &scales, Some(side))),
        costs(&with_scales(&net, &scales, None))
    );
}
