//! Benchmarks of the operator tool: exports and overlay rendering of a 512 x 512 costmap.

use criterion::{criterion_group, criterion_main, Criterion};
use spacer_cli::{nav2_costs, png16_bytes, render_overlay, ExportConfig, OverlayConfig};
use spacer_model::Costmap;

fn raster_512() -> Costmap {
    let (w, h) = (512u32, 512u32);
    let costs = (0..w * h)
        .map(|i| ((i % w) as f32 / w as f32 + (i / w) as f32 / h as f32) / 2.0)
        .collect();
    Costmap::new(w, h, costs).expect("raster")
}

fn bench_exports(c: &mut Criterion) {
    let raster = raster_512();
    let cfg = ExportConfig {
        lethal_cost: Some(0.98),
        inscribed_radius_m: 0.3,
        ..ExportConfig::default()
    };
    c.bench_function("nav2_costs_512", |b| b.iter(|| nav2_costs(&raster, &cfg)));
    c.bench_function("png16_512", |b| b.iter(|| png16_bytes(&raster)));
}

fn bench_overlay(c: &mut Criterion) {
    let raster = raster_512();
    let image = image::RgbImage::from_pixel(512, 512, image::Rgb([90, 120, 60]));
    let path: Vec<(f32, f32)> = (0..200)
        .map(|i| (i as f32 * 2.5, 256.0 + (i as f32 / 9.0).sin() * 80.0))
        .collect();
    let cfg = OverlayConfig::default();
    c.bench_function("overlay_512", |b| {
        b.iter(|| {
            render_overlay(
                &image,
                &raster,
                Some(&path),
                Some(((0.0, 256.0), (500.0, 256.0))),
                &cfg,
            )
        })
    });
}

criterion_group!(benches, bench_exports, bench_overlay);
criterion_main!(benches);
