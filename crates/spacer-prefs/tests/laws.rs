//! Laws of the Bradley-Terry model and of the context-level inverse (deterministic proptest).

use proptest::prelude::*;
use spacer_prefs::{infer_costs, InferenceConfig, InferenceMethod, PairWeighting, MAX_STRENGTH};

use crate::strategies::{bradley_terry, consistent_pairs, costs_and_graph, deterministic};

fn configs() -> [InferenceConfig; 3] {
    let base = InferenceConfig::default();
    [
        base,
        InferenceConfig {
            weighting: PairWeighting::Fisher,
            ..base
        },
        InferenceConfig {
            method: InferenceMethod::MaximumLikelihood,
            ..base
        },
    ]
}

proptest! {
    #![proptest_config(deterministic(512))]

    #[test]
    fn inverse_of_forward_is_identity(bt in bradley_terry(), scaled_gap in -12.0f64..12.0) {
        // Double precision, away from the clamp (|beta * gap| <= 12 keeps strength < MAX_STRENGTH).
        let gap = scaled_gap / f64::from(bt.beta);
        let back = bt.gap_from_strength_f64(bt.strength_from_gap_f64(gap));
        prop_assert!((back - gap).abs() <= 1e-8 * (1.0 + gap.abs()), "{gap} -> {back}");
        // Single precision: the error is the rounding of the strength times the slope of the inverse.
        let gap32 = gap as f32;
        let strength = bt.strength_from_gap(gap32);
        let slope = 2.0 / (f64::from(bt.beta) * (1.0 - f64::from(strength).powi(2)).max(1e-12));
        let tolerance = 4.0 * f64::from(f32::EPSILON) * (slope + f64::from(gap32.abs()));
        let back32 = bt.gap_from_strength(strength);
        prop_assert!(f64::from((back32 - gap32).abs()) <= tolerance, "{gap32} -> {back32} (tol {tolerance})");
    }

    #[test]
    fn larger_strength_gives_larger_gap(bt in bradley_terry(), a in 0.0f32..=1.0, b in 0.0f32..=1.0) {
        prop_assume!(a != b);
        let (low, high) = if a < b { (a, b) } else { (b, a) };
        // Strict below the clamp (every distinct f32 strength gives a distinct f64 gap) ...
        if f64::from(high) <= MAX_STRENGTH {
            prop_assert!(bt.gap_from_strength_f64(f64::from(low)) < bt.gap_from_strength_f64(f64::from(high)));
        }
        // ... and never decreasing in single precision.
        prop_assert!(bt.gap_from_strength(low) <= bt.gap_from_strength(high));
        prop_assert!(bt.gap_from_strength(low) >= 0.0);
    }

    #[test]
    fn swapping_the_pair_negates_the_gap(bt in bradley_terry(), mu_a in -3.0f32..3.0, mu_b in -3.0f32..3.0, s in -1.0f32..=1.0) {
        prop_assert_eq!(bt.strength_from_mask_means(mu_b, mu_a), -bt.strength_from_mask_means(mu_a, mu_b));
        prop_assert_eq!(bt.gap_from_strength(-s), -bt.gap_from_strength(s));
        let gap = mu_b - mu_a;
        prop_assert_eq!(bt.strength_from_gap(-gap), -bt.strength_from_gap(gap));
    }

    #[test]
    fn strength_zero_exactly_when_costs_equal(bt in bradley_terry(), mu_a in -1.0f32..1.0, mu_b in -1.0f32..1.0, s in 0.0f32..=1.0) {
        prop_assert_eq!(bt.strength_from_mask_means(mu_a, mu_b) == 0.0, mu_a == mu_b);
        prop_assert_eq!(bt.strength_from_mask_means(mu_a, mu_a), 0.0);
        prop_assert_eq!(bt.gap_from_strength(s) == 0.0, s == 0.0);
    }

    #[test]
    fn curation_formula_equals_forward_model(bt in bradley_terry(), mu_pref in -5.0f32..5.0, mu_other in -5.0f32..5.0) {
        let softmax = bt.curation_strength(mu_pref, mu_other);
        let forward = bt.strength_from_mask_means(mu_pref, mu_other);
        prop_assert!((softmax - forward).abs() <= 2e-7, "{softmax} vs {forward}");
    }

    #[test]
    fn context_inverse_recovers_costs_and_is_shift_invariant(
        bt in bradley_terry(),
        (costs, edges) in costs_and_graph(),
        shift in -50.0f64..50.0,
    ) {
        let pairs = consistent_pairs(&bt, &costs, &edges);
        let shifted: Vec<f64> = costs.iter().map(|c| c + shift).collect();
        let shifted_pairs = consistent_pairs(&bt, &shifted, &edges);
        let mean = costs.iter().sum::<f64>() / costs.len() as f64;
        for config in configs() {
            let estimate = infer_costs(&pairs, &bt, &config);
            let shifted_estimate = infer_costs(&shifted_pairs, &bt, &config);
            prop_assert!(estimate.is_ok() && shifted_estimate.is_ok());
            let (Ok(estimate), Ok(shifted_estimate)) = (estimate, shifted_estimate) else { continue };
            prop_assert!(estimate.is_connected());
            prop_assert!(estimate.is_acyclic(), "{:?}", estimate.cycles);
            prop_assert_eq!(estimate.terrains.len(), costs.len());
            for (node, &cost) in costs.iter().enumerate() {
                let got = estimate.costs[node];
                prop_assert!((got - (cost - mean)).abs() < 1e-3, "{config:?}: {got} vs {}", cost - mean);
                prop_assert!((got - shifted_estimate.costs[node]).abs() < 1e-3);
            }
            prop_assert!(estimate.max_abs_residual < 1e-3);
        }
    }
}
