//! The context-level inverse on hand-made graphs: components, cycles, residuals, unit mapping.

use spacer_prefs::{
    infer_costs, BradleyTerry, Error, InferenceConfig, InferenceMethod, Patch, ScaledPreference,
};

/// A pair `preferred < other` with the strength that asks for `gap` under `bt`.
fn pair(bt: &BradleyTerry, preferred: u32, other: u32, gap: f64) -> ScaledPreference {
    let strength = bt.strength_from_gap_f64(gap) as f32;
    ScaledPreference::new(
        Patch::file(format!("{preferred}.png")),
        Patch::file(format!("{other}.png")),
        strength,
    )
    .with_terrains(preferred, other)
}

#[test]
fn chain_recovers_gaps_and_maps_into_unit_range() -> Result<(), Error> {
    let bt = BradleyTerry { beta: 5.0 };
    let pairs = [pair(&bt, 10, 20, 0.3), pair(&bt, 20, 30, 0.5)];
    let config = InferenceConfig {
        map_to_unit: true,
        ..InferenceConfig::default()
    };
    let estimate = infer_costs(&pairs, &bt, &config)?;
    assert_eq!(estimate.terrains, vec![10, 20, 30]);
    let cost = |t| estimate.cost_of(t).unwrap_or(f64::NAN);
    assert!((cost(20) - cost(10) - 0.3).abs() < 1e-5);
    assert!((cost(30) - cost(20) - 0.5).abs() < 1e-5);
    assert!((cost(10) + cost(20) + cost(30)).abs() < 1e-9);
    // Range 0.8 fits in [0, 1]: shifted only, gaps kept.
    assert_eq!(estimate.unit_scales, Some(vec![1.0]));
    let unit = |t| estimate.unit_cost_of(t).unwrap_or(f64::NAN);
    assert!(unit(10).abs() < 1e-12 && (unit(30) - 0.8).abs() < 1e-5);
    assert!(estimate.max_abs_residual < 1e-5 && estimate.is_acyclic() && estimate.is_connected());
    assert_eq!(estimate.cost_of(99), None);
    Ok(())
}

#[test]
fn paper_beta_overflows_the_unit_range_and_the_mapping_rescales() -> Result<(), Error> {
    // Strength 0.9 at beta = 1 asks for a gap of 2.94, beyond the [0, 1] cost range.
    let bt = BradleyTerry::default();
    let pairs =
        [ScaledPreference::new(Patch::file("a"), Patch::file("b"), 0.9).with_terrains(0, 1)];
    let estimate = infer_costs(
        &pairs,
        &bt,
        &InferenceConfig {
            map_to_unit: true,
            ..Default::default()
        },
    )?;
    let gap = estimate.cost_of(1).unwrap_or(0.0) - estimate.cost_of(0).unwrap_or(0.0);
    assert!((gap - 2.0 * 0.9f64.atanh()).abs() < 1e-6, "{gap}");
    let scale = estimate
        .unit_scales
        .as_ref()
        .and_then(|s| s.first().copied())
        .unwrap_or(0.0);
    assert!((scale - 1.0 / gap).abs() < 1e-9);
    assert_eq!(estimate.unit_costs, Some(vec![0.0, 1.0]));
    Ok(())
}

#[test]
fn disconnected_components_are_reported() -> Result<(), Error> {
    let bt = BradleyTerry { beta: 5.0 };
    let pairs = [
        pair(&bt, 1, 2, 0.2),
        pair(&bt, 7, 8, 0.4),
        pair(&bt, 2, 3, 0.1),
    ];
    let estimate = infer_costs(&pairs, &bt, &InferenceConfig::default())?;
    assert!(!estimate.is_connected());
    assert_eq!(estimate.components, vec![vec![1, 2, 3], vec![7, 8]]);
    assert_eq!(estimate.component_of, vec![0, 0, 0, 1, 1]);
    // Each component is centred on its own.
    let sum_second = estimate.cost_of(7).unwrap_or(1.0) + estimate.cost_of(8).unwrap_or(1.0);
    assert!(sum_second.abs() < 1e-12);
    assert!(
        (estimate.cost_of(8).unwrap_or(0.0) - estimate.cost_of(7).unwrap_or(0.0) - 0.4).abs()
            < 1e-5
    );
    Ok(())
}

#[test]
fn contradictory_cycle_is_reported_with_residuals() -> Result<(), Error> {
    let bt = BradleyTerry { beta: 5.0 };
    // 0 < 1 < 2 < 0, plus a consistent tail 2 < 3.
    let pairs = [
        pair(&bt, 0, 1, 0.2),
        pair(&bt, 1, 2, 0.2),
        pair(&bt, 2, 0, 0.2),
        pair(&bt, 2, 3, 0.3),
    ];
    let estimate = infer_costs(&pairs, &bt, &InferenceConfig::default())?;
    assert_eq!(estimate.cycles.len(), 1);
    let cycle = &estimate.cycles[0];
    assert_eq!(cycle.terrains, vec![0, 1, 2]);
    assert_eq!(cycle.pairs, vec![0, 1, 2]);
    // The symmetric cycle cancels: all three costs equal, each cycle pair misses by its gap.
    for r in &estimate.residuals[..3] {
        assert!(r.fitted_gap.abs() < 1e-9 && (r.residual + r.target_gap).abs() < 1e-9);
        assert!(r.order_violated);
    }
    assert!(!estimate.residuals[3].order_violated && estimate.residuals[3].residual.abs() < 1e-9);
    assert!(estimate.max_abs_residual > 0.19 && estimate.rms_residual > 0.1);
    Ok(())
}

#[test]
fn ties_count_both_ways_in_cycles() -> Result<(), Error> {
    let bt = BradleyTerry { beta: 5.0 };
    // 0 < 1 strictly, 1 = 0 (strength 0): contradictory. 2 = 3 alone is fine.
    let tie =
        |a, b| ScaledPreference::new(Patch::file("a"), Patch::file("b"), 0.0).with_terrains(a, b);
    let pairs = [pair(&bt, 0, 1, 0.2), tie(1, 0), tie(2, 3)];
    let estimate = infer_costs(&pairs, &bt, &InferenceConfig::default())?;
    assert_eq!(estimate.cycles.len(), 1);
    assert_eq!(estimate.cycles[0].terrains, vec![0, 1]);
    assert_eq!(estimate.cycles[0].pairs, vec![0, 1]);
    assert!(estimate.cost_of(2) == estimate.cost_of(3));
    // Same terrain on both sides with a strict preference is a cycle of one.
    let selfish = [pair(&bt, 4, 4, 0.2)];
    let estimate = infer_costs(&selfish, &bt, &InferenceConfig::default())?;
    assert_eq!(estimate.cycles[0].terrains, vec![4]);
    assert!(estimate.residuals[0].order_violated);
    Ok(())
}

#[test]
fn maximum_likelihood_handles_strength_one() -> Result<(), Error> {
    let bt = BradleyTerry { beta: 5.0 };
    let one = ScaledPreference::new(Patch::file("a"), Patch::file("b"), 1.0).with_terrains(0, 1);
    let config = InferenceConfig {
        method: InferenceMethod::MaximumLikelihood,
        ..Default::default()
    };
    let estimate = infer_costs(&[one], &bt, &config)?;
    let gap = estimate.cost_of(1).unwrap_or(0.0) - estimate.cost_of(0).unwrap_or(0.0);
    assert!((gap - f64::from(bt.max_gap())).abs() < 1e-4, "{gap}");
    Ok(())
}

#[test]
fn bad_input_is_an_error() {
    let bt = BradleyTerry::default();
    let config = InferenceConfig::default();
    assert!(matches!(
        infer_costs(&[], &bt, &config),
        Err(Error::NoPairs)
    ));
    let no_ids = ScaledPreference::new(Patch::file("a"), Patch::file("b"), 0.5);
    assert!(matches!(
        infer_costs(std::slice::from_ref(&no_ids), &bt, &config),
        Err(Error::MissingTerrainId {
            index: 0,
            field: "preferred_terrain"
        })
    ));
    let mut half = no_ids.clone();
    half.preferred_terrain = Some(1);
    assert!(matches!(
        infer_costs(&[pair(&bt, 0, 1, 0.1), half], &bt, &config),
        Err(Error::MissingTerrainId {
            index: 1,
            field: "other_terrain"
        })
    ));
    let nan = ScaledPreference {
        strength: f32::NAN,
        ..no_ids.with_terrains(0, 1)
    };
    assert!(matches!(
        infer_costs(&[nan], &bt, &config),
        Err(Error::InvalidPair {
            index: 0,
            field: "strength",
            ..
        })
    ));
    let bad_beta = BradleyTerry { beta: 0.0 };
    assert!(matches!(
        infer_costs(&[pair(&bt, 0, 1, 0.1)], &bad_beta, &config),
        Err(Error::InvalidBeta { .. })
    ));
    let bad_tol = InferenceConfig {
        tolerance: f64::NAN,
        ..config
    };
    assert!(matches!(
        infer_costs(&[pair(&bt, 0, 1, 0.1)], &bt, &bad_tol),
        Err(Error::InvalidConfig { .. })
    ));
}
