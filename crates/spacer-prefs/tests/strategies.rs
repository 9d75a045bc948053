//! Proptest strategies shared by the property tests, and the deterministic runner config.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, RngSeed};
use spacer_prefs::{BradleyTerry, Patch, ScaledPreference};

/// A deterministic runner: fixed seed, ChaCha, no failure files, so CI runs the same cases.
pub(crate) fn deterministic(cases: u32) -> Config {
    Config {
        cases,
        rng_algorithm: RngAlgorithm::ChaCha,
        rng_seed: RngSeed::Fixed(0x5ace_5eed),
        failure_persistence: None,
        ..Config::default()
    }
}

/// A Bradley-Terry model with the paper's beta, the shipped beta, or one in between.
pub(crate) fn bradley_terry() -> impl Strategy<Value = BradleyTerry> {
    prop_oneof![
        Just(BradleyTerry::default()),
        Just(BradleyTerry { beta: 5.0 }),
        (0.25f32..10.0).prop_map(|beta| BradleyTerry { beta }),
    ]
}

/// A valid rectangle patch inside a 256 x 256 image.
pub(crate) fn rect_patch() -> impl Strategy<Value = Patch> {
    (0u32..224, 0u32..224, 1u32..32, 1u32..32).prop_map(|(x, y, w, h)| Patch::rect(x, y, w, h))
}

/// Any patch (rectangle or file).
pub(crate) fn patch() -> impl Strategy<Value = Patch> {
    prop_oneof![
        3 => rect_patch(),
        1 => "[a-z]{1,8}\\.png".prop_map(Patch::file),
    ]
}

/// A valid pair with terrain ids in `0..n_terrains`.
pub(crate) fn pair(n_terrains: u32) -> impl Strategy<Value = ScaledPreference> {
    (patch(), patch(), 0.0f32..=1.0, 0..n_terrains, 0..n_terrains)
        .prop_filter("patches differ", |(a, b, ..)| a != b)
        .prop_map(|(a, b, s, ta, tb)| ScaledPreference::new(a, b, s).with_terrains(ta, tb))
}

/// Costs for `n` terrains in [0, 1] and a connected comparison graph over them: a random
/// spanning tree plus extra edges, as `(costs, edges)`.
pub(crate) fn costs_and_graph() -> impl Strategy<Value = (Vec<f64>, Vec<(usize, usize)>)> {
    (2usize..9).prop_flat_map(|n| {
        let costs = proptest::collection::vec(0.0f64..1.0, n);
        let parents: Vec<_> = (1..n).map(|k| 0..k).collect();
        let extra = proptest::collection::vec((0..n, 0..n), 0..8);
        (costs, parents, extra).prop_map(|(costs, parents, extra)| {
            let mut edges: Vec<(usize, usize)> = parents
                .into_iter()
                .enumerate()
                .map(|(k, p)| (k + 1, p))
                .collect();
            edges.extend(extra.into_iter().filter(|(a, b)| a != b));
            (costs, edges)
        })
    })
}

/// Pairs consistent with `costs` (preferred = cheaper side, strength from the forward model).
pub(crate) fn consistent_pairs(
    bt: &BradleyTerry,
    costs: &[f64],
    edges: &[(usize, usize)],
) -> Vec<ScaledPreference> {
    edges
        .iter()
        .enumerate()
        .map(|(k, &(a, b))| {
            let (p, o) = if costs[a] <= costs[b] { (a, b) } else { (b, a) };
            let strength = bt.strength_from_gap_f64(costs[o] - costs[p]) as f32;
            let x = u32::try_from(k).unwrap_or(0) * 2;
            ScaledPreference::new(
                Patch::rect(x, 0, 1, 1),
                Patch::rect(x + 1, 0, 1, 1),
                strength,
            )
            .with_terrains(u32::try_from(p).unwrap_or(0), u32::try_from(o).unwrap_or(0))
        })
        .collect()
}
