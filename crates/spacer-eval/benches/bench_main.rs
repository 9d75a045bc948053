//! Benchmarks of the evaluation's per-image work that does not need a model: finding click sites,
//! the oracle costmap, and normalisation plus MAE, on a 256x256 label map.

use criterion::{criterion_group, criterion_main, Criterion};
use image::GrayImage;
use spacer_eval::{gt_costmap, mae_by_class, oracle_costmap, ClickConfig, ClickSites};
use spacer_model::normalize_min_max;

/// A 256x256 label map of five blob-shaped classes.
fn labels() -> GrayImage {
    GrayImage::from_fn(256, 256, |x, y| {
        let v = ((x as f32 / 37.0).sin() + (y as f32 / 23.0).cos() + 2.0) * 1.25;
        image::Luma([(v as u8).min(4)])
    })
}

fn bench(c: &mut Criterion) {
    let labels = labels();
    let mut lut = [f32::NAN; 256];
    for (i, v) in lut.iter_mut().take(5).enumerate() {
        *v = i as f32 / 4.0;
    }
    let gt = gt_costmap(&labels, &lut);
    let classes = [0u8, 1, 2, 3, 4];
    let sites = ClickSites::find(&labels, &classes, &ClickConfig::default());
    assert_eq!(sites.classes().len(), 5, "every class is clickable");
    c.bench_function("click_sites_256", |b| {
        b.iter(|| ClickSites::find(&labels, &classes, &ClickConfig::default()))
    });
    c.bench_function("oracle_costmap_256", |b| {
        b.iter(|| oracle_costmap(&labels, &lut, 8))
    });
    let pred: Vec<f32> = gt
        .iter()
        .enumerate()
        .map(|(i, g)| g * 3.0 + (i % 7) as f32)
        .collect();
    let m = mae_by_class(&normalize_min_max(&gt, &gt), &gt, &labels);
    assert!(m.total < 1e-9, "a perfect prediction has zero error");
    c.bench_function("normalise_mae_256", |b| {
        b.iter(|| mae_by_class(&normalize_min_max(&pred, &gt), &gt, &labels))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
