//! The network: parameter count, shapes, variable-length contexts through the padding mask, gradients reaching the strength embeddings.

use candle_core::{DType, Device, Tensor};
use spacer_model::{ContextBatch, HeadKind, ModelConfig, ParamStore, SpacerNet};

/// A tensor of independent normal draws, from a seeded stream (Box-Muller), so that every test
/// sees the same inputs on every run.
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

fn pair(dev: &Device, seed: f64) -> (Tensor, Tensor, f32) {
    let p = (Tensor::ones((4, 4, 32), DType::F32, dev).expect("ones") * seed).expect("scale");
    let o = (Tensor::ones((4, 4, 32), DType::F32, dev).expect("ones") * -seed).expect("scale");
    (p, o, 0.5)
}

#[test]
fn default_network_size_and_shapes() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::default();
    let store = ParamStore::new(0);
    let net = SpacerNet::new(store.var_builder(&dev), &cfg).expect("network");
    let n = store.n_params();
    println!("default SPACER network: {n} parameters");
    assert!((2_000_000..30_000_000).contains(&n), "{n} parameters");
    let x = randn(0f32, 1.0, &[2, 16, 16, 32], 101, &dev);
    let ctx = ContextBatch::from_pairs(
        &[
            vec![pair(&dev, 0.1)],
            vec![pair(&dev, 0.2), pair(&dev, 0.3)],
        ],
        &dev,
    )
    .expect("context");
    let out = net.output_latents(&x, &ctx).expect("forward");
    assert_eq!(out.dims(), &[2, 16, 16, 32]);
    assert_eq!(cfg.head, HeadKind::Decoder);
}

#[test]
fn padding_a_context_does_not_change_its_output() {
    let dev = Device::Cpu;
    let cfg = crate::fixtures::tiny_model(HeadKind::Light);
    let store = ParamStore::new(4);
    let net = SpacerNet::new(store.var_builder(&dev), &cfg).expect("network");
    let x = randn(0f32, 1.0, &[1, 4, 4, 32], 102, &dev);
    let pairs = |s: f64| {
        let p = randn(s as f32, 1.0, &[2, 2, 32], 103, &dev);
        let o = randn(-s as f32, 1.0, &[2, 2, 32], 104, &dev);
        (p, o, 0.7f32)
    };
    let short = vec![pairs(0.1)];
    let long = vec![pairs(0.2), pairs(0.3), pairs(0.4)];
    let alone = ContextBatch::from_pairs(std::slice::from_ref(&short), &dev).expect("alone");
    let padded = ContextBatch::from_pairs(&[short, long], &dev).expect("padded");
    let a = net
        .output_latents(&x, &alone)
        .expect("alone")
        .flatten_all()
        .expect("f")
        .to_vec1::<f32>()
        .expect("v");
    let x2 = Tensor::cat(&[&x, &x], 0).expect("cat");
    let b = net
        .output_latents(&x2, &padded)
        .expect("padded")
        .get(0)
        .expect("row")
        .flatten_all()
        .expect("f")
        .to_vec1::<f32>()
        .expect("v");
    let worst = a
        .iter()
        .zip(&b)
        .map(|(p, q)| (p - q).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "padding changed the output by {worst}");
}

#[test]
fn the_loss_reaches_the_strength_embeddings() {
    let dev = Device::Cpu;
    let cfg = crate::fixtures::tiny_model(HeadKind::Light);
    let store = ParamStore::new(2);
    let net = SpacerNet::new(store.var_builder(&dev), &cfg).expect("network");
    let x = randn(0f32, 1.0, &[1, 4, 4, 32], 105, &dev);
    let p = randn(0f32, 1.0, &[2, 2, 32], 106, &dev);
    let o = randn(0f32, 1.0, &[2, 2, 32], 107, &dev);
    let ctx = ContextBatch::from_pairs(&[vec![(p, o, 0.8)]], &dev).expect("ctx");
    let out = net.output_latents(&x, &ctx).expect("forward");
    let c = net.costmap_from_latents(&out, None).expect("light head");
    assert_eq!(c.dims(), &[1, 32, 32]);
    let grads = c.sum_all().expect("sum").backward().expect("backward");
    for name in ["context.v_strong", "context.v_weak"] {
        let var = store
            .named()
            .into_iter()
            .find(|(n, _)| n == name)
            .expect(name)
            .1;
        let g = grads.get(var.as_tensor()).expect("gradient");
        let norm = g
            .sqr()
            .expect("sq")
            .sum_all()
            .expect("sum")
            .to_scalar::<f32>()
            .expect("scalar");
        assert!(norm > 0.0, "{name} got no gradient");
    }
}
