//! The JSON format: round trips, every validation error (with field and index), atomic save.

use spacer_prefs::{
    Error, Patch, PreferenceContext, ScaledPreference, CONTEXT_FORMAT_VERSION, MAX_CONTEXT_PAIRS,
};

/// A context with `pairs` (raw JSON pair objects) and version 1.
fn doc(pairs: &[&str]) -> String {
    format!(r#"{{"version": 1, "pairs": [{}]}}"#, pairs.join(","))
}

const GOOD: &str = r#"{"preferred": {"kind": "rect", "x": 0, "y": 0, "width": 8, "height": 8},
    "other": {"kind": "rect", "x": 8, "y": 0, "width": 8, "height": 8}, "strength": 0.5}"#;

fn error_of(text: &str, image_size: Option<(u32, u32)>) -> Error {
    match PreferenceContext::from_json_str(text, image_size) {
        Ok(context) => panic!("expected an error, loaded {context:?}"),
        Err(error) => error,
    }
}

fn assert_invalid(error: Error, want_index: usize, want_field: &str, want_text: &str) {
    let message = error.to_string();
    match error {
        Error::InvalidPair { index, field, .. } => {
            assert_eq!(index, want_index, "{message}");
            assert_eq!(field, want_field, "{message}");
        }
        other => panic!("expected InvalidPair, got {other:?}"),
    }
    assert!(message.contains(want_text), "{message}");
    assert!(message.contains(&format!("pair {want_index}")), "{message}");
}

#[test]
fn example_file_loads_and_round_trips() -> Result<(), Error> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/examples/context.json");
    let context = PreferenceContext::load(&path, Some((256, 256)))?;
    assert_eq!(context.len(), 3);
    assert_eq!(context.pairs[0].preferred_terrain, Some(0));
    let back = PreferenceContext::from_json_str(&context.to_json_string()?, Some((256, 256)))?;
    assert_eq!(back, context);
    Ok(())
}

#[test]
fn terrain_ids_are_optional() -> Result<(), Error> {
    let context = PreferenceContext::from_json_str(&doc(&[GOOD]), None)?;
    assert_eq!(context.pairs[0].preferred_terrain, None);
    assert!(!context.to_json_string()?.contains("terrain"));
    Ok(())
}

#[test]
fn strength_outside_unit_interval() {
    let bad = GOOD.replace("0.5", "1.5");
    assert_invalid(
        error_of(&doc(&[GOOD, &bad]), None),
        1,
        "strength",
        "outside [0, 1]",
    );
    let bad = GOOD.replace("0.5", "-0.01");
    assert_invalid(
        error_of(&doc(&[&bad]), None),
        0,
        "strength",
        "outside [0, 1]",
    );
}

#[test]
fn strength_not_finite() {
    // JSON has no NaN; 1e39 overflows f32 to infinity.
    let bad = GOOD.replace("0.5", "1e39");
    assert_invalid(
        error_of(&doc(&[GOOD, GOOD, &bad]), None),
        2,
        "strength",
        "finite",
    );
    let context = PreferenceContext {
        pairs: vec![ScaledPreference::new(
            Patch::rect(0, 0, 1, 1),
            Patch::rect(1, 0, 1, 1),
            f32::NAN,
        )],
    };
    assert_invalid(
        context.validate(None).err().unwrap_or(Error::EmptyContext),
        0,
        "strength",
        "NaN",
    );
    // Saving refuses what could not be loaded back.
    assert!(context.to_json_string().is_err());
}

#[test]
fn strength_of_wrong_type_is_named() {
    let bad = GOOD.replace("0.5", "\"strong\"");
    let error = error_of(&doc(&[GOOD, &bad]), None);
    assert!(
        matches!(error, Error::PairShape { index: 1, .. }),
        "{error:?}"
    );
    let missing = GOOD.replace(r#", "strength": 0.5"#, "");
    let message = error_of(&doc(&[&missing]), None).to_string();
    assert!(
        message.contains("pair 0") && message.contains("strength"),
        "{message}"
    );
    let typo = GOOD.replace("strength", "strenght");
    let message = error_of(&doc(&[&typo]), None).to_string();
    assert!(message.contains("strenght"), "{message}");
}

#[test]
fn empty_patch() {
    let bad = GOOD.replace(
        r#""width": 8, "height": 8}, "strength""#,
        r#""width": 0, "height": 8}, "strength""#,
    );
    assert_invalid(error_of(&doc(&[&bad]), None), 0, "other", "empty");
    let bad = GOOD.replace(
        r#"{"kind": "rect", "x": 0, "y": 0, "width": 8, "height": 8}"#,
        r#"{"kind": "file", "path": ""}"#,
    );
    assert_invalid(error_of(&doc(&[&bad]), None), 0, "preferred", "empty path");
}

#[test]
fn out_of_bounds_patch_only_when_size_known() -> Result<(), Error> {
    let text = doc(&[GOOD]);
    PreferenceContext::from_json_str(&text, None)?;
    PreferenceContext::from_json_str(&text, Some((16, 8)))?;
    assert_invalid(
        error_of(&text, Some((15, 8))),
        0,
        "other",
        "outside the 15 x 8 image",
    );
    assert_invalid(error_of(&text, Some((16, 7))), 0, "preferred", "outside");
    // Coordinates that overflow u32 are caught even without an image size.
    let huge = GOOD.replace(r#""x": 8"#, r#""x": 4294967295"#);
    assert_invalid(
        error_of(&doc(&[&huge]), None),
        0,
        "other",
        "largest possible image",
    );
    Ok(())
}

#[test]
fn same_patch_on_both_sides() {
    let bad = GOOD.replace(r#""x": 8"#, r#""x": 0"#);
    assert_invalid(
        error_of(&doc(&[GOOD, &bad]), None),
        1,
        "other",
        "same patch",
    );
}

#[test]
fn empty_and_too_long() {
    assert!(matches!(error_of(&doc(&[]), None), Error::EmptyContext));
    let many = vec![GOOD; MAX_CONTEXT_PAIRS + 1];
    let error = error_of(&doc(&many), None);
    assert!(
        matches!(error, Error::TooLong { len: 17, max: 16 }),
        "{error:?}"
    );
    let enough = vec![GOOD; MAX_CONTEXT_PAIRS];
    assert!(PreferenceContext::from_json_str(&doc(&enough), None).is_ok());
}

#[test]
fn versions() {
    let text = doc(&[GOOD]);
    for (bad, shown) in [
        ("2", "2"),
        ("\"1\"", "\"1\""),
        ("1.5", "1.5"),
        ("1.0", "1.0"),
        ("null", "null"),
    ] {
        let error = error_of(
            &text.replace(r#""version": 1"#, &format!(r#""version": {bad}"#)),
            None,
        );
        let message = error.to_string();
        assert!(
            matches!(
                error,
                Error::UnsupportedVersion {
                    supported: CONTEXT_FORMAT_VERSION,
                    ..
                }
            ),
            "{message}"
        );
        assert!(message.contains(shown), "{message}");
    }
    let error = error_of(&text.replace(r#""version": 1, "#, ""), None);
    assert!(
        matches!(error, Error::MissingField { field: "version" }),
        "{error:?}"
    );
}

#[test]
fn top_level_shape() {
    assert!(matches!(error_of("[]", None), Error::NotAnObject { .. }));
    assert!(matches!(
        error_of("{\"version\": 1}", None),
        Error::MissingField { field: "pairs" }
    ));
    assert!(matches!(
        error_of("{\"version\": 1, \"pairs\": {}}", None),
        Error::PairsNotArray { .. }
    ));
    let error = error_of(
        &doc(&[GOOD]).replace("\"pairs\"", "\"comment\": \"x\", \"pairs\""),
        None,
    );
    assert!(
        matches!(error, Error::UnknownField { ref field } if field == "comment"),
        "{error:?}"
    );
    let message = error_of("{\"version\": 1, ", None).to_string();
    assert!(
        message.contains("not valid json") && message.contains("line 1"),
        "{message}"
    );
}

#[test]
fn save_is_atomic_and_round_trips() -> Result<(), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("context.json");
    std::fs::write(&path, "old contents")?;
    let context = PreferenceContext::new(vec![ScaledPreference::new(
        Patch::rect(0, 0, 2, 2),
        Patch::file("b.png"),
        0.25,
    )
    .with_terrains(3, 9)])?;
    context.save_atomic(&path)?;
    assert_eq!(PreferenceContext::load(&path, None)?, context);
    // Only the target file is left: no temporary file beside it.
    let names: Vec<_> = std::fs::read_dir(dir.path())?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    // A failed save leaves the old file untouched.
    let invalid = PreferenceContext { pairs: Vec::new() };
    assert!(invalid.save_atomic(&path).is_err());
    assert_eq!(PreferenceContext::load(&path, None)?, context);
    // A directory that does not exist gives an io error naming the path.
    let missing = dir.path().join("no/such/dir/context.json");
    let message = context
        .save_atomic(&missing)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(message.contains("no/such/dir"), "{message}");
    let message = PreferenceContext::load(&missing, None)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(message.contains("cannot read"), "{message}");
    Ok(())
}

#[test]
fn file_paths_resolve_against_the_context_directory() {
    let base = std::path::Path::new("/data/run");
    assert_eq!(
        Patch::file("p/a.png").resolved_path(base),
        Some(base.join("p/a.png"))
    );
    assert_eq!(
        Patch::file("/abs/a.png").resolved_path(base),
        Some("/abs/a.png".into())
    );
    assert_eq!(Patch::rect(0, 0, 1, 1).resolved_path(base), None);
}

#[test]
fn iteration_helpers() -> Result<(), Error> {
    let context = PreferenceContext::from_json_str(
        &doc(&[GOOD, GOOD.replace("0.5", "0.75").as_str()]),
        None,
    )?;
    assert_eq!(context.len(), 2);
    assert!(!context.is_empty());
    let strengths: Vec<f32> = context.iter().map(|p| p.strength).collect();
    assert_eq!(strengths, vec![0.5, 0.75]);
    assert_eq!((&context).into_iter().count(), 2);
    Ok(())
}
