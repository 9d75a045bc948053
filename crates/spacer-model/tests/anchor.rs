//! The context-anchored costmap: properties of the shipped checkpoint
//! (`data/checkpoints/spacer-anchored`: strength monotonicity, pair swap), and training (the
//! loss falls, a resumed run ends bit-identical to an uninterrupted one).

use proptest::prelude::*;
use spacer_model::{AnchorNet, Costmap};
use spacer_prefs::{BradleyTerry, PreferenceContext, ScaledPreference};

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
