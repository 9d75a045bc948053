//! Training the context-anchored metric: the loss falls, a resumed run is bit-identical, and a run
//! can start from a checkpoint's metric.

use spacer_model::AnchorNet;
use spacer_synth::procedural_bank;
use spacer_train::AnchorTrainConfig;

use crate::fixtures::vae;

fn tiny_config(steps: u64) -> AnchorTrainConfig {
    let mut cfg = AnchorTrainConfig {
        scenes: 6,
        pixels_per_scene: 256,
        steps,
        batch_scenes: 2,
        val_every: 5,
        lr: 0.05,
        ..AnchorTrainConfig::default()
    };
    cfg.synth.size_px = 64;
    cfg.synth.patch_size_px = 16;
    cfg.synth.k_max = 3;
    cfg
}

/// The metric's squared norm: a stand-in validation determined by the weights alone.
fn metric_norm(net: &AnchorNet) -> spacer_train::Result<f64> {
    Ok(f64::from(
        net.metric().sqr()?.sum_all()?.to_scalar::<f32>()?,
    ))
}

#[test]
fn anchored_training_lowers_the_loss_and_resumes_bit_identical() {
    let vae = vae();
    let bank = procedural_bank(128, 3).expect("procedural bank");
    let cfg = tiny_config(20);
    let samples =
        spacer_train::build_anchor_samples(&vae, &bank, &cfg, |_| {}).expect("training scenes");
    assert!(samples.len() >= 3, "{} usable scenes", samples.len());
    // A stand-in validation: the metric's squared norm, so that the kept checkpoint is
    // determined by the weights alone; one further figure rides along into the log.
    let mut validate = |net: &AnchorNet| -> spacer_train::Result<spacer_train::Validation> {
        let norm = metric_norm(net)?;
        let mut v = spacer_train::Validation::from(norm);
        v.metrics.insert("norm".into(), norm);
        Ok(v)
    };
    let whole = tempfile::tempdir().expect("tmp");
    let report =
        spacer_train::train_anchor(&samples, &cfg, whole.path(), &mut validate).expect("training");
    let first = report
        .log
        .iter()
        .find(|r| r.loss.is_finite())
        .expect("a logged loss");
    let last = report.log.last().expect("log");
    assert!(
        last.loss < first.loss,
        "loss {:.4} at step {} -> {:.4} at step {}",
        first.loss,
        first.step,
        last.loss,
        last.step
    );

    let split = tempfile::tempdir().expect("tmp");
    spacer_train::train_anchor(&samples, &tiny_config(10), split.path(), &mut validate)
        .expect("first half");
    spacer_train::train_anchor(&samples, &cfg, split.path(), &mut validate).expect("resumed");
    let a = AnchorNet::load(&whole.path().join(spacer_train::ANCHOR_LAST_DIR)).expect("whole");
    let b = AnchorNet::load(&split.path().join(spacer_train::ANCHOR_LAST_DIR)).expect("split");
    assert_eq!(
        a.metric().to_vec2::<f32>().expect("a"),
        b.metric().to_vec2::<f32>().expect("b"),
        "a resumed run ends where an uninterrupted one does"
    );
}

#[test]
fn a_run_from_a_checkpoint_starts_at_its_metric_and_refuses_other_features() {
    let vae = vae();
    let bank = procedural_bank(128, 3).expect("procedural bank");
    let first = tiny_config(5);
    let samples =
        spacer_train::build_anchor_samples(&vae, &bank, &first, |_| {}).expect("training scenes");
    let norm = metric_norm;
    let mut validate = |net: &AnchorNet| norm(net).map(spacer_train::Validation::from);
    let trained = tempfile::tempdir().expect("tmp");
    spacer_train::train_anchor(&samples, &first, trained.path(), &mut validate)
        .expect("a first run");
    let start_dir = trained.path().join(spacer_train::ANCHOR_LAST_DIR);
    let start = AnchorNet::load(&start_dir).expect("its last metric");
    let diagonal = AnchorNet::init(first.anchor.clone()).expect("init");
    assert_ne!(norm(&start).expect("norm"), norm(&diagonal).expect("norm"));

    let mut cfg = tiny_config(2);
    // A run of `cfg` validates `start`'s metric at step 0.
    let mut starts_at_start = |cfg: &spacer_train::AnchorTrainConfig, what: &str| {
        let run = tempfile::tempdir().expect("tmp");
        let report =
            spacer_train::train_anchor(&samples, cfg, run.path(), &mut validate).expect(what);
        let at_zero = report.log.iter().find(|r| r.step == 0).expect("step 0");
        assert_eq!(at_zero.val, Some(norm(&start).expect("norm")), "{what}");
    };
    cfg.init_from = Some(start_dir.clone());
    starts_at_start(&cfg, "a run from it");

    // A checkpoint whose extra scales follow the image's size (as the shipped one's do)
    // starts a run whose scales do not: only the metric is taken.
    let mut sized = start.config().clone();
    sized.features.extra_scales_by_side = Some(spacer_model::ExtraScalesBySide {
        reference_px: 256,
        up_to_px: 1024,
    });
    let sized_dir = tempfile::tempdir().expect("tmp");
    AnchorNet::from_parts(sized, start.metric().clone())
        .expect("parts")
        .save(sized_dir.path())
        .expect("save");
    cfg.init_from = Some(sized_dir.path().to_path_buf());
    starts_at_start(&cfg, "a run from a checkpoint with size-following scales");

    cfg.anchor.features.spread_radius_px += 1;
    let other = tempfile::tempdir().expect("tmp");
    let err = spacer_train::train_anchor(&samples, &cfg, other.path(), &mut validate)
        .expect_err("other features");
    assert!(err.to_string().contains("init_from"), "{err}");
}
