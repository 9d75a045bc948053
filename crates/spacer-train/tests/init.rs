//! The network's initialisation for training.

use candle_core::{Device, Tensor};
use spacer_model::{ContextBatch, HeadKind};

fn randn(mean: f32, std: f32, shape: &[usize], seed: u64, dev: &Device) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n)
        .map(|_| {
            let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
            let u2: f32 = rng.gen_range(0.0..1.0);
            mean + std * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        })
        .collect();
    Tensor::from_vec(values, shape, dev).expect("randn")
}

/// Mean and standard deviation of a costmap from a freshly initialised decoder-head network.
fn initial_costmap_stats(out_init_scale: f64, vae: &spacer_nn::TinyAutoencoder) -> (f32, f32) {
    let dev = Device::Cpu;
    let mut cfg = crate::fixtures::tiny_train(HeadKind::Decoder, 1);
    cfg.out_init_scale = out_init_scale;
    let (_, net) = spacer_train::init_network(&cfg, Some(vae), &dev).expect("network");
    let x = randn(0f32, 1.0, &[1, 4, 4, 32], 108, &dev);
    let pair = (
        randn(0f32, 1.0, &[2, 2, 32], 109, &dev),
        randn(0f32, 1.0, &[2, 2, 32], 110, &dev),
        0.6f32,
    );
    let ctx = ContextBatch::from_pairs(&[vec![pair]], &dev).expect("context");
    let lat = net.output_latents(&x, &ctx).expect("forward");
    let c: Vec<f32> = net
        .costmap_from_latents(&lat, Some(vae))
        .expect("decode")
        .flatten_all()
        .expect("flat")
        .to_vec1()
        .expect("values");
    let mean = c.iter().sum::<f32>() / c.len() as f32;
    let var = c.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / c.len() as f32;
    (mean, var.sqrt())
}

#[test]
fn the_decoder_head_starts_at_a_uniform_grey_costmap() {
    let vae = crate::fixtures::vae();
    let (mean, std) = initial_costmap_stats(0.1, &vae);
    assert!((mean - 0.5).abs() < 0.08, "initial costmap mean {mean}");
    // The plain random start (scale 1, the grey bias alone) is visibly less uniform.
    let (_, std_plain) = initial_costmap_stats(1.0, &vae);
    assert!(
        std < 0.6 * std_plain,
        "grey start spread {std}, plain start spread {std_plain}"
    );
}
