//! The workloads of `cargo xtask bench train-step` (per-op, decoder, proxy training step), timed under the fast and the stock backend, and the table they print.

use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Optimizer, VarBuilder, VarMap};

use spacer_nn::TinyAutoencoder;
use spacer_nn::{
    bf16_supported, relu, silu, upsample_nearest2x, with_frozen_precision, with_ops_backend,
    Conv2d, Conv2dConfig, FrozenPrecision, Grad, GroupNorm, OpsBackend,
};

/// What to run.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BenchConfig {
    /// Batch size.
    pub batch: usize,
    /// Image side in pixels (latents are 1/8 of it); a multiple of 8.
    pub size: usize,
    /// Timed repetitions per workload after one warm-up; rows hold medians.
    pub reps: usize,
    /// Also time the stock backend.
    pub stock: bool,
}

/// One workload's median times in milliseconds.
#[derive(Debug, Clone, Default)]
pub(crate) struct BenchRow {
    /// Workload name (the same names as `scripts/bench_torch.py`).
    pub name: String,
    /// Floating-point work in GFLOP, where counted (convolutions).
    pub gflop: Option<f64>,
    /// Fast kernels.
    pub fast_ms: Option<f64>,
    /// Stock candle.
    pub stock_ms: Option<f64>,
    /// PyTorch float32 (filled in by the caller).
    pub torch_f32_ms: Option<f64>,
    /// PyTorch bf16 autocast (filled in by the caller).
    pub torch_bf16_ms: Option<f64>,
    /// Median milliseconds of the fast backend with the frozen convolutions in bf16 (rows with
    /// frozen layers, on CPUs with AVX-512 BF16).
    pub fast_bf16_ms: Option<f64>,
}

/// Median and minimum of `reps` timed runs after one warm-up, in milliseconds.
fn time_ms(
    reps: usize,
    mut f: impl FnMut() -> candle_core::Result<()>,
) -> candle_core::Result<f64> {
    f()?;
    let mut ts = Vec::with_capacity(reps.max(1));
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

/// A deterministic pseudo-random tensor in about [-scale, scale] (no RNG state needed).
fn wave(shape: &[usize], phase: f64, scale: f64) -> candle_core::Result<Tensor> {
    let n: usize = shape.iter().product();
    let t = Tensor::arange(0u32, n as u32, &Device::Cpu)?.to_dtype(DType::F32)?;
    let t = ((t * 0.7548776662)? + phase)?.sin()?;
    let t = ((t * 43758.5453)?.sin()? * scale)?;
    t.reshape(shape)
}

/// GFLOP of a convolution (2 per multiply-add).
fn conv_gflop(n: usize, hw: usize, ci: usize, co: usize, k: usize) -> f64 {
    2.0 * (n * hw * ci * co * k * k) as f64 / 1e9
}

/// GFLOP of the taef2 decoder forward for a batch of `n` images of side `s`.
fn decoder_gflop(n: usize, s: usize) -> f64 {
    let l = s / 8;
    let c3 = |res: usize, count: usize| count as f64 * conv_gflop(n, res * res, 64, 64, 3);
    conv_gflop(n, l * l, 32, 64, 3)
        + c3(l, 9)
        + 3.0 * 2.0 * conv_gflop(n, l * l, 64, 256, 1)
        + c3(2 * l, 10)
        + c3(4 * l, 10)
        + c3(8 * l, 4)
        + conv_gflop(n, s * s, 64, 3, 3)
}

/// The proxy trainable network of the training step (same as `LatentStack` in bench_torch.py).
struct LatentStack {
    c1: Conv2d,
    n1: GroupNorm,
    c2: Conv2d,
    n2: GroupNorm,
    c3: Conv2d,
    c4: Conv2d,
}

impl LatentStack {
    fn new(vb: VarBuilder, c_lat: usize, width: usize) -> candle_core::Result<Self> {
        let cfg = Conv2dConfig::same(3);
        Ok(Self {
            c1: Conv2d::new(vb.pp("c1"), c_lat, width, cfg, Grad::Trainable)?,
            n1: GroupNorm::new(vb.pp("n1"), 8, width, 1e-5)?,
            c2: Conv2d::new(vb.pp("c2"), width, width, cfg, Grad::Trainable)?,
            n2: GroupNorm::new(vb.pp("n2"), 8, width, 1e-5)?,
            c3: Conv2d::new(vb.pp("c3"), width, width, cfg, Grad::Trainable)?,
            c4: Conv2d::new(vb.pp("c4"), width, c_lat, cfg, Grad::Trainable)?,
        })
    }
}

impl Module for LatentStack {
    fn forward(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        let h = silu(&self.n1.forward(&self.c1.forward(z)?)?)?;
        let h = silu(&self.n2.forward(&self.c2.forward(&h)?)?)?;
        let h = silu(&self.c3.forward(&h)?)?;
        z + self.c4.forward(&h)?
    }
}

/// The inputs and layers every workload runs on.
struct Inputs {
    x64: Tensor,
    conv64: Conv2d,
    z: Tensor,
    target: Tensor,
    x_gn: Tensor,
    gn: GroupNorm,
    x_up: Tensor,
    x_act: Tensor,
    stack: LatentStack,
    stack_map: VarMap,
    // The layers' variables live in these maps.
    _maps: [VarMap; 2],
}

/// One timed workload: its name, its GFLOP where counted, and the work.
type Workload<'a> = (
    &'static str,
    Option<f64>,
    Box<dyn FnMut() -> candle_core::Result<()> + 'a>,
);

fn inputs(b: usize, s: usize, l: usize) -> candle_core::Result<Inputs> {
    let varmap = VarMap::new();
    let conv64 = Conv2d::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu).pp("conv64"),
        64,
        64,
        Conv2dConfig::same(3),
        Grad::Trainable,
    )?;
    let gn_map = VarMap::new();
    let gn = GroupNorm::new(
        VarBuilder::from_varmap(&gn_map, DType::F32, &Device::Cpu),
        4,
        256,
        1e-5,
    )?;
    let stack_map = VarMap::new();
    let stack = LatentStack::new(
        VarBuilder::from_varmap(&stack_map, DType::F32, &Device::Cpu),
        32,
        128,
    )?;
    Ok(Inputs {
        x64: wave(&[b, s, s, 64], 0.1, 1.0)?,
        conv64,
        z: wave(&[b, l, l, 32], 0.2, 2.0)?,
        target: ((wave(&[b, s, s, 3], 0.3, 0.5)? + 0.5)?).detach(),
        x_gn: wave(&[b, l, l, 256], 0.4, 1.0)?,
        gn,
        x_up: wave(&[b, 4 * l, 4 * l, 64], 0.5, 1.0)?,
        x_act: wave(&[b, s, s, 64], 0.6, 2.0)?,
        stack,
        stack_map,
        _maps: [varmap, gn_map],
    })
}

/// The per-layer workloads (convolution, group norm, upsampling, activations).
fn layer_workloads(i: &Inputs, conv_g: f64) -> Vec<Workload<'_>> {
    let (x64, conv64, x_gn, gn, x_up, x_act) =
        (&i.x64, &i.conv64, &i.x_gn, &i.gn, &i.x_up, &i.x_act);
    vec![
        (
            "conv3x3_fwd",
            Some(conv_g),
            Box::new(move || {
                conv64.forward(x64)?;
                Ok(())
            }),
        ),
        (
            "conv3x3_fwd_bwd",
            Some(3.0 * conv_g),
            Box::new(move || {
                let xv = Var::from_tensor(x64)?;
                conv64.forward(xv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
        (
            "group_norm_fwd_bwd",
            None,
            Box::new(move || {
                let xv = Var::from_tensor(x_gn)?;
                gn.forward(xv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
        (
            "upsample_fwd_bwd",
            None,
            Box::new(move || {
                let xv = Var::from_tensor(x_up)?;
                upsample_nearest2x(xv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
        (
            "relu_fwd_bwd",
            None,
            Box::new(move || {
                let xv = Var::from_tensor(x_act)?;
                relu(xv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
        (
            "silu_fwd_bwd",
            None,
            Box::new(move || {
                let xv = Var::from_tensor(x_act)?;
                silu(xv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
    ]
}

/// The frozen decoder's workloads and the proxy training step (names start with "decoder" or
/// "train": they also run in bf16 where the CPU has it).
fn decoder_workloads<'a>(
    vae: &'a TinyAutoencoder,
    i: &'a Inputs,
    opt: &'a mut candle_nn::AdamW,
    dec_g: f64,
) -> Vec<Workload<'a>> {
    let (z, stack, target) = (&i.z, &i.stack, &i.target);
    vec![
        (
            "decoder_fwd",
            Some(dec_g),
            Box::new(move || {
                vae.decode(z)?;
                Ok(())
            }),
        ),
        (
            "decoder_fwd_bwd",
            Some(3.0 * dec_g),
            Box::new(move || {
                let zv = Var::from_tensor(z)?;
                vae.decode(zv.as_tensor())?.sum_all()?.backward()?;
                Ok(())
            }),
        ),
        (
            // The same pass with the decoder's layers as separate candle ops (before the fused
            // frozen net): what the fusion saves, side by side.
            "decoder_fwd_bwd_layered",
            Some(3.0 * dec_g),
            Box::new(move || {
                let zv = Var::from_tensor(z)?;
                vae.decoder_net()
                    .forward_layered(zv.as_tensor())?
                    .sum_all()?
                    .backward()?;
                Ok(())
            }),
        ),
        (
            "train_step",
            None,
            Box::new(move || {
                let img = vae.decode(&stack.forward(z)?)?;
                let loss = (img - target)?.abs()?.mean_all()?;
                opt.backward_step(&loss)?;
                Ok(())
            }),
        ),
    ]
}

/// Times each workload under the fast backend (bf16 too for the frozen ones, stock if asked).
fn time_rows(
    workloads: &mut [Workload<'_>],
    a: &BenchConfig,
) -> candle_core::Result<Vec<BenchRow>> {
    let mut rows = Vec::new();
    for (name, gflop, work) in workloads.iter_mut() {
        let mut row = BenchRow {
            name: name.to_string(),
            gflop: *gflop,
            ..BenchRow::default()
        };
        row.fast_ms = Some(with_ops_backend(OpsBackend::Fast, || {
            time_ms(a.reps, &mut *work)
        })?);
        let frozen = name.starts_with("decoder") || name.starts_with("train");
        if frozen && bf16_supported() {
            row.fast_bf16_ms = Some(with_ops_backend(OpsBackend::Fast, || {
                with_frozen_precision(FrozenPrecision::Bf16, || time_ms(a.reps, &mut *work))
            })?);
        }
        if a.stock {
            row.stock_ms = Some(with_ops_backend(OpsBackend::Stock, || {
                time_ms(a.reps, &mut *work)
            })?);
        }
        tracing::info!(workload = %name, fast_ms = ?row.fast_ms, fast_bf16_ms = ?row.fast_bf16_ms, stock_ms = ?row.stock_ms, "timed");
        rows.push(row);
    }

    Ok(rows)
}

/// Times every workload under the fast backend (and the stock one if asked).
pub(crate) fn bench_train_step(
    vae: &TinyAutoencoder,
    a: &BenchConfig,
) -> anyhow::Result<Vec<BenchRow>> {
    if !a.size.is_multiple_of(8) || a.size == 0 || a.batch == 0 {
        return Err(anyhow::anyhow!(
            "bench: size {} must be a positive multiple of 8 and batch {} positive",
            a.size,
            a.batch
        ));
    }
    let (b, s, l) = (a.batch, a.size, a.size / 8);
    let i = inputs(b, s, l)?;
    let mut opt = candle_nn::AdamW::new_lr(i.stack_map.all_vars(), 1e-4)?;
    let mut rows = time_rows(&mut layer_workloads(&i, conv_gflop(b, s * s, 64, 64, 3)), a)?;
    rows.extend(time_rows(
        &mut decoder_workloads(vae, &i, &mut opt, decoder_gflop(b, s)),
        a,
    )?);
    Ok(rows)
}

/// The Markdown table of the rows: times, conv GFLOP/s, fast / PyTorch f32 and stock / fast ratios.
pub(crate) fn format_bench_table(rows: &[BenchRow]) -> String {
    let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
    let gf = |g: Option<f64>, t: Option<f64>| match (g, t) {
        (Some(g), Some(t)) => format!(" ({:.0} GFLOP/s)", g / (t / 1e3)),
        _ => String::new(),
    };
    let mut out = String::from(
        "| workload | candle stock ms | candle fast ms | candle fast, frozen bf16 ms | PyTorch f32 ms | PyTorch bf16 ms | fast / torch f32 | fast bf16 / torch bf16 | stock / fast |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => format!("{:.2}", a / b),
        _ => "-".to_string(),
    };
    for r in rows {
        let speedup = match (r.fast_ms, r.stock_ms) {
            (Some(f), Some(s)) => format!("{:.1}x", s / f),
            _ => "-".to_string(),
        };
        out += &format!(
            "| {} | {}{} | {}{} | {}{} | {}{} | {}{} | {} | {} | {speedup} |\n",
            r.name,
            ms(r.stock_ms),
            gf(r.gflop, r.stock_ms),
            ms(r.fast_ms),
            gf(r.gflop, r.fast_ms),
            ms(r.fast_bf16_ms),
            gf(r.gflop, r.fast_bf16_ms),
            ms(r.torch_f32_ms),
            gf(r.gflop, r.torch_f32_ms),
            ms(r.torch_bf16_ms),
            gf(r.gflop, r.torch_bf16_ms),
            ratio(r.fast_ms, r.torch_f32_ms),
            ratio(r.fast_bf16_ms, r.torch_bf16_ms),
        );
    }
    out
}
