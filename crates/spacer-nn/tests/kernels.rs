//! The fast NHWC kernels against stock candle: values and gradients of every op, and of the whole taef2 decoder.

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spacer_nn::{
    bf16_supported, relu, silu, upsample_nearest2x, with_frozen_precision, with_ops_backend,
    Conv2d, Conv2dConfig, FrozenPrecision, Grad, GroupNorm, OpsBackend, TaesdVariant,
    TinyAutoencoder, VaeWeights,
};

const FAST: OpsBackend = OpsBackend::Fast;
const STOCK: OpsBackend = OpsBackend::Stock;

fn random(rng: &mut ChaCha8Rng, shape: &[usize], scale: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-scale..scale)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("to_vec")
}

/// max |a - b| / max |b| (both flattened; shapes must agree).
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let (a, b) = (values(a), values(b));
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    diff / scale
}

fn assert_close(what: &str, fast: &Tensor, stock: &Tensor, tol: f32) {
    let e = rel_err(fast, stock);
    assert!(
        e <= tol,
        "{what}: fast vs stock relative error {e:e} > {tol:e}"
    );
}

/// Runs `f` on a fresh variable holding `x` under `backend`; returns the output and the
/// gradients of `sum(out * r)` w.r.t. the input and the listed variables.
fn fwd_bwd(
    backend: OpsBackend,
    x: &Tensor,
    r_seed: u64,
    vars: &[Var],
    f: &dyn Fn(&Tensor) -> Tensor,
) -> (Tensor, Tensor, Vec<Tensor>) {
    with_ops_backend(backend, || {
        let xv = Var::from_tensor(x).expect("var");
        let y = f(xv.as_tensor());
        let r = random(&mut ChaCha8Rng::seed_from_u64(r_seed), y.dims(), 1.0);
        let loss = (&y * &r).and_then(|t| t.sum_all()).expect("loss");
        let grads = loss.backward().expect("backward");
        let gx = grads.get(xv.as_tensor()).expect("input gradient").clone();
        let gv = vars
            .iter()
            .map(|v| grads.get(v.as_tensor()).expect("weight gradient").clone())
            .collect();
        (y, gx, gv)
    })
}

/// (batch, height, width, in_c, out_c, kernel, stride, padding, bias)
type ConvCase = (usize, usize, usize, usize, usize, usize, usize, usize, bool);

const CONV_CASES: &[ConvCase] = &[
    (2, 8, 8, 16, 24, 3, 1, 1, true),
    (1, 7, 9, 5, 6, 3, 1, 1, false),
    (2, 9, 7, 8, 12, 3, 2, 1, false),
    (1, 8, 10, 6, 4, 3, 2, 1, true),
    (3, 5, 6, 7, 9, 1, 1, 0, false),
    (1, 6, 5, 4, 3, 1, 1, 0, true),
    (2, 7, 7, 3, 5, 1, 2, 0, true),
    (1, 6, 7, 4, 8, 3, 1, 0, true),
    // More than one 256-pixel tile, with a partial last tile.
    (1, 19, 23, 8, 16, 3, 1, 1, true),
];

#[test]
fn trainable_conv_matches_stock_values_and_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (i, &(n, h, w, ci, co, k, stride, padding, bias)) in CONV_CASES.iter().enumerate() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cfg = Conv2dConfig {
            kernel: k,
            stride,
            padding,
            bias,
        };
        let conv = Conv2d::new(vb, ci, co, cfg, Grad::Trainable).expect("conv");
        let mut vars = varmap.all_vars();
        vars.sort_by_key(|v| v.elem_count());
        let x = random(&mut rng, &[n, h, w, ci], 1.0);
        let f = |x: &Tensor| conv.forward(x).expect("forward");
        let (yf, gxf, gvf) = fwd_bwd(FAST, &x, i as u64, &vars, &f);
        let (ys, gxs, gvs) = fwd_bwd(STOCK, &x, i as u64, &vars, &f);
        let case = format!("case {i} {:?}", CONV_CASES[i]);
        assert_close(&format!("{case} output"), &yf, &ys, 1e-5);
        assert_close(&format!("{case} input grad"), &gxf, &gxs, 1e-5);
        assert_eq!(gvf.len(), if bias { 2 } else { 1 });
        for (j, (a, b)) in gvf.iter().zip(&gvs).enumerate() {
            assert_close(&format!("{case} param grad {j}"), a, b, 1e-5);
        }
    }
}

#[test]
fn frozen_conv_matches_stock_and_gives_only_the_input_gradient() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (i, &(n, h, w, ci, co, k, stride, padding, bias)) in CONV_CASES.iter().enumerate() {
        let mut ts = HashMap::new();
        ts.insert("weight".to_string(), random(&mut rng, &[co, ci, k, k], 0.3));
        if bias {
            ts.insert("bias".to_string(), random(&mut rng, &[co], 0.3));
        }
        let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
        let cfg = Conv2dConfig {
            kernel: k,
            stride,
            padding,
            bias,
        };
        let conv = Conv2d::new(vb, ci, co, cfg, Grad::Frozen).expect("conv");
        let x = random(&mut rng, &[n, h, w, ci], 1.0);
        let f = |x: &Tensor| conv.forward(x).expect("forward");
        let (yf, gxf, _) = fwd_bwd(FAST, &x, 100 + i as u64, &[], &f);
        let (ys, gxs, _) = fwd_bwd(STOCK, &x, 100 + i as u64, &[], &f);
        assert_close(&format!("frozen case {i} output"), &yf, &ys, 1e-5);
        assert_close(&format!("frozen case {i} input grad"), &gxf, &gxs, 1e-5);
        // The weights are constants: the backward pass must not track them.
        let grads = with_ops_backend(FAST, || {
            let xv = Var::from_tensor(&x).expect("var");
            conv.forward(xv.as_tensor())
                .and_then(|y| y.sum_all())
                .and_then(|l| l.backward())
        })
        .expect("backward");
        assert!(grads.get(conv.weight()).is_none());
    }
}

#[test]
fn group_norm_matches_stock_values_and_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // (batch, height, width, channels, groups)
    for &(n, h, w, c, groups) in &[
        (2, 4, 4, 16, 4),
        (1, 5, 3, 12, 3),
        (3, 2, 7, 8, 8),
        (1, 6, 6, 32, 1),
    ] {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let gn = GroupNorm::new(vb, groups, c, 1e-5).expect("group norm");
        let vars = varmap.all_vars();
        for v in &vars {
            v.set(&random(&mut rng, &[c], 1.0)).expect("set");
        }
        let x = (random(&mut rng, &[n, h, w, c], 2.0) + 0.5).expect("shift");
        let f = |x: &Tensor| gn.forward(x).expect("forward");
        let (yf, gxf, gvf) = fwd_bwd(FAST, &x, 7, &vars, &f);
        let (ys, gxs, gvs) = fwd_bwd(STOCK, &x, 7, &vars, &f);
        let case = format!("group norm {:?}", (n, h, w, c, groups));
        assert_close(&format!("{case} output"), &yf, &ys, 1e-5);
        assert_close(&format!("{case} input grad"), &gxf, &gxs, 1e-4);
        for (a, b) in gvf.iter().zip(&gvs) {
            assert_close(&format!("{case} param grad"), a, b, 1e-5);
        }
    }
}

#[test]
fn activations_and_upsampling_match_stock() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for shape in [[2, 5, 3, 7], [1, 4, 4, 64], [1, 1, 1, 1]] {
        let x = random(&mut rng, &shape, 3.0);
        type Op = fn(&Tensor) -> candle_core::Result<Tensor>;
        let ops: [(&str, Op); 3] = [
            ("relu", relu),
            ("silu", silu),
            ("upsample", upsample_nearest2x),
        ];
        for (name, op) in ops {
            let f = |x: &Tensor| op(x).expect("op");
            let (yf, gxf, _) = fwd_bwd(FAST, &x, 9, &[], &f);
            let (ys, gxs, _) = fwd_bwd(STOCK, &x, 9, &[], &f);
            assert_close(&format!("{name} {shape:?} output"), &yf, &ys, 1e-6);
            assert_close(&format!("{name} {shape:?} input grad"), &gxf, &gxs, 1e-5);
        }
    }
    let x = Tensor::zeros((1, 2, 3, 4), DType::F32, &Device::Cpu).expect("zeros");
    assert_eq!(
        with_ops_backend(FAST, || upsample_nearest2x(&x))
            .expect("up")
            .dims(),
        &[1, 4, 6, 4]
    );
}

/// `rel_err` of bf16 against f32 results, and a check that the bf16 path really ran: on a CPU
/// with AVX-512 BF16 the results must differ from f32 (else they must be identical).
fn assert_bf16_close(what: &str, bf16: &Tensor, f32_: &Tensor, tol: f32) {
    let e = rel_err(bf16, f32_);
    if bf16_supported() {
        assert!(
            e > 0.0,
            "{what}: bf16 equals f32 exactly; did the bf16 path run?"
        );
        assert!(
            e <= tol,
            "{what}: bf16 vs f32 relative error {e:e} > {tol:e}"
        );
    } else {
        assert_eq!(
            e, 0.0,
            "{what}: without AVX-512 BF16 the bf16 setting must run in f32"
        );
    }
}

/// `t` rounded to bf16 (round to nearest even) and back to f32.
fn round_bf16(t: &Tensor) -> Tensor {
    t.to_dtype(DType::BF16)
        .and_then(|t| t.to_dtype(DType::F32))
        .expect("bf16 round trip")
}

fn frozen_conv(ts: HashMap<String, Tensor>, ci: usize, co: usize, cfg: Conv2dConfig) -> Conv2d {
    let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
    Conv2d::new(vb, ci, co, cfg, Grad::Frozen).expect("conv")
}

#[test]
fn frozen_conv_in_bf16_is_close_to_f32() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (i, &(n, h, w, ci, co, k, stride, padding, bias)) in CONV_CASES.iter().enumerate() {
        let mut ts = HashMap::new();
        ts.insert("weight".to_string(), random(&mut rng, &[co, ci, k, k], 0.3));
        if bias {
            ts.insert("bias".to_string(), random(&mut rng, &[co], 0.3));
        }
        let cfg = Conv2dConfig {
            kernel: k,
            stride,
            padding,
            bias,
        };
        // The same layer with its weights rounded to bf16 beforehand, run in f32.
        let mut rounded = ts.clone();
        rounded.insert("weight".to_string(), round_bf16(&ts["weight"]));
        let conv = frozen_conv(ts, ci, co, cfg);
        let conv_r = frozen_conv(rounded, ci, co, cfg);
        let x = random(&mut rng, &[n, h, w, ci], 1.0);
        let f = |x: &Tensor| conv.forward(x).expect("forward");
        let (y32, g32, _) = fwd_bwd(FAST, &x, 200 + i as u64, &[], &f);
        let (y16, g16, _) = with_frozen_precision(FrozenPrecision::Bf16, || {
            fwd_bwd(FAST, &x, 200 + i as u64, &[], &f)
        });
        // bf16 keeps 8 significant bits: each product is off by up to about 2^-8 relative.
        assert_bf16_close(&format!("bf16 case {i} output"), &y16, &y32, 2e-2);
        assert_bf16_close(&format!("bf16 case {i} input grad"), &g16, &g32, 2e-2);
        if bf16_supported() {
            // Exactly what bf16 means: the f32 convolution of the rounded input and weights
            // (products of bf16 values are exact in f32; only the order of the sums differs).
            let want = with_ops_backend(FAST, || conv_r.forward(&round_bf16(&x))).expect("f32");
            let e = rel_err(&y16, &want);
            assert!(
                e <= 1e-5,
                "bf16 case {i}: {e:e} off the rounded-operand product"
            );
        }
    }
}

fn taef2() -> TinyAutoencoder {
    let weights = VaeWeights::from_dir(&crate::fixtures::vae_dir(), TaesdVariant::Taef2)
        .expect("taef2 weights");
    TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &Device::Cpu).expect("load")
}

#[test]
fn whole_taef2_decoder_in_bf16_is_close_to_f32() {
    let vae = taef2();
    let z = random(&mut ChaCha8Rng::seed_from_u64(7), &[2, 6, 5, 32], 2.0);
    let f = |z: &Tensor| vae.decode(z).expect("decode");
    let (y32, g32, _) = fwd_bwd(FAST, &z, 13, &[], &f);
    let (y16, g16, _) =
        with_frozen_precision(FrozenPrecision::Bf16, || fwd_bwd(FAST, &z, 13, &[], &f));
    assert_bf16_close("bf16 decoder output", &y16, &y32, 3e-2);
    // The gradient of a random projection of the output cancels heavily through some twenty
    // layers, and bf16 rounds the operands of the partial sums, not the small result: single
    // entries move by up to about 10 % of the largest, the gradient as a whole by about 10 % in
    // L2 (measured: 0.084 and 0.102), still pointing the same way.
    let (a, b) = (values(&g16), values(&g32));
    let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let diff: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
    let (l2, cos) = (norm(&diff) / norm(&b), dot / (norm(&a) * norm(&b)));
    eprintln!("bf16 decoder latent gradient: relative L2 error {l2}, cosine {cos}");
    assert_bf16_close("bf16 decoder latent gradient", &g16, &g32, 0.2);
    assert!(
        l2 <= 0.15,
        "bf16 decoder latent gradient: relative L2 error {l2:e}"
    );
    assert!(cos >= 0.99, "bf16 decoder latent gradient: cosine {cos}");
}

#[test]
fn whole_taef2_decoder_matches_stock_within_1e_4() {
    let vae = taef2();
    let z = random(&mut ChaCha8Rng::seed_from_u64(5), &[2, 6, 5, 32], 2.0);
    let f = |z: &Tensor| vae.decode(z).expect("decode");
    let (yf, gf, _) = fwd_bwd(FAST, &z, 11, &[], &f);
    let (ys, gs, _) = fwd_bwd(STOCK, &z, 11, &[], &f);
    assert_eq!(yf.dims(), &[2, 48, 40, 3]);
    assert_close("decoder output", &yf, &ys, 1e-4);
    assert_close("decoder latent gradient", &gf, &gs, 1e-4);
    // And the encoder forward.
    let x = (random(&mut ChaCha8Rng::seed_from_u64(6), &[1, 40, 48, 3], 0.5) + 0.5).expect("img");
    let ef = with_ops_backend(FAST, || vae.encode(&x)).expect("encode");
    let es = with_ops_backend(STOCK, || vae.encode(&x)).expect("encode");
    assert_close("encoder output", &ef, &es, 1e-4);
}

#[test]
fn both_taef2_halves_run_fused_and_equal_their_layers() {
    // The fast backend runs each half as one op (native forward, input-only backward); the
    // reference is the same steps as separate candle ops, and since both do the same arithmetic
    // in the same order, they must agree to the bit (a near miss would flip ReLU decisions at
    // zero and move single gradient entries far).
    let vae = taef2();
    assert!(vae.decoder_net().fused() && vae.encoder_net().fused());
    let z = random(&mut ChaCha8Rng::seed_from_u64(8), &[2, 6, 5, 32], 2.0);
    for p in [FrozenPrecision::F32, FrozenPrecision::Bf16] {
        let fused = |z: &Tensor| vae.decode(z).expect("decode");
        let layered = |z: &Tensor| vae.decoder_net().forward_layered(z).expect("layers");
        let (yf, gf, _) = with_frozen_precision(p, || fwd_bwd(FAST, &z, 17, &[], &fused));
        let (yl, gl, _) = with_frozen_precision(p, || fwd_bwd(FAST, &z, 17, &[], &layered));
        assert_eq!(values(&yf), values(&yl), "{p:?} fused decoder output");
        assert_eq!(
            values(&gf),
            values(&gl),
            "{p:?} fused decoder latent gradient"
        );
    }
    let x = (random(&mut ChaCha8Rng::seed_from_u64(9), &[1, 40, 48, 3], 0.5) + 0.5).expect("img");
    let (ef, egf, _) = fwd_bwd(FAST, &x, 19, &[], &|x| vae.encode(x).expect("encode"));
    let (el, egl, _) = fwd_bwd(FAST, &x, 19, &[], &|x| {
        vae.encoder_net().forward_layered(x).expect("layers")
    });
    assert_eq!(values(&ef), values(&el), "fused encoder output");
    assert_eq!(values(&egf), values(&egl), "fused encoder image gradient");

    // A second backward through the same graph (its saved state already used) recomputes it.
    with_ops_backend(FAST, || {
        let zv = Var::from_tensor(&z).expect("var");
        let loss = vae
            .decode(zv.as_tensor())
            .and_then(|y| y.sum_all())
            .expect("loss");
        let g1 = loss.backward().expect("first backward");
        let g2 = loss.backward().expect("second backward");
        let (a, b) = (
            g1.get(zv.as_tensor()).expect("g1"),
            g2.get(zv.as_tensor()).expect("g2"),
        );
        assert_eq!(values(a), values(b));
    });
}

#[test]
fn flush_to_zero_flushes_denormals() {
    spacer_nn::set_flush_to_zero();
    if cfg!(target_arch = "x86_64") {
        assert!(spacer_nn::flush_to_zero_enabled());
        let tiny = std::hint::black_box(f32::MIN_POSITIVE);
        assert_eq!(
            std::hint::black_box(tiny * 0.5),
            0.0,
            "denormal result was not flushed"
        );
    }
}
