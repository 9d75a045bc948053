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

#[test]
fn the_latent_cache_keeps_each_patch_with_its_scene_and_terrain() {
    // What the model learns from is only as good as this bookkeeping: every cached patch
    // latent must be the encoding of that scene's patch, and every pair's label ids must name
    // the terrains under its patches.
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 4, 32, 5);
    let vae = vae();
    let dev = candle_core::Device::Cpu;
    let ds = spacer_synth::Dataset::open(&data).expect("dataset");
    let set = spacer_model::load_or_build(&ds, None, 16, &vae, &tmp.path().join("cache"), &dev)
        .expect("latents");
    assert_eq!(set.scenes.len(), 4);
    let max_diff = |a: &candle_core::Tensor, b: &candle_core::Tensor| -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_scalar::<f32>())
            .expect("difference")
    };
    let mut rect_patches = 0;
    for (i, rec) in set.scenes.iter().enumerate() {
        let s = ds.get(i).expect("sample");
        let img = spacer_model::encode_images(&vae, std::slice::from_ref(&s.image), 1, &dev)
            .expect("encode image");
        let cached = set.image_latents.get(i).expect("image latent");
        assert!(max_diff(&img.squeeze(0).expect("squeeze"), &cached) < 1e-5);
        assert_eq!(rec.pairs.len(), s.context.pairs.len(), "scene {i}");
        for (j, (cp, p)) in rec.pairs.iter().zip(&s.context.pairs).enumerate() {
            assert_eq!(Some(cp.target.preferred_label), p.preferred_terrain);
            assert_eq!(Some(cp.target.other_label), p.other_terrain);
            assert_eq!(cp.target.strength, p.strength);
            for (patch, idx, terrain) in [
                (&p.preferred, cp.preferred_patch, p.preferred_terrain),
                (&p.other, cp.other_patch, p.other_terrain),
            ] {
                let crop = spacer_model::patch_image(patch, &s.image, 16).expect("patch");
                let want = spacer_model::encode_images(&vae, &[crop], 1, &dev).expect("encode");
                let got = set.patch_latents.get(idx).expect("patch latent");
                assert!(
                    max_diff(&want.squeeze(0).expect("squeeze"), &got) < 1e-5,
                    "scene {i} pair {j}: cached patch latent {idx} is not this patch"
                );
                if let spacer_prefs::Patch::Rect {
                    x,
                    y,
                    width,
                    height,
                } = patch
                {
                    rect_patches += 1;
                    let (w, _) = s.size;
                    let mut inside = 0usize;
                    let mut total = 0usize;
                    for yy in *y..y + height {
                        for xx in *x..x + width {
                            total += 1;
                            let l = s.labels[(yy * w + xx) as usize];
                            inside += usize::from(Some(u32::from(l)) == terrain);
                        }
                    }
                    assert!(
                        inside * 2 > total,
                        "scene {i} pair {j}: only {inside} of {total} patch pixels carry terrain {terrain:?}"
                    );
                }
            }
        }
    }
    assert!(rect_patches > 0, "no in-image patch was checked");
}

#[test]
fn a_warm_start_begins_from_the_checkpoint_weights_and_lambda() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 32, 5);
    let vae = vae();
    let a =
        spacer_model::train_on_datasets(&job(&data, &tmp.path().join("a"), 3, None, false), &vae)
            .expect("source run");
    let source = a.final_checkpoint.expect("source final checkpoint");

    // A warm start with a vanishing learning rate ends where it began: the source weights.
    let mut warm = job(&data, &tmp.path().join("b"), 1, None, false);
    warm.config.seed = 12;
    warm.config.lr = 1e-12;
    warm.config.init_from = Some(source.clone());
    let b = spacer_model::train_on_datasets(&warm, &vae).expect("warm start");
    assert_eq!(b.lambda, a.lambda, "lambda is inherited");
    let read = |dir: &std::path::Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &candle_core::Device::Cpu)
            .expect("weights")
    };
    let (wa, wb) = (
        read(&source),
        read(&b.final_checkpoint.expect("warm final")),
    );
    assert_eq!(wa.len(), wb.len());
    for (name, ta) in &wa {
        let as_f32 = |t: &candle_core::Tensor| {
            t.to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("f32 values")
        };
        let diff = as_f32(ta)
            .iter()
            .zip(as_f32(&wb[name]))
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert_eq!(diff, 0.0, "{name} moved");
    }

    // A different architecture is refused with a message that says so.
    let mut other = job(&data, &tmp.path().join("c"), 1, None, false);
    other.config.model.heads = 1;
    other.config.init_from = Some(source);
    let err = spacer_model::train_on_datasets(&other, &vae).expect_err("mismatched config");
    assert!(err.to_string().contains("model config differs"), "{err}");
}
