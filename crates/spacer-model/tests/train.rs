//! Training: exact resume after an interruption, checkpoints and logs, loss decrease on a tiny set.

use spacer_model::{HeadKind, TrainJob};

use crate::fixtures::{tiny_dataset, tiny_train, vae};

fn job(
    data: &std::path::Path,
    out: &std::path::Path,
    steps: u64,
    stop_at: Option<u64>,
    resume: bool,
) -> TrainJob {
    TrainJob {
        data: data.to_path_buf(),
        val: Some(data.to_path_buf()),
        config: tiny_train(HeadKind::Decoder, steps),
        out: out.to_path_buf(),
        cache: Some(out.join("../cache")),
        resume,
        stop_at,
        progress: false,
    }
}

#[test]
fn resume_gives_the_same_losses_as_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 32, 5);
    let vae = vae();

    let straight =
        spacer_model::train_on_datasets(&job(&data, &tmp.path().join("a"), 4, None, false), &vae)
            .expect("uninterrupted run");
    let first = spacer_model::train_on_datasets(
        &job(&data, &tmp.path().join("b"), 4, Some(2), false),
        &vae,
    )
    .expect("first half");
    assert_eq!(first.steps, 2);
    assert!(first.final_checkpoint.is_none());
    let resumed =
        spacer_model::train_on_datasets(&job(&data, &tmp.path().join("b"), 4, None, true), &vae)
            .expect("resumed run");
    assert_eq!(resumed.steps, 4);

    let losses = |r: &spacer_model::TrainReport| -> Vec<(String, u64, f64)> {
        r.log
            .iter()
            .map(|l| (l.kind.clone(), l.step, l.loss))
            .collect()
    };
    assert_eq!(losses(&straight), losses(&resumed));
    assert_eq!(straight.lambda, resumed.lambda);
    // The log on disk holds the whole run once.
    let text = std::fs::read_to_string(tmp.path().join("b/log.jsonl")).expect("log");
    let train_lines = text.lines().filter(|l| l.contains("\"train\"")).count();
    assert_eq!(train_lines, 4);
    for f in [
        "model.safetensors",
        "config.json",
        "optimizer.safetensors",
        "state.json",
    ] {
        assert!(tmp.path().join("b/final").join(f).is_file(), "final/{f}");
    }
    assert!(tmp.path().join("b/loss_curve.png").is_file());
}

#[test]
fn a_tiny_light_model_learns() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 8, 32, 9);
    let vae = vae();
    let mut cfg = tiny_train(HeadKind::Light, 40);
    cfg.lr = 3e-3;
    cfg.val_every = 0;
    cfg.checkpoint_every = 0;
    cfg.decode_crop = None;
    let job = TrainJob {
        data: data.clone(),
        val: None,
        config: cfg,
        out: tmp.path().join("run"),
        cache: None,
        resume: false,
        stop_at: None,
        progress: false,
    };
    let report = spacer_model::train_on_datasets(&job, &vae).expect("training");
    let train: Vec<f64> = report
        .log
        .iter()
        .filter(|l| l.kind == "train")
        .map(|l| l.loss)
        .collect();
    let head: f64 = train[..5].iter().sum::<f64>() / 5.0;
    let tail: f64 = train[train.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(
        tail < 0.7 * head,
        "loss did not fall: first {head:.4}, last {tail:.4}"
    );
}
