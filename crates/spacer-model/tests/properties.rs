//! Property tests on the shipped checkpoint (`data/checkpoints/spacer-default`): preference-strength monotonicity and order swapping, on held-out scenes made from the test textures.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use spacer_model::{mask_mean, Costmap, Spacer};
use spacer_prefs::{PreferenceContext, ScaledPreference};
use spacer_synth::{generate_scene, Scene, SynthConfig, TextureBank};

use crate::fixtures::{textures_dir, vae_weights, workspace_root};

/// Raising one pair's strength may shrink its predicted gap by at most this much (cost units
/// of the raw costmap, whose range is about [0, 1]); see docs/MODEL.md.
const MONOTONICITY_TOLERANCE: f64 = 0.02;
/// Cases per property: each runs the model two or three times at 128 x 128.
const CASES: u32 = 6;

fn shipped() -> Spacer {
    let dir = workspace_root().join("data/checkpoints/spacer-default");
    Spacer::load(&dir, &vae_weights()).expect("the shipped checkpoint loads")
}

pub(crate) fn held_out_scene(index: u64) -> Scene {
    let bank = TextureBank::from_dir(&textures_dir().join("test"), 256).expect("test textures");
    let cfg = SynthConfig {
        k_min: 3,
        k_max: 4,
        ..SynthConfig::default()
    };
    generate_scene(&bank, &cfg, 0x7e57, index).expect("scene")
}

pub(crate) fn labels(scene: &Scene) -> Vec<u32> {
    scene
        .labels
        .labels()
        .iter()
        .map(|&l| u32::from(l))
        .collect()
}

/// `mu_other - mu_preferred` of pair `pair` of `ctx` (terrain ids from the scene).
pub(crate) fn gap(c: &Costmap, labels: &[u32], p: &ScaledPreference) -> f64 {
    let (Some(a), Some(b)) = (p.preferred_terrain, p.other_terrain) else {
        panic!("held-out pairs carry terrain ids")
    };
    let mp = mask_mean(c.costs(), labels, a).expect("preferred mask present");
    let mo = mask_mean(c.costs(), labels, b).expect("other mask present");
    mo - mp
}

pub(crate) fn runner() -> TestRunner {
    TestRunner::new_with_rng(
        Config {
            cases: CASES,
            failure_persistence: None,
            ..Config::default()
        },
        TestRng::deterministic_rng(RngAlgorithm::ChaCha),
    )
}

#[test]
fn raising_a_strength_never_shrinks_that_gap() {
    let spacer = shipped();
    let mut runner = runner();
    let strategy = (0u64..1000, 0usize..8, 0.05f32..0.6, 0.1f32..0.4);
    runner
        .run(&strategy, |(index, pick, low, raise)| {
            let scene = held_out_scene(index);
            let labels = labels(&scene);
            let i = pick % scene.context.pairs.len();
            let mut ctx = scene.context.clone();
            ctx.pairs[i].strength = low;
            let weak = spacer.costmap(&scene.image, &ctx).expect("costmap");
            ctx.pairs[i].strength = (low + raise).min(1.0);
            let strong = spacer.costmap(&scene.image, &ctx).expect("costmap");
            let (g0, g1) = (
                gap(&weak, &labels, &ctx.pairs[i]),
                gap(&strong, &labels, &ctx.pairs[i]),
            );
            prop_assert!(
                g1 >= g0 - MONOTONICITY_TOLERANCE,
                "scene {index} pair {i}: strength {low} -> {} changed the gap {g0:.4} -> {g1:.4}",
                low + raise
            );
            Ok(())
        })
        .expect("strength monotonicity");
}

#[test]
fn swapping_a_pair_flips_the_sign_of_its_gap() {
    let spacer = shipped();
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
            let a = spacer
                .costmap(&scene.image, &one(&forward))
                .expect("costmap");
            let b = spacer
                .costmap(&scene.image, &one(&swapped))
                .expect("costmap");
            // Both in the frame of `forward`: mu_other - mu_preferred.
            let ga = gap(&a, &labels, &forward);
            let gb = gap(&b, &labels, &forward);
            prop_assert!(
                ga > 0.0 && gb < 0.0,
                "scene {index}: gap {ga:.4} forward, {gb:.4} swapped"
            );
            Ok(())
        })
        .expect("swap flips the gap");
}

/// The context refinement moves the shipped checkpoint's mask-mean gaps towards the gaps that
/// the strengths ask for, on held-out scenes (a fixed list, so the figures are reproducible).
/// With `detail` 0 it removes the decoder's stray pixels, so that the costmap's error after the
/// paper's min/max normalisation falls; its painted soft masks mix neighbouring terrains' levels,
/// so its own mask gaps come out smaller than asked (0.085 against the network's 0.046 here,
/// docs/MODEL.md), which this test does not hide: it checks only the normalised error there.
/// The pixel-level assignment (`sharpen`) moves those borders to the network's pixel edges, and
/// the colour guide (`colour`) to the image's; each brings both that gap error (0.059 and 0.059)
/// and the normalised error (0.058 and 0.056, from 0.070) down.
#[test]
fn the_context_refinement_brings_the_gaps_to_the_strengths() {
    let spacer = shipped();
    let bt = spacer_prefs::BradleyTerry::new(spacer.config().beta).expect("beta");
    let levels = spacer_model::RefineConfig::default();
    let flat = spacer_model::RefineConfig {
        detail: 0.0,
        ..levels
    };
    let sharp = spacer_model::RefineConfig {
        sharpen: Some(0.5),
        ..flat
    };
    let guided = spacer_model::RefineConfig {
        colour: Some(0.05),
        ..flat
    };
    // Mean |gap - asked gap| (raw, levels, flat, sharp, guided), and the normalised MAE (raw,
    // flat, sharp, guided).
    let (mut gaps, mut maes, mut n) = ([0f64; 5], [0f64; 4], 0usize);
    let scenes = [3u64, 17, 29, 41];
    for index in scenes {
        let scene = held_out_scene(index);
        let labels = labels(&scene);
        let raw = spacer
            .costmap(&scene.image, &scene.context)
            .expect("costmap");
        let outs = [levels, flat, sharp, guided].map(|cfg| {
            spacer
                .costmap_refined(&scene.image, &scene.context, &cfg)
                .expect("refined costmap")
        });
        for c in &outs {
            assert_eq!((c.width(), c.height()), (raw.width(), raw.height()));
        }
        for p in &scene.context.pairs {
            let want = bt.gap_from_strength_f64(f64::from(p.strength));
            for (g, c) in gaps
                .iter_mut()
                .zip([&raw, &outs[0], &outs[1], &outs[2], &outs[3]])
            {
                *g += (gap(c, &labels, p) - want).abs();
            }
            n += 1;
        }
        for (m, c) in maes.iter_mut().zip([&raw, &outs[1], &outs[2], &outs[3]]) {
            let normalised = spacer_model::normalize_min_max(c.costs(), &scene.costmap);
            *m += spacer_model::mae(&normalised, &scene.costmap) / scenes.len() as f64;
        }
    }
    let [raw, refined, painted, sharpened, coloured] = gaps.map(|g| g / n as f64);
    eprintln!(
        "mean |gap - asked gap| over {n} pairs: {raw:.4} raw, {refined:.4} detail 1, \
         {painted:.4} detail 0, {sharpened:.4} detail 0 sharpened, {coloured:.4} detail 0 \
         colour-guided; normalised MAE {:.4} raw, {:.4} detail 0, {:.4} detail 0 sharpened, \
         {:.4} detail 0 colour-guided",
        maes[0], maes[1], maes[2], maes[3]
    );
    assert!(
        refined < 0.7 * raw,
        "mean |gap - asked gap| over {n} pairs: {raw:.4} raw, {refined:.4} refined"
    );
    assert!(
        maes[1] < 0.9 * maes[0],
        "normalised MAE over {} scenes: {:.4} raw, {:.4} with detail 0",
        scenes.len(),
        maes[0],
        maes[1]
    );
    assert!(
        sharpened < 0.85 * painted && maes[2] < maes[1],
        "detail 0 with and without the pixel-level assignment: mean |gap - asked gap| \
         {sharpened:.4} vs {painted:.4}, normalised MAE {:.4} vs {:.4}",
        maes[2],
        maes[1]
    );
    // The 15 % margin was measured on the shared held-out bank; the fixtures' four textures
    // make other scenes (0.121 against 0.135), where only the direction is checked.
    let margin = if crate::fixtures::textures_are_shared() {
        0.85
    } else {
        1.0
    };
    assert!(
        coloured < margin * painted && maes[3] < maes[1],
        "detail 0 with and without the colour guide: mean |gap - asked gap| {coloured:.4} vs \
         {painted:.4}, normalised MAE {:.4} vs {:.4}",
        maes[3],
        maes[1]
    );
}
