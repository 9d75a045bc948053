//! Benchmarks of spacer-prefs: context parsing and the context-level inverse.

use criterion::{criterion_group, criterion_main, Criterion};
use spacer_prefs::{
    infer_costs, BradleyTerry, InferenceConfig, InferenceMethod, Patch, PreferenceContext,
    ScaledPreference, MAX_CONTEXT_PAIRS,
};

/// A full-length context over 8 terrains with costs `t / 8`, consistent under `bt`.
fn full_context(bt: &BradleyTerry) -> PreferenceContext {
    let pairs = (0..MAX_CONTEXT_PAIRS)
        .map(|k| {
            let (a, b) = ((k % 8) as u32, ((k * 3 + 1) % 8) as u32);
            let (p, o) = if a <= b { (a, b) } else { (b, a) };
            let strength = bt.strength_from_gap((o - p) as f32 / 8.0);
            let x = (k as u32) * 16;
            ScaledPreference::new(Patch::rect(x, 0, 8, 8), Patch::rect(x, 8, 8, 8), strength)
                .with_terrains(p, o)
        })
        .collect();
    PreferenceContext { pairs }
}

fn benches(c: &mut Criterion) {
    let bt = BradleyTerry { beta: 5.0 };
    let context = full_context(&bt);
    let text = context.to_json_string().unwrap_or_default();
    c.bench_function("parse_and_validate_16_pairs", |b| {
        b.iter(|| PreferenceContext::from_json_str(std::hint::black_box(&text), Some((512, 512))))
    });
    let least_squares = InferenceConfig::default();
    let maximum_likelihood = InferenceConfig {
        method: InferenceMethod::MaximumLikelihood,
        ..least_squares
    };
    // Guard: a benchmark must never go fast by being wrong.
    match infer_costs(&context.pairs, &bt, &maximum_likelihood) {
        Ok(estimate) => assert!(estimate.max_abs_residual < 1e-4, "inverse is wrong"),
        Err(error) => panic!("inverse failed: {error}"),
    }
    c.bench_function("infer_costs_least_squares_16_pairs", |b| {
        b.iter(|| infer_costs(std::hint::black_box(&context.pairs), &bt, &least_squares))
    });
    c.bench_function("infer_costs_maximum_likelihood_16_pairs", |b| {
        b.iter(|| {
            infer_costs(
                std::hint::black_box(&context.pairs),
                &bt,
                &maximum_likelihood,
            )
        })
    });
}

criterion_group!(bench_group, benches);
criterion_main!(bench_group);
