//! Cross-check of the context-level inverse against choix's maximum-likelihood Bradley-Terry.
//!
//! `tests/data/choix_bt.json` was made with choix 0.4.1 and NumPy 2.4 by the snippet below
//! (`python3 -m venv /tmp/choix-venv && /tmp/choix-venv/bin/pip install choix numpy`, then
//! `/tmp/choix-venv/bin/python gen.py > tests/data/choix_bt.json`). choix's parameters `theta`
//! give `P(i beats j) = sigmoid(theta_i - theta_j)`; the preferred (cheaper) side wins a
//! fraction `(1 + strength) / 2`, so costs are `h = -theta / beta`, centred. Strengths are
//! rounded to f32 before choix sees them, so both sides read identical inputs.
//!
//! ```python
//! import json, numpy as np, choix
//! rng = np.random.default_rng(20261214)
//! def case(noisy, beta):
//!     n = int(rng.integers(3, 9))
//!     ids = sorted(int(i) for i in rng.choice(40, size=n, replace=False))
//!     cost = {t: float(c) for t, c in zip(ids, rng.uniform(0.0, 1.0, n))}
//!     order = list(rng.permutation(n))
//!     edges = [(ids[order[k]], ids[order[int(rng.integers(0, k))]]) for k in range(1, n)]
//!     while len(edges) < int(rng.integers(n, 17)):
//!         a, b = rng.choice(n, 2, replace=False)
//!         edges.append((ids[a], ids[b]))
//!     pairs = []
//!     for a, b in edges:
//!         gap = cost[b] - cost[a] + (rng.normal(0.0, 0.15) if noisy else 0.0)
//!         if gap < 0: a, b, gap = b, a, -gap
//!         s = float(np.float32(min(np.tanh(beta * gap / 2), 0.999)))
//!         pairs.append({"preferred_terrain": a, "other_terrain": b, "strength": s})
//!     idx = {t: i for i, t in enumerate(ids)}
//!     m = np.zeros((n, n))
//!     for p in pairs:
//!         s = np.float64(np.float32(p["strength"]))
//!         m[idx[p["preferred_terrain"]], idx[p["other_terrain"]]] += (1 + s) / 2
//!         m[idx[p["other_terrain"]], idx[p["preferred_terrain"]]] += (1 - s) / 2
//!     theta = choix.ilsr_pairwise_dense(m, max_iter=100000, tol=1e-14)
//!     h = -theta / beta
//!     h -= h.mean()
//!     true = np.array([cost[t] for t in ids]); true -= true.mean()
//!     return {"beta": beta, "terrains": ids, "pairs": pairs,
//!             "choix_costs": [float(x) for x in h], "true_costs": [float(x) for x in true]}
//! out = {"consistent": [case(False, b) for b in [1.0, 5.0] * 6],
//!        "noisy": [case(True, b) for b in [1.0, 5.0] * 6]}
//! print(json.dumps(out, indent=1))
//! ```

use serde::Deserialize;
use spacer_prefs::{
    infer_costs, BradleyTerry, InferenceConfig, InferenceMethod, PairWeighting, Patch,
    ScaledPreference,
};

#[derive(Deserialize)]
struct Vectors {
    consistent: Vec<Case>,
    noisy: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    beta: f32,
    terrains: Vec<u32>,
    pairs: Vec<Pair>,
    choix_costs: Vec<f64>,
    true_costs: Vec<f64>,
}

#[derive(Deserialize)]
struct Pair {
    preferred_terrain: u32,
    other_terrain: u32,
    strength: f32,
}

fn vectors() -> Vectors {
    let text = include_str!("data/choix_bt.json");
    match serde_json::from_str(text) {
        Ok(vectors) => vectors,
        Err(error) => panic!("tests/data/choix_bt.json does not parse: {error}"),
    }
}

fn pairs_of(case: &Case) -> Vec<ScaledPreference> {
    case.pairs
        .iter()
        .map(|p| {
            ScaledPreference::new(Patch::file("a.png"), Patch::file("b.png"), p.strength)
                .with_terrains(p.preferred_terrain, p.other_terrain)
        })
        .collect()
}

const LEAST_SQUARES: InferenceConfig = InferenceConfig {
    method: InferenceMethod::LeastSquares,
    weighting: PairWeighting::Uniform,
    map_to_unit: false,
    max_iterations: 100,
    tolerance: 1e-12,
};
const FISHER: InferenceConfig = InferenceConfig {
    weighting: PairWeighting::Fisher,
    ..LEAST_SQUARES
};
const MAXIMUM_LIKELIHOOD: InferenceConfig = InferenceConfig {
    method: InferenceMethod::MaximumLikelihood,
    ..LEAST_SQUARES
};

/// Largest absolute difference between our centred costs and choix's, per case, worst case.
fn worst_disagreement(cases: &[Case], config: &InferenceConfig) -> f64 {
    let mut worst = 0.0f64;
    for (k, case) in cases.iter().enumerate() {
        let bt = BradleyTerry { beta: case.beta };
        let estimate = match infer_costs(&pairs_of(case), &bt, config) {
            Ok(estimate) => estimate,
            Err(error) => panic!("case {k}: {error}"),
        };
        assert_eq!(estimate.terrains, case.terrains, "case {k}");
        assert!(estimate.is_connected(), "case {k}");
        for (ours, theirs) in estimate.costs.iter().zip(&case.choix_costs) {
            worst = worst.max((ours - theirs).abs());
        }
    }
    worst
}

#[test]
fn consistent_contexts_agree_with_choix_to_1e_6() {
    let cases = vectors().consistent;
    assert_eq!(cases.len(), 12);
    for config in [LEAST_SQUARES, FISHER, MAXIMUM_LIKELIHOOD] {
        let worst = worst_disagreement(&cases, &config);
        eprintln!(
            "consistent, {:?}/{:?}: max |ours - choix| = {worst:.3e}",
            config.method, config.weighting
        );
        assert!(worst < 1e-6, "{config:?}: {worst}");
    }
    // And both recover the costs the strengths were made from (f32 rounding of strengths only).
    for case in &cases {
        for (theirs, truth) in case.choix_costs.iter().zip(&case.true_costs) {
            assert!((theirs - truth).abs() < 1e-5);
        }
    }
}

#[test]
fn noisy_contexts_maximum_likelihood_agrees_with_choix() {
    let cases = vectors().noisy;
    assert_eq!(cases.len(), 12);
    let worst = worst_disagreement(&cases, &MAXIMUM_LIKELIHOOD);
    eprintln!("noisy, maximum likelihood: max |ours - choix| = {worst:.3e}");
    assert!(worst < 1e-6, "{worst}");
}

#[test]
fn noisy_contexts_least_squares_is_close_to_choix() {
    // Least squares is not the maximum-likelihood estimator, so on noisy contexts it differs
    // from choix; the Fisher weighting (the likelihood linearised at the data) comes closer.
    let cases = vectors().noisy;
    let uniform = worst_disagreement(&cases, &LEAST_SQUARES);
    let fisher = worst_disagreement(&cases, &FISHER);
    eprintln!(
        "noisy, least squares: max |ours - choix| = {uniform:.3e} (uniform), {fisher:.3e} (fisher)"
    );
    assert!(uniform < UNIFORM_BOUND, "{uniform}");
    assert!(fisher < FISHER_BOUND, "{fisher}");
}

/// Bounds a little above the figures measured on the committed vectors: 0.109 (uniform) and
/// 0.042 (Fisher) in cost units, for gap noise of standard deviation 0.15.
const UNIFORM_BOUND: f64 = 0.12;
const FISHER_BOUND: f64 = 0.05;
