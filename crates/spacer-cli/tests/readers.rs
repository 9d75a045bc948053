//! Every reader of operator input fed arbitrary bytes returns a result, never a panic: the
//! image reader (PNG and JPEG, with the JPEG structure check), the preference context JSON
//! and an anchored checkpoint's training config.

use proptest::prelude::*;

/// A deterministic proptest configuration (fixed seed, no failure files).
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5BACE5),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// A small valid image file in `format`.
fn image_file(format: image::ImageFormat) -> Vec<u8> {
    let image =
        image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([x as u8 * 9, y as u8 * 13, 77]));
    let mut bytes = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut bytes), format)
        .expect("encode");
    bytes
}

/// Image files damaged at random: cut short, bytes overwritten, or bytes inserted.
fn damaged_images() -> impl Strategy<Value = Vec<u8>> {
    let base = prop_oneof![
        Just(image_file(image::ImageFormat::Png)),
        Just(image_file(image::ImageFormat::Jpeg)),
    ];
    (
        base,
        any::<u16>(),
        prop::collection::vec((any::<u16>(), any::<u8>()), 0..8),
        any::<bool>(),
    )
        .prop_map(|(mut bytes, cut, edits, insert)| {
            for (at, value) in edits {
                let i = usize::from(at) % bytes.len().max(1);
                if insert {
                    bytes.insert(i, value);
                } else if let Some(b) = bytes.get_mut(i) {
                    *b = value;
                }
            }
            let keep = bytes.len() - usize::from(cut) % (bytes.len() / 2).max(1);
            bytes.truncate(keep);
            bytes
        })
}

/// Context-like JSON: plausible fields with values of any JSON type, or any text.
fn context_like_text() -> impl Strategy<Value = String> {
    let value = prop_oneof![
        Just("null".to_owned()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        "\"[ -~]{0,10}\"",
        Just("{\"kind\": \"rect\", \"x\": 0, \"y\": 0, \"width\": 8, \"height\": 8}".to_owned()),
        Just("{\"kind\": \"file\", \"path\": \"../../etc/passwd\"}".to_owned()),
    ];
    let pair = (value.clone(), value.clone(), value.clone())
        .prop_map(|(a, b, s)| format!("{{\"preferred\": {a}, \"other\": {b}, \"strength\": {s}}}"));
    let structured = (value, prop::collection::vec(pair, 0..20)).prop_map(|(version, pairs)| {
        format!(
            "{{\"version\": {version}, \"pairs\": [{}]}}",
            pairs.join(", ")
        )
    });
    prop_oneof![3 => structured, 1 => "[ -~]{0,80}"]
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn the_image_reader_never_panics(bytes in damaged_images()) {
        let decoded = std::panic::catch_unwind(|| spacer_cli::decode_image(&bytes, "fuzz").is_ok());
        prop_assert!(decoded.is_ok(), "decode_image panicked");
        let checked = std::panic::catch_unwind(|| spacer_cli::check_jpeg_structure(&bytes).is_ok());
        prop_assert!(checked.is_ok(), "check_jpeg_structure panicked");
    }

    #[test]
    fn the_context_reader_never_panics(text in context_like_text()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("prefs.json");
        std::fs::write(&path, &text).expect("write");
        let loaded = std::panic::catch_unwind(|| spacer_cli::load_context(&path, Some((64, 64))).is_ok());
        prop_assert!(loaded.is_ok(), "load_context panicked on {}", text);
    }

    #[test]
    fn the_training_config_reader_never_panics(
        beta in prop_oneof![any::<f64>().prop_map(|v| format!("{v:?}")), "[ -~]{0,12}"],
        junk in prop::collection::vec(any::<u8>(), 0..64),
    ) {
        let text = format!("{{\"version\": 1, \"synth\": {{\"beta\": {beta}}}}}");
        let parsed = std::panic::catch_unwind(|| {
            (spacer_cli::parse_anchor_beta(text.as_bytes()), spacer_cli::parse_anchor_beta(&junk))
        });
        prop_assert!(parsed.is_ok(), "parse_anchor_beta panicked on {}", text);
        if let Ok((Ok(b), _)) = parsed {
            prop_assert!(b.is_finite() && b > 0.0);
        }
    }
}
