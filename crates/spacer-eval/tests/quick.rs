//! Runs the `--quick` evaluation into a temporary directory with whatever checkpoint exists and
//! checks its outputs; then checks that a run is byte-identical for a seed, and that a
//! selection of questions and methods runs only those.

use std::path::{Path, PathBuf};

use spacer_eval::{run_eval, EvalConfig, MethodId, Question, RANDOM_SETTING};

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The evaluation sets, and whether they are the shared ones: `SPACER_EVAL_DIR`, else `eval`
/// of the shared material when it is there (`SPACER_SHARED`, else `shared` beside the
/// workspace), else the committed fixture (two Dubai tiles).
fn eval_dir() -> (PathBuf, bool) {
    if let Some(dir) = std::env::var_os("SPACER_EVAL_DIR").filter(|v| !v.is_empty()) {
        return (PathBuf::from(dir), true);
    }
    let shared = std::env::var_os("SPACER_SHARED")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared"))
        .join("eval");
    if shared.is_dir() {
        (shared, true)
    } else {
        (workspace_root().join("data/fixtures/eval"), false)
    }
}

#[test]
fn quick_run_writes_tables_json_and_figures() {
    let out = tempfile::tempdir().expect("temp dir");
    let root = workspace_root();
    let (eval_dir, shared) = eval_dir();
    let mut cfg = EvalConfig::quick(&root, eval_dir, 0);
    cfg.out_dir = out.path().to_path_buf();
    let outcome = run_eval(&cfg).expect("quick evaluation");
    let r = &outcome.results;
    assert!(r.quick);
    let want_sets = if shared { 5 } else { 1 };
    assert_eq!(r.sets.len(), want_sets, "every set is evaluated");
    // Every set has Q1 numbers for the training-free methods, in [0, 1], for its fixed
    // orderings and for the random ones.
    for set in &r.sets {
        for m in [
            MethodId::Oracle,
            MethodId::NearestPatch,
            MethodId::NearestColour,
        ] {
            for random in [false, true] {
                let n =
                    r.q1.iter()
                        .filter(|q| q.set == set.name && q.method == m)
                        .filter(|q| (q.setting == RANDOM_SETTING) == random)
                        .count();
                assert!(
                    n > 0,
                    "{} has no Q1 row for {m:?} (random {random})",
                    set.name
                );
            }
        }
    }
    // The random rows name their draw, over classes the legend has.
    for q in r.q1.iter().filter(|q| q.setting == RANDOM_SETTING) {
        let draw = q.random.as_ref().expect("a random row names its ordering");
        assert!(draw.draw < r.random_orderings);
        assert_eq!(draw.strengths.len() + 1, draw.classes.len());
        assert!(draw
            .strengths
            .iter()
            .all(|s| spacer_eval::RANDOM_STRENGTHS.contains(s)));
    }
    assert!(r
        .q1
        .iter()
        .filter(|q| q.setting != RANDOM_SETTING)
        .all(|q| q.random.is_none()));
    assert!(r.q1.iter().all(|q| (0.0..=1.0).contains(&q.total)));
    // The oracle beats nearest patch on average.
    let mean = |m: MethodId| {
        let v: Vec<f64> =
            r.q1.iter()
                .filter(|q| q.method == m)
                .map(|q| q.total)
                .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean(MethodId::Oracle) < mean(MethodId::NearestPatch));
    // Q2 covers the non-Dubai environments (of the shared sets: the fixture holds only Dubai
    // tiles); at 128 px a Dubai tile may show a single clickable class and then has no
    // deployment. Nearest colour plans too.
    assert!(r.q2.iter().any(|q| q.method == MethodId::NearestColour));
    for e in ["E5", "E6", "E7"].iter().filter(|_| shared) {
        assert!(r.q2.iter().any(|q| q.env == *e), "no deployment in {e}");
    }
    assert!(r
        .q2
        .iter()
        .any(|q| ["E1", "E2", "E3", "E4"].contains(&q.env.as_str())));
    // SPACER is either evaluated or reported missing, never silently absent.
    let has_spacer = r.q1.iter().any(|q| q.method == MethodId::Spacer);
    let missing_spacer = r.missing.iter().any(|(m, _)| *m == MethodId::Spacer);
    assert!(has_spacer != missing_spacer);
    let md = std::fs::read_to_string(out.path().join("RESULTS.md")).expect("RESULTS.md");
    assert!(md.contains("## Q1") && md.contains("## Q2") && md.contains("## Runtimes"));
    assert!(md.contains("**"), "best values are bold");
    assert!(out.path().join("results.json").is_file());
    assert!(out.path().join("runtimes.json").is_file());
    for f in &r.figures {
        let img = image::open(out.path().join(f)).expect("figure decodes");
        assert!(img.width() > 64 && img.height() > 64);
    }
    assert!(r.figures.iter().any(|f| f.contains("strength_sweep")));
    assert!(r.figures.iter().any(|f| f.contains("qualitative")));
}

#[test]
fn a_run_is_deterministic_for_a_seed() {
    // One small set, small resolution, no checkpoint: twice, byte for byte.
    let root = workspace_root();
    let (eval_dir, shared) = eval_dir();
    let set = if shared {
        "aerial-potsdam"
    } else {
        "aerial-dubai"
    };
    let src = eval_dir.join(set);
    let data = tempfile::tempdir().expect("temp dir");
    let dst = data.path().join(set);
    for sub in ["images", "labels"] {
        std::fs::create_dir_all(dst.join(sub)).expect("mkdir");
        for e in std::fs::read_dir(src.join(sub)).expect("read set") {
            let e = e.expect("entry");
            std::fs::copy(e.path(), dst.join(sub).join(e.file_name())).expect("copy");
        }
    }
    for file in ["legend.tsv", "preferences.json"] {
        std::fs::copy(src.join(file), dst.join(file)).expect("copy legend and preferences");
    }
    let mut outputs = Vec::new();
    for _ in 0..2 {
        let out = tempfile::tempdir().expect("temp dir");
        let mut cfg = EvalConfig::quick(&root, data.path().to_path_buf(), 7);
        cfg.checkpoint = None;
        cfg.checkpoints_root = None;
        cfg.synth_data = data.path().join("no-synthetic-data");
        cfg.max_side = 64;
        cfg.out_dir = out.path().to_path_buf();
        let outcome = run_eval(&cfg).expect("evaluation");
        let json = std::fs::read(out.path().join("results.json")).expect("results.json");
        let figs: Vec<Vec<u8>> = outcome
            .results
            .figures
            .iter()
            .map(|f| std::fs::read(out.path().join(f)).expect("figure"))
            .collect();
        outputs.push((json, figs));
    }
    assert!(outputs[0] == outputs[1], "same seed, different outputs");
}

#[test]
fn a_selection_runs_only_its_questions_and_methods() {
    let root = workspace_root();
    let out = tempfile::tempdir().expect("temp dir");
    let mut cfg = EvalConfig::quick(&root, eval_dir().0, 3);
    cfg.questions = vec![Question::Q1];
    cfg.methods = Some(vec![MethodId::NearestPatch, MethodId::NearestColour]);
    cfg.random_orderings = 1;
    cfg.out_dir = out.path().to_path_buf();
    let outcome = run_eval(&cfg).expect("evaluation");
    let r = &outcome.results;
    assert!(r.q2.is_empty() && r.q3_context.is_empty() && r.q3_checkpoints.is_empty());
    assert!(r.figures.is_empty());
    assert!(r.seg_baseline.is_none(), "no segmentation method asked for");
    assert!(
        r.missing.is_empty(),
        "nothing asked for is missing: {:?}",
        r.missing
    );
    assert!(r
        .q1
        .iter()
        .all(|q| matches!(q.method, MethodId::NearestPatch | MethodId::NearestColour)));
    let per_image = |random: bool| {
        r.q1.iter()
            .filter(|q| q.method == MethodId::NearestPatch)
            .filter(|q| (q.setting == RANDOM_SETTING) == random)
            .count()
    };
    assert!(per_image(true) > 0 && per_image(true) <= per_image(false));
    assert!(!out.path().join("runtimes.json").exists());
    let md = std::fs::read_to_string(out.path().join("RESULTS.md")).expect("RESULTS.md");
    assert!(md.contains("| R |") && !md.contains("## Q2") && !md.contains("## Runtimes"));
    let lines = spacer_eval::q1_summary_lines(r);
    assert_eq!(lines.len(), r.sets.len());
    assert!(lines
        .iter()
        .all(|l| l.contains("nearest-patch") && l.contains("(x1.00)") && l.contains("random R")));
}

/// Model selection scores any method on the same cases: nearest patch beats a constant
/// costmap, the fixed and the random orderings are both scored, and the objective is their mean.
#[test]
fn selection_scores_methods_on_fixed_and_random_orderings() {
    let root = workspace_root();
    let vae = spacer_model::load_taef2(
        &spacer_nn::VaeWeights::resolve(None).expect("the repository's autoencoder weights"),
    )
    .expect("taef2 loads");
    let data = spacer_eval::SelectionData::load(
        &root.join("data/fixtures/eval"),
        &vae,
        &spacer_eval::SelectionConfig {
            max_side: 128,
            ..spacer_eval::SelectionConfig::default()
        },
    )
    .expect("selection cases");
    assert!(data.cases() > 0);
    let bt = spacer_prefs::BradleyTerry::default();
    let nearest = data
        .score(&|image, latents, context| {
            spacer_model::nearest_patch_costmap_from_latents(
                &vae,
                latents,
                image.dimensions(),
                context,
                &bt,
            )
            .map(|c| c.into_costs())
        })
        .expect("nearest patch");
    let constant = data
        .score(&|image, _, _| Ok(vec![0.5; (image.width() * image.height()) as usize]))
        .expect("constant");
    for s in nearest.sets.iter().chain(&constant.sets) {
        assert!(s.fixed_mae.is_finite() && s.random_mae.is_finite(), "{s:?}");
    }
    assert!(
        nearest.objective() < constant.objective(),
        "nearest patch {:.4} against a constant costmap {:.4}",
        nearest.objective(),
        constant.objective()
    );
    let s = &nearest.sets[0];
    assert!((nearest.objective() - (s.fixed_mae + s.random_mae) / 2.0).abs() < 1e-12);
    assert!(nearest.table(Some(&constant)).contains("x)"));
}
