//! Never a panic: arbitrary bytes, arbitrary JSON values and near-valid documents go to the loader.

use proptest::prelude::*;
use serde_json::{json, Map, Value};
use spacer_prefs::{PreferenceContext, MAX_CONTEXT_PAIRS};

use crate::strategies::deterministic;

/// Any JSON value, nested a few levels, with numbers at the edges of f32 and u32.
fn any_json() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(|n| json!(n)),
        any::<u64>().prop_map(|n| json!(n)),
        any::<f64>()
            .prop_filter("json numbers are finite", |x| x.is_finite())
            .prop_map(|x| json!(x)),
        prop_oneof![
            Just(json!(1)),
            Just(json!(0.0)),
            Just(json!(1e39)),
            Just(json!(4294967296u64)),
            Just(json!(-1))
        ],
        prop_oneof![
            Just("rect".to_owned()),
            Just("file".to_owned()),
            Just("version".to_owned()),
            ".{0,12}".prop_map(String::from),
        ]
        .prop_map(Value::String),
    ];
    leaf.prop_recursive(4, 48, 6, |inner| {
        let key = prop_oneof![
            Just("version".to_owned()),
            Just("pairs".to_owned()),
            Just("preferred".to_owned()),
            Just("other".to_owned()),
            Just("strength".to_owned()),
            Just("kind".to_owned()),
            Just("x".to_owned()),
            Just("width".to_owned()),
            Just("path".to_owned()),
            Just("preferred_terrain".to_owned()),
            "[a-z]{1,6}".prop_map(String::from),
        ];
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            proptest::collection::vec((key, inner), 0..6)
                .prop_map(|fields| Value::Object(fields.into_iter().collect::<Map<_, _>>())),
        ]
    })
}

/// A valid-looking document whose pairs' fields are replaced by arbitrary values.
fn near_valid() -> impl Strategy<Value = Value> {
    let patch = prop_oneof![
        (any::<u32>(), any::<u32>(), any::<u32>(), any::<u32>()).prop_map(
            |(x, y, w, h)| json!({"kind": "rect", "x": x, "y": y, "width": w, "height": h})
        ),
        ".{0,6}".prop_map(|p| json!({"kind": "file", "path": p})),
        any_json(),
    ];
    let strength = prop_oneof![(-2.0f64..3.0).prop_map(|s| json!(s)), any_json()];
    let pair = (
        patch.clone(),
        patch,
        strength,
        proptest::option::of(any::<u32>()),
    )
        .prop_map(|(p, o, s, t)| {
            let mut pair = json!({"preferred": p, "other": o, "strength": s});
            if let (Some(t), Some(map)) = (t, pair.as_object_mut()) {
                map.insert("preferred_terrain".into(), json!(t));
            }
            pair
        });
    (
        proptest::collection::vec(pair, 0..MAX_CONTEXT_PAIRS + 3),
        prop_oneof![Just(json!(1)), any_json()],
    )
        .prop_map(|(pairs, version)| json!({"version": version, "pairs": pairs}))
}

fn image_size() -> impl Strategy<Value = Option<(u32, u32)>> {
    proptest::option::of((any::<u32>(), any::<u32>()))
}

proptest! {
    #![proptest_config(deterministic(512))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256), size in image_size()) {
        let text = String::from_utf8_lossy(&bytes);
        let _ = PreferenceContext::from_json_str(&text, size);
    }

    #[test]
    fn arbitrary_json_never_panics(value in any_json(), size in image_size()) {
        let text = value.to_string();
        let _ = PreferenceContext::from_json_str(&text, size);
        let _ = PreferenceContext::from_json_value(value, size);
    }

    #[test]
    fn near_valid_documents_never_panic_and_loaded_ones_round_trip(value in near_valid(), size in image_size()) {
        if let Ok(context) = PreferenceContext::from_json_value(value, size) {
            prop_assert!(context.validate(size).is_ok());
            let text = context.to_json_string();
            prop_assert!(text.is_ok());
            let back = PreferenceContext::from_json_str(&text.unwrap_or_default(), size);
            prop_assert_eq!(back.ok(), Some(context));
        }
    }
}

#[test]
fn deep_nesting_is_an_error_not_a_stack_overflow() {
    let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    assert!(PreferenceContext::from_json_str(&deep, None).is_err());
    let deep_pairs = format!(
        r#"{{"version": 1, "pairs": {}{}}}"#,
        "[".repeat(5000),
        "]".repeat(5000)
    );
    assert!(PreferenceContext::from_json_str(&deep_pairs, None).is_err());
}

proptest! {
    #![proptest_config(deterministic(256))]

    #[test]
    fn valid_contexts_round_trip(pairs in proptest::collection::vec(crate::strategies::pair(6), 1..=MAX_CONTEXT_PAIRS)) {
        let context = PreferenceContext { pairs };
        prop_assert!(context.validate(Some((256, 256))).is_ok());
        let text = context.to_json_string();
        prop_assert!(text.is_ok());
        let back = PreferenceContext::from_json_str(&text.unwrap_or_default(), Some((256, 256)));
        prop_assert_eq!(back.ok(), Some(context));
    }

    #[test]
    fn inverse_never_panics_on_valid_pairs(
        pairs in proptest::collection::vec(crate::strategies::pair(6), 1..24),
        bt in crate::strategies::bradley_terry(),
        ml in any::<bool>(),
        fisher in any::<bool>(),
    ) {
        let config = spacer_prefs::InferenceConfig {
            method: if ml { spacer_prefs::InferenceMethod::MaximumLikelihood } else { spacer_prefs::InferenceMethod::LeastSquares },
            weighting: if fisher { spacer_prefs::PairWeighting::Fisher } else { spacer_prefs::PairWeighting::Uniform },
            map_to_unit: true,
            ..Default::default()
        };
        let estimate = spacer_prefs::infer_costs(&pairs, &bt, &config);
        prop_assert!(estimate.is_ok(), "{:?}", estimate.err());
        let Ok(estimate) = estimate else { return Ok(()) };
        prop_assert_eq!(estimate.residuals.len(), pairs.len());
        prop_assert!(estimate.costs.iter().all(|c| c.is_finite()));
        prop_assert!(estimate.unit_costs.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
        let n_in_components: usize = estimate.components.iter().map(Vec::len).sum();
        prop_assert_eq!(n_in_components, estimate.terrains.len());
    }
}
