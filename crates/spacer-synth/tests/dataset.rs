//! Scenes, the dataset on disk, resume, the reader and the independent check.

use std::path::Path;

use spacer_prefs::{BradleyTerry, Patch};
use spacer_synth::{
    check_dataset, generate_scene, procedural_bank, sample_path, write_dataset, Dataset, Error,
    PatchSource, SynthConfig, WriteOptions,
};

fn small_cfg() -> SynthConfig {
    SynthConfig {
        size_px: 64,
        patch_size_px: 16,
        ..SynthConfig::default()
    }
}

fn opts(dir: &Path, count: usize, seed: u64) -> WriteOptions {
    WriteOptions {
        out: dir.to_owned(),
        count,
        seed,
        texture_source: "procedural".to_owned(),
        contact_sheet_samples: 3,
    }
}

fn read_all(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir.join("samples"))
        .expect("samples dir")
        .map(|e| {
            let p = e.expect("entry").path();
            (
                p.file_name().expect("name").to_string_lossy().into_owned(),
                std::fs::read(&p).expect("read"),
            )
        })
        .collect();
    files.sort();
    files
}

#[test]
fn scenes_follow_the_bradley_terry_model() {
    let cfg = SynthConfig::default();
    let bank = procedural_bank(cfg.texture_side(), 0).expect("bank");
    let bt = BradleyTerry { beta: cfg.beta };
    let mut lengths = std::collections::BTreeSet::new();
    let mut ks = std::collections::BTreeSet::new();
    for i in 0..40 {
        let scene = generate_scene(&bank, &cfg, 7, i).expect("scene");
        let k = scene.costs_by_label.len();
        ks.insert(k);
        lengths.insert(scene.context.len());
        assert!((2..=6).contains(&k));
        assert!(scene.context.len() <= 8.min(k * (k - 1) / 2));
        // Distinct kinds in one scene.
        let mut kinds: Vec<_> = scene
            .textures_by_label
            .iter()
            .map(|&t| bank.texture(t).kind.clone())
            .collect();
        kinds.sort();
        kinds.dedup();
        assert_eq!(kinds.len(), k);
        for pair in &scene.context.pairs {
            let a = pair.preferred_terrain.expect("terrain") as usize;
            let b = pair.other_terrain.expect("terrain") as usize;
            let (ca, cb) = (scene.costs_by_label[a], scene.costs_by_label[b]);
            assert!(ca <= cb, "preferred side must be the cheaper one");
            assert!((pair.strength - bt.strength_from_gap(cb - ca)).abs() < 1e-6);
            for (patch, label) in [(&pair.preferred, a), (&pair.other, b)] {
                let Patch::Rect {
                    x,
                    y,
                    width,
                    height,
                } = patch
                else {
                    panic!("scene patches are rectangles");
                };
                assert!((8..=32).contains(width) && width == height);
                for yy in *y..y + height {
                    for xx in *x..x + width {
                        assert_eq!(usize::from(scene.labels.get(xx, yy)), label);
                    }
                }
            }
        }
    }
    assert!(lengths.len() >= 4, "context lengths vary: {lengths:?}");
    assert!(ks.len() >= 4, "region counts vary: {ks:?}");
}

#[test]
fn same_seed_same_bytes_and_resume() {
    let cfg = small_cfg();
    let bank = procedural_bank(cfg.texture_side(), 0).expect("bank");
    let a = tempfile::tempdir().expect("tempdir");
    let b = tempfile::tempdir().expect("tempdir");
    let report = write_dataset(&bank, &cfg, &opts(a.path(), 10, 3), &|| {}).expect("write a");
    assert_eq!((report.written, report.skipped), (10, 0));
    assert!(a.path().join("contact_sheet.png").is_file());
    // Interrupted run: 4 samples, then a resume to 10, one of the earlier samples lost.
    write_dataset(&bank, &cfg, &opts(b.path(), 4, 3), &|| {}).expect("write b");
    std::fs::remove_file(sample_path(b.path(), 2, "meta.json")).expect("remove");
    let ticks = std::sync::atomic::AtomicUsize::new(0);
    let report = write_dataset(&bank, &cfg, &opts(b.path(), 10, 3), &|| {
        ticks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .expect("resume b");
    assert_eq!((report.written, report.skipped), (7, 3));
    assert_eq!(ticks.into_inner(), 10);
    assert_eq!(read_all(a.path()), read_all(b.path()));
    // Another seed changes the bytes; reusing the folder with it is refused.
    let err =
        write_dataset(&bank, &cfg, &opts(b.path(), 10, 4), &|| {}).expect_err("seed mismatch");
    assert!(matches!(err, Error::ManifestMismatch { .. }), "{err}");
}

#[test]
fn reader_returns_what_was_written_and_check_passes() {
    let cfg = small_cfg();
    let bank = procedural_bank(cfg.texture_side(), 0).expect("bank");
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(&bank, &cfg, &opts(dir.path(), 12, 11), &|| {}).expect("write");
    let ds = Dataset::open(dir.path()).expect("open");
    assert_eq!(ds.len(), 12);
    ds.validate_all().expect("all samples valid");
    for i in 0..ds.len() {
        let s = ds.get(i).expect("sample");
        let scene = generate_scene(&bank, &cfg, 11, i as u64).expect("scene");
        assert_eq!(s.size, (64, 64));
        assert_eq!(s.image, scene.image);
        assert_eq!(s.labels, scene.labels.labels());
        assert_eq!(s.context, scene.context);
        assert_eq!(s.costs_by_label, scene.costs_by_label);
        for (c, t) in s.costmap.iter().zip(&scene.costmap) {
            assert!((c - t).abs() <= 1.0 / 65535.0);
        }
    }
    let report = check_dataset(dir.path()).expect("check");
    assert_eq!(report.samples, 12);
    assert!(report.max_strength_error < 1e-4);
    assert!(ds.get(12).is_err());
}

#[test]
fn reader_names_missing_and_corrupt_samples() {
    let cfg = small_cfg();
    let bank = procedural_bank(cfg.texture_side(), 0).expect("bank");
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(&bank, &cfg, &opts(dir.path(), 6, 1), &|| {}).expect("write");
    // Corrupt image of sample 4.
    std::fs::write(
        sample_path(dir.path(), 4, "image.png"),
        b"\x89PNG truncated",
    )
    .expect("write");
    let ds = Dataset::open(dir.path()).expect("open");
    let err = ds.get(4).expect_err("corrupt image accepted");
    assert!(err.to_string().contains("sample 4"), "{err}");
    assert!(err.to_string().contains("000004_image.png"), "{err}");
    let err = ds.validate_all().expect_err("validate_all missed it");
    assert!(err.to_string().contains("sample 4"), "{err}");
    let err = check_dataset(dir.path()).expect_err("check passes a corrupt set");
    let _ = err;
    // A strength edited away from the model fails the independent check, naming the sample.
    let ctx_path = sample_path(dir.path(), 1, "context.json");
    let text = std::fs::read_to_string(&ctx_path).expect("read");
    let mut value: serde_json::Value = serde_json::from_str(&text).expect("json");
    let s = value["pairs"][0]["strength"].as_f64().expect("strength");
    value["pairs"][0]["strength"] = serde_json::json!(if s > 0.5 { s - 0.2 } else { s + 0.2 });
    std::fs::write(&ctx_path, value.to_string()).expect("write");
    std::fs::copy(
        sample_path(dir.path(), 0, "image.png"),
        sample_path(dir.path(), 4, "image.png"),
    )
    .expect("repair");
    let err = check_dataset(dir.path()).expect_err("check passes a wrong strength");
    assert!(err.to_string().contains("sample 1"), "{err}");
    assert!(err.to_string().contains("Bradley-Terry"), "{err}");
    // A missing sample makes open fail, naming it.
    std::fs::remove_file(sample_path(dir.path(), 3, "meta.json")).expect("remove");
    let err = Dataset::open(dir.path()).expect_err("incomplete set opened");
    assert!(
        matches!(
            err,
            Error::Incomplete {
                first_missing: 3,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn soft_boundaries_and_other_crops_also_pass_the_check() {
    let cfg = SynthConfig {
        soft_boundaries: true,
        patch_source: PatchSource::OtherCrop,
        ..small_cfg()
    };
    let bank = procedural_bank(cfg.texture_side(), 0).expect("bank");
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(&bank, &cfg, &opts(dir.path(), 5, 2), &|| {}).expect("write");
    let ds = Dataset::open(dir.path()).expect("open");
    let s = ds.get(0).expect("sample");
    for pair in &s.context.pairs {
        let Patch::File { path } = &pair.preferred else {
            panic!("other-crop patches are files");
        };
        assert!(path.is_file());
    }
    check_dataset(dir.path()).expect("check");
    // Soft boundaries change the image but not labels or costs.
    let hard = SynthConfig {
        soft_boundaries: false,
        ..cfg.clone()
    };
    let a = generate_scene(&bank, &cfg, 2, 0).expect("soft");
    let b = generate_scene(&bank, &hard, 2, 0).expect("hard");
    assert_eq!(a.labels, b.labels);
    assert_eq!(a.costmap, b.costmap);
    assert_ne!(a.image, b.image);
}

#[test]
fn bad_configs_are_rejected_with_the_field() {
    for (cfg, field) in [
        (
            SynthConfig {
                k_min: 1,
                ..SynthConfig::default()
            },
            "k_min",
        ),
        (
            SynthConfig {
                beta: 0.0,
                ..SynthConfig::default()
            },
            "beta",
        ),
        (
            SynthConfig {
                cost_set: vec![1.5],
                ..SynthConfig::default()
            },
            "cost_set",
        ),
        (
            SynthConfig {
                max_context_pairs: 99,
                ..SynthConfig::default()
            },
            "max_context_pairs",
        ),
        (
            SynthConfig {
                patch_size_px: 4,
                ..SynthConfig::default()
            },
            "patch_size_px",
        ),
    ] {
        let err = cfg.validate().expect_err("bad config accepted");
        assert!(err.to_string().contains(field), "{err}");
    }
    let parsed: SynthConfig = serde_json::from_str(r#"{"beta": 2.0}"#).expect("partial config");
    assert_eq!(parsed.beta, 2.0);
    assert_eq!(parsed.size_px, 128);
    assert!(serde_json::from_str::<SynthConfig>(r#"{"betta": 2.0}"#).is_err());
}
