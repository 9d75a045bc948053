//! Criterion benches of the fast NHWC kernels and the frozen taef2 decoder (each checked against stock candle before it is timed).

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, Criterion};
use spacer_nn::{
    with_ops_backend, Conv2d, Conv2dConfig, Grad, OpsBackend, TaesdVariant, TinyAutoencoder,
    VaeSearch,
};

fn wave(shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    Tensor::arange(0u32, n as u32, &Device::Cpu)
        .and_then(|t| t.to_dtype(DType::F32))
        .and_then(|t| (t * 0.61803).and_then(|t| t.sin()))
        .and_then(|t| t.reshape(shape))
        .expect("input tensor")
}

/// Fails the bench if fast and stock disagree, so a kernel cannot get fast by being wrong.
fn check_same(what: &str, f: impl Fn() -> Tensor) {
    let a = with_ops_backend(OpsBackend::Fast, &f);
    let b = with_ops_backend(OpsBackend::Stock, &f);
    let diff = (a - &b)
        .and_then(|d| d.abs())
        .and_then(|d| d.max_all())
        .and_then(|d| d.to_scalar::<f32>())
        .expect("diff");
    let scale = b
        .abs()
        .and_then(|d| d.max_all())
        .and_then(|d| d.to_scalar::<f32>())
        .expect("max");
    assert!(
        diff <= 1e-4 * scale.max(1e-6),
        "{what}: fast and stock differ by {diff}"
    );
}

fn conv(c: &mut Criterion) {
    spacer_nn::init_threads(None).ok();
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let conv = Conv2d::new(vb, 64, 64, Conv2dConfig::same(3), Grad::Trainable).expect("conv");
    let x = wave(&[2, 64, 64, 64]);
    check_same("conv3x3", || conv.forward(&x).expect("forward"));
    let mut g = c.benchmark_group("conv3x3_64_b2_64x64");
    g.sample_size(10);
    for backend in [OpsBackend::Fast, OpsBackend::Stock] {
        g.bench_function(format!("{backend:?}/forward"), |b| {
            with_ops_backend(backend, || b.iter(|| conv.forward(&x).expect("forward")))
        });
        g.bench_function(format!("{backend:?}/forward_backward"), |b| {
            with_ops_backend(backend, || {
                b.iter(|| {
                    let xv = Var::from_tensor(&x).expect("var");
                    conv.forward(xv.as_tensor())
                        .and_then(|y| y.sum_all())
                        .and_then(|l| l.backward())
                        .expect("backward")
                })
            })
        });
    }
    g.finish();
}

fn decoder(c: &mut Criterion) {
    // SPACER_VAE_DIR, the repository's copy or the cache; never a download.
    let mut search = VaeSearch::from_env(None);
    search.download = false;
    let weights = match search.resolve(TaesdVariant::Taef2) {
        Ok(w) => w,
        Err(e) => {
            eprintln!("decoder bench skipped: {e}");
            return;
        }
    };
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load");
    let z = wave(&[1, 8, 8, 32]);
    check_same("decoder", || vae.decode(&z).expect("decode"));
    let mut g = c.benchmark_group("taef2_decoder_b1_64x64");
    g.sample_size(10);
    for backend in [OpsBackend::Fast, OpsBackend::Stock] {
        g.bench_function(format!("{backend:?}/forward_backward"), |b| {
            with_ops_backend(backend, || {
                b.iter(|| {
                    let zv = Var::from_tensor(&z).expect("var");
                    vae.decode(zv.as_tensor())
                        .and_then(|y| y.sum_all())
                        .and_then(|l| l.backward())
                        .expect("backward")
                })
            })
        });
    }
    g.finish();
}

criterion_group!(benches, conv, decoder);
criterion_main!(benches);
