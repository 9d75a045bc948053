//! Benchmarks of spacer-synth: scene generation (masks, texture crops, image, costmap and
//! context; no PNG encoding or disk) in scenes per second at 128 and 256 pixels.
//!
//! Uses the photo bank of `$SPACER_TEXTURES/train` (or `../shared/textures/train`) when present,
//! else the procedural bank. Each iteration makes a batch of scenes in parallel with rayon, as
//! `cargo xtask synth` does; criterion's throughput line reads in scenes (elements) per second.

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rayon::prelude::*;
use spacer_synth::{generate_scene, procedural_bank, SynthConfig, TextureBank};

const BATCH: u64 = 64;

fn bank_for(cfg: &SynthConfig) -> TextureBank {
    let dir = std::env::var_os("SPACER_TEXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/textures")
        })
        .join("train");
    match TextureBank::from_dir(&dir, cfg.texture_side()) {
        Ok(bank) => bank,
        Err(_) => procedural_bank(cfg.texture_side(), 0).expect("procedural bank"),
    }
}

fn scenes(c: &mut Criterion) {
    let mut group = c.benchmark_group("synth_scenes");
    group.sample_size(20);
    for size in [128u32, 256] {
        let cfg = SynthConfig {
            size_px: size,
            ..SynthConfig::default()
        };
        let bank = bank_for(&cfg);
        // A benchmark must not go fast by being wrong: every scene is checked once up front.
        for i in 0..8 {
            let scene = generate_scene(&bank, &cfg, 1, i).expect("scene");
            assert_eq!(scene.costmap.len(), (size * size) as usize);
            assert!(!scene.context.is_empty());
        }
        group.throughput(Throughput::Elements(BATCH));
        let mut start = 0u64;
        group.bench_with_input(BenchmarkId::new("generate", size), &size, |b, _| {
            b.iter(|| {
                start += BATCH;
                let n: usize = (start..start + BATCH)
                    .into_par_iter()
                    .map(|i| {
                        generate_scene(&bank, &cfg, 1, i)
                            .expect("scene")
                            .context
                            .len()
                    })
                    .sum();
                criterion::black_box(n)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, scenes);
criterion_main!(benches);
