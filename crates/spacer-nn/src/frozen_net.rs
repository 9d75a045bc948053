//! A frozen network (the autoencoder's encoder or decoder) run as one candle op: a native forward that keeps only what its input-only backward needs, so that candle's autograd does no work per layer.
//!
//! Why: candle's backward gives every node of the graph a zero tensor the size of its input and
//! adds the node's gradient to it, so a layer at full resolution costs two extra passes over its
//! activation (an allocation, a `memset` and an add) on top of its own kernels; over the taef2
//! decoder's forty-odd full-resolution nodes that was about a third of a training step. Run as
//! one op, the network's backward walks its own steps in reverse with plain buffers, in place
//! where it can:
//! - a ReLU keeps one bit per element, and its backward zeroes the gradient in place;
//! - a convolution keeps only its input's shape (its weights are constants);
//! - a residual `x + body(x)` adds the two gradients in place;
//! - the soft clamp keeps its (latent-sized) output, a group norm its input.
//!
//! On the stock backend, or when a convolution has no frozen fast kernel, the same steps run as
//! ordinary candle ops one by one.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp1, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::backend::{ops_backend, OpsBackend};
use crate::bf16::{
    as_halves, frozen_precision, round_to_words, with_frozen_precision, FrozenPrecision,
};
use crate::conv::{Bf16Out, ConvOutput, FrozenConv, Int8Out};
use crate::cpu::{storage_slice, tensor, with_slice};
use crate::layers::{relu, upsample_nearest2x, Conv2d, GroupNorm};
use crate::norm::GroupNormOp;
use crate::pointwise::{down2_sum_slice, relu_grad_in_place, relu_in_place, upsample2x_slice};

/// Elements per parallel chunk of the in-place adds and scales.
const CHUNK: usize = 1 << 14;
/// `1 / 3` as candle's `x / 3.0` multiplies by it (`affine(1 / 3, 0)`, the f64 reciprocal
/// rounded to f32).
const THIRD: f32 = (1.0f64 / 3.0) as f32;

/// One step of a frozen network.
#[derive(Debug, Clone)]
pub enum FrozenStep {
    /// A convolution built with [`super::Grad::Frozen`].
    Conv(Conv2d),
    /// `max(x, 0)`.
    Relu,
    /// `3 tanh(x / 3)`: the TAESD decoder's soft clamp of its input.
    SoftClamp3,
    /// Nearest-neighbour 2x upsampling.
    Upsample2x,
    /// Group norm with constant scale and shift.
    GroupNorm(GroupNorm),
    /// `x + body(x)`.
    Residual(Vec<FrozenStep>),
}

impl FrozenStep {
    /// The step as ordinary candle ops.
    fn forward_layered(&self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Self::Conv(c) => c.forward(xs),
            Self::Relu => relu(xs),
            Self::SoftClamp3 => (xs / 3.0)?.tanh()? * 3.0,
            Self::Upsample2x => upsample_nearest2x(xs),
            Self::GroupNorm(g) => g.forward(xs),
            Self::Residual(body) => {
                let f = body
                    .iter()
                    .try_fold(xs.clone(), |x, s| s.forward_layered(&x))?;
                xs + f
            }
        }
    }
}

/// A step with its constants in the form the native pass uses.
#[derive(Debug)]
enum Native {
    Conv(FrozenConv),
    Relu,
    SoftClamp3,
    Upsample2x,
    GroupNorm {
        op: GroupNormOp,
        gamma: Vec<f32>,
        beta: Vec<f32>,
    },
    Residual(Vec<Native>),
}

/// The native form of `steps`, or `None` when a convolution has no frozen fast kernel.
fn to_native(steps: &[FrozenStep]) -> Result<Option<Vec<Native>>> {
    let mut out = Vec::with_capacity(steps.len());
    for s in steps {
        out.push(match s {
            FrozenStep::Conv(c) => match c.frozen_op() {
                Some(op) => Native::Conv(op.clone()),
                None => return Ok(None),
            },
            FrozenStep::Relu => Native::Relu,
            FrozenStep::SoftClamp3 => Native::SoftClamp3,
            FrozenStep::Upsample2x => Native::Upsample2x,
            FrozenStep::GroupNorm(g) => {
                let (op, gamma, beta) = g.native()?;
                Native::GroupNorm { op, gamma, beta }
            }
            FrozenStep::Residual(body) => match to_native(body)? {
                Some(b) => Native::Residual(b),
                None => return Ok(None),
            },
        });
    }
    Ok(Some(out))
}

/// A network of frozen steps; see the module documentation for how it runs.
#[derive(Debug, Clone)]
pub struct FrozenNet {
    steps: Arc<[FrozenStep]>,
    native: Option<Arc<[Native]>>,
}

impl FrozenNet {
    /// A network running `steps` in order.
    pub fn new(steps: Vec<FrozenStep>) -> Result<Self> {
        let native = to_native(&steps)?.map(Arc::from);
        Ok(Self {
            steps: Arc::from(steps),
            native,
        })
    }

    /// Whether the fast backend runs this network as one op (every convolution has a frozen fast
    /// kernel).
    pub fn fused(&self) -> bool {
        self.native.is_some()
    }

    /// The number of convolutions, in the order [`Self::with_int8_inputs`] and
    /// [`Self::conv_input_ranges`] count them (the order they run in).
    pub fn conv_count(&self) -> usize {
        fn count(steps: &[FrozenStep]) -> usize {
            steps
                .iter()
                .map(|s| match s {
                    FrozenStep::Conv(_) => 1,
                    FrozenStep::Residual(body) => count(body),
                    _ => 0,
                })
                .sum()
        }
        count(&self.steps)
    }

    /// The least and greatest value each convolution's input takes while `run` runs (its
    /// frozen forwards in f32), in the order the convolutions run: the ranges
    /// [`Self::with_int8_inputs`] quantises with. Counts only the fused forward (the fast
    /// backend and a frozen kernel for every convolution). While it runs, this network (or a
    /// clone of it) must not run anywhere else in the process (those inputs would be counted
    /// too), and no other measurement may start.
    pub fn conv_input_ranges(&self, run: impl FnOnce() -> Result<()>) -> Result<Vec<(f32, f32)>> {
        let Some(native) = self
            .native
            .as_deref()
            .filter(|_| ops_backend() == OpsBackend::Fast)
        else {
            candle_core::bail!(
                "frozen net: input ranges are measured on the fused forward (the fast backend)"
            )
        };
        {
            let _recording = Recording::start();
            with_frozen_precision(FrozenPrecision::F32, run)?;
        }
        let seen = RANGES
            .lock()
            .map_err(|_| shape_error("the range record was poisoned"))?;
        let mut out = Vec::new();
        walk_convs(native, &mut |c| {
            let range = seen.as_ref().and_then(|m| m.get(&c.id()).copied());
            out.push(range.unwrap_or((0.0, 0.0)));
        });
        Ok(out)
    }

    /// This network with every convolution given an int8 forward for inputs in its range of
    /// `ranges` (one per convolution, in the order they run; see [`Self::conv_input_ranges`]),
    /// used where the thread asks for [`FrozenPrecision::Int8`] and the CPU has the products.
    /// A range that does not hold zero is widened to it. An error if the count is wrong or a
    /// range is not finite.
    pub fn with_int8_inputs(&self, ranges: &[(f32, f32)]) -> Result<Self> {
        if ranges.len() != self.conv_count() {
            candle_core::bail!(
                "frozen net: {} int8 input ranges for {} convolutions",
                ranges.len(),
                self.conv_count()
            )
        }
        let Some(native) = &self.native else {
            return Ok(self.clone());
        };
        let mut next = ranges.iter();
        let native = int8_convs(native, &mut next)?;
        Ok(Self {
            steps: self.steps.clone(),
            native: Some(Arc::from(native)),
        })
    }

    /// The steps one by one as candle ops, whatever the backend (the reference the fused op is
    /// tested against).
    pub fn forward_layered(&self, xs: &Tensor) -> Result<Tensor> {
        self.steps
            .iter()
            .try_fold(xs.clone(), |x, s| s.forward_layered(&x))
    }
}

impl Module for FrozenNet {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.native {
            Some(native) if ops_backend() == OpsBackend::Fast => {
                xs.dims4()?;
                xs.contiguous()?.apply_op1(FusedOp {
                    net: native.clone(),
                    precision: frozen_precision(),
                    keep_tape: xs.track_op(),
                    tape: Mutex::new(None),
                })
            }
            _ => self.forward_layered(xs),
        }
    }
}

/// Calls `f` on every convolution of `steps`, in the order they run.
fn walk_convs(steps: &[Native], f: &mut dyn FnMut(&FrozenConv)) {
    for s in steps {
        match s {
            Native::Conv(c) => f(c),
            Native::Residual(body) => walk_convs(body, f),
            _ => {}
        }
    }
}

/// `steps` with each convolution given the int8 form of the next range of `ranges`.
fn int8_convs<'a>(
    steps: &[Native],
    ranges: &mut impl Iterator<Item = &'a (f32, f32)>,
) -> Result<Vec<Native>> {
    steps
        .iter()
        .map(|s| {
            Ok(match s {
                Native::Conv(c) => {
                    let &(lo, hi) = ranges
                        .next()
                        .ok_or_else(|| shape_error("too few int8 input ranges"))?;
                    Native::Conv(c.with_input_range(lo.min(0.0), hi.max(0.0))?)
                }
                Native::Relu => Native::Relu,
                Native::SoftClamp3 => Native::SoftClamp3,
                Native::Upsample2x => Native::Upsample2x,
                Native::GroupNorm { op, gamma, beta } => Native::GroupNorm {
                    op: *op,
                    gamma: gamma.clone(),
                    beta: beta.clone(),
                },
                Native::Residual(body) => Native::Residual(int8_convs(body, ranges)?),
            })
        })
        .collect()
}

/// Whether convolutions record their input ranges ([`FrozenNet::conv_input_ranges`]).
static RECORDING: AtomicBool = AtomicBool::new(false);
/// The least and greatest input value of each convolution seen while recording, by its id.
static RANGES: Mutex<Option<HashMap<usize, (f32, f32)>>> = Mutex::new(None);

/// Records convolution inputs from its start to its drop, from an empty record.
struct Recording;

impl Recording {
    fn start() -> Self {
        if let Ok(mut r) = RANGES.lock() {
            *r = Some(HashMap::new());
        }
        RECORDING.store(true, Ordering::SeqCst);
        Self
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        RECORDING.store(false, Ordering::SeqCst);
    }
}

/// Widens the record of `c`'s input range by `x`.
fn record_range(c: &FrozenConv, x: &[f32]) {
    let (lo, hi) = x
        .par_chunks(CHUNK)
        .map(|ch| {
            ch.iter()
                .fold((0f32, 0f32), |(a, b), v| (a.min(*v), b.max(*v)))
        })
        .reduce(|| (0.0, 0.0), |(a, b), (c, d)| (a.min(c), b.max(d)));
    if let Ok(mut r) = RANGES.lock() {
        if let Some(map) = r.as_mut() {
            let e = map.entry(c.id()).or_insert((0.0, 0.0));
            *e = (e.0.min(lo), e.1.max(hi));
        }
    }
}

/// What the backward of one native step needs, pushed in forward order.
#[derive(Debug)]
enum Saved {
    /// The input shape (convolution, upsampling).
    Shape([usize; 4]),
    /// Which ReLU outputs are positive.
    Mask(Vec<u64>),
    /// The soft clamp's `tanh(x / 3)`.
    Tanh(Vec<f32>),
    /// A group norm's input and its shape.
    NormInput(Vec<f32>, [usize; 4]),
}

/// A step's input: borrowed where the step only reads it (so a residual keeps its own copy
/// without cloning), owned where the step works in place.
enum Input<'a> {
    Owned(Vec<f32>),
    Borrowed(&'a [f32]),
}

impl Input<'_> {
    fn as_slice(&self) -> &[f32] {
        match self {
            Self::Owned(v) => v,
            Self::Borrowed(s) => s,
        }
    }

    fn into_owned(self) -> Vec<f32> {
        match self {
            Self::Owned(v) => v,
            Self::Borrowed(s) => s.to_vec(),
        }
    }
}

/// `a += b`, in parallel.
fn add_in_place(a: &mut [f32], b: &[f32]) {
    zip_in_place(a, b, false);
}

/// `a = max(a + b, 0)`, in parallel: [`add_in_place`] and a ReLU in one pass, with their
/// arithmetic (`x > 0 ? x : 0`).
fn add_relu_in_place(a: &mut [f32], b: &[f32]) {
    zip_in_place(a, b, true);
}

/// `a += b`, then the ReLU with `relu`; each chunk's loop compiled for AVX-512 where the CPU
/// has it.
fn zip_in_place(a: &mut [f32], b: &[f32], relu: bool) {
    #[inline(always)]
    fn body(a: &mut [f32], b: &[f32], relu: bool) {
        if relu {
            a.iter_mut().zip(b).for_each(|(a, b)| {
                let v = *a + b;
                *a = if v > 0.0 { v } else { 0.0 };
            });
        } else {
            a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn wide(a: &mut [f32], b: &[f32], relu: bool) {
        body(a, b, relu)
    }
    #[cfg(target_arch = "x86_64")]
    let simd = std::arch::is_x86_feature_detected!("avx512f");
    a.par_chunks_mut(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .for_each(|(a, b)| {
            #[cfg(target_arch = "x86_64")]
            if simd {
                // SAFETY: the CPU has AVX-512F (checked above).
                unsafe { wide(a, b, relu) };
                return;
            }
            body(a, b, relu)
        });
}

fn shape_error(what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("frozen net: {what}"))
}

/// The forward of `steps` from `x` (shape `dims`), pushing what the backward needs onto `tape`.
///
/// Without a tape (a forward no gradient will flow back through):
/// - a ReLU right after a convolution or a residual is fused into it: the convolution writes its
///   output through the ReLU, the residual adds and clamps in one pass, and no mask is kept;
/// - in bf16, a convolution whose output only a bf16 convolution reads writes it rounded to
///   bf16 (half the memory, and no separate rounding pass); in int8, quantised for the int8
///   convolution that reads it.
///
/// The bits are those of the steps one by one.
fn run(
    steps: &[Native],
    x: Input,
    dims: [usize; 4],
    mut tape: Option<&mut Vec<Saved>>,
) -> Result<(Vec<f32>, [usize; 4])> {
    let mut cur = x;
    let mut dims = dims;
    // The last convolution's output, rounded to bf16 for the convolution that comes next (`cur`
    // is then empty).
    let mut rounded: Option<Vec<u32>> = None;
    // The last convolution's output, quantised for the int8 convolution that comes next (`cur`
    // is then empty).
    let mut levels: Option<Vec<u8>> = None;
    let mut i = 0;
    while i < steps.len() {
        if (rounded.is_some() || levels.is_some()) && !matches!(steps[i], Native::Conv(_)) {
            return Err(shape_error(
                "a rounded activation reached a step that is not a convolution",
            ));
        }
        // Whether this step takes the ReLU after it along (only without a tape).
        let fuse_relu = tape.is_none() && matches!(steps.get(i + 1), Some(Native::Relu));
        let mut fused = false;
        let (y, d) = match &steps[i] {
            Native::Conv(c) => {
                if let Some(t) = tape.as_deref_mut() {
                    t.push(Saved::Shape(dims));
                }
                let act = if fuse_relu {
                    fused = true;
                    ConvOutput::Relu
                } else {
                    ConvOutput::Plain
                };
                let next = steps.get(i + if fused { 2 } else { 1 });
                let hand_over = HandOver {
                    rounded: &mut rounded,
                    levels: &mut levels,
                };
                conv_in_run(c, next, tape.is_none(), &cur, hand_over, &dims, act)?
            }
            Native::Relu => {
                let mut v = cur.into_owned();
                let mask = relu_in_place(&mut v);
                if let Some(t) = tape.as_deref_mut() {
                    t.push(Saved::Mask(mask));
                }
                (v, dims)
            }
            Native::SoftClamp3 => {
                // The arithmetic of the layered ops exactly (candle divides by multiplying with
                // the reciprocal), so that both paths give the same bits.
                let mut t = cur.into_owned();
                t.par_chunks_mut(CHUNK)
                    .for_each(|c| c.iter_mut().for_each(|x| *x = (*x * THIRD).tanh()));
                let y = t.iter().map(|t| t * 3.0).collect();
                if let Some(tape) = tape.as_deref_mut() {
                    tape.push(Saved::Tanh(t));
                }
                (y, dims)
            }
            Native::Upsample2x => {
                if let Some(t) = tape.as_deref_mut() {
                    t.push(Saved::Shape(dims));
                }
                let [n, h, w, c] = dims;
                (upsample2x_slice(cur.as_slice(), dims), [n, 2 * h, 2 * w, c])
            }
            Native::GroupNorm { op, gamma, beta } => {
                let y = op.forward_slice(cur.as_slice(), &dims, gamma, beta)?;
                if let Some(t) = tape.as_deref_mut() {
                    t.push(Saved::NormInput(cur.into_owned(), dims));
                }
                (y, dims)
            }
            Native::Residual(body) => {
                let (mut f, fd) = run(
                    body,
                    Input::Borrowed(cur.as_slice()),
                    dims,
                    tape.as_deref_mut(),
                )?;
                if fd != dims {
                    return Err(shape_error("a residual body changes the shape"));
                }
                if fuse_relu {
                    fused = true;
                    add_relu_in_place(&mut f, cur.as_slice());
                } else {
                    add_in_place(&mut f, cur.as_slice());
                }
                (f, dims)
            }
        };
        cur = Input::Owned(y);
        dims = d;
        i += if fused { 2 } else { 1 };
    }
    if rounded.is_some() || levels.is_some() {
        return Err(shape_error("the network ends in a rounded activation"));
    }
    Ok((cur.into_owned(), dims))
}

/// What one convolution of [`run`] hands the next one instead of an f32 activation: rounded
/// to bf16, or quantised for int8 (`cur` is then empty). Each takes what it is given and leaves
/// what it writes.
struct HandOver<'a> {
    rounded: &'a mut Option<Vec<u32>>,
    levels: &'a mut Option<Vec<u8>>,
}

/// The convolution step of [`run`], `next` the step that reads its output. Without a tape
/// (`lean`), the output is rounded to bf16 where only a bf16 convolution reads it (it would
/// round it), or quantised where only an int8 convolution reads it, with that one's range (the
/// levels it would compute).
fn conv_in_run(
    c: &FrozenConv,
    next: Option<&Native>,
    lean: bool,
    cur: &Input,
    hand_over: HandOver,
    dims: &[usize; 4],
    act: ConvOutput,
) -> Result<(Vec<f32>, [usize; 4])> {
    let HandOver { rounded, levels } = hand_over;
    if let Some(quant) = c.int8_input() {
        let out = match next {
            Some(Native::Conv(n)) if lean => n.int8_input(),
            _ => None,
        };
        let q = match levels.take() {
            Some(q) => q,
            None => quant.quantize(cur.as_slice()),
        };
        return Ok(match c.forward_int8_slice(&q, dims, act, out)? {
            (Int8Out::F32(y), d) => (y, d),
            (Int8Out::Levels(l), d) => {
                *levels = Some(l);
                (Vec::new(), d)
            }
        });
    }
    if levels.is_some() {
        return Err(shape_error(
            "a quantised activation reached a convolution that is not int8",
        ));
    }
    let round_out = lean && c.runs_bf16() && matches!(next, Some(Native::Conv(n)) if n.runs_bf16());
    Ok(
        match conv_step(c, cur, rounded.take(), dims, act, round_out)? {
            (Bf16Out::F32(y), d) => (y, d),
            (Bf16Out::Rounded(w), d) => {
                *rounded = Some(w);
                (Vec::new(), d)
            }
        },
    )
}

/// One convolution of [`run`]: from the rounded output of the one before when there is one,
/// else from `cur`; its own output rounded with `round_out`.
fn conv_step(
    c: &FrozenConv,
    cur: &Input,
    rounded: Option<Vec<u32>>,
    dims: &[usize; 4],
    act: ConvOutput,
    round_out: bool,
) -> Result<(Bf16Out, [usize; 4])> {
    let len: usize = dims.iter().product();
    if RECORDING.load(Ordering::Relaxed) && rounded.is_none() {
        record_range(c, cur.as_slice());
    }
    if let Some(w) = rounded {
        return c.forward_rounded_slice(&as_halves(&w)[..len], dims, act, round_out);
    }
    if round_out {
        let w = round_to_words(cur.as_slice());
        return c.forward_rounded_slice(&as_halves(&w)[..len], dims, act, true);
    }
    let (y, d) = c.forward_slice_then(cur.as_slice(), dims, act)?;
    Ok((Bf16Out::F32(y), d))
}

/// The input gradient of `steps` from the output gradient `dy`, popping `tape`.
fn back(steps: &[Native], dy: Input, tape: &mut Vec<Saved>) -> Result<Vec<f32>> {
    let mut cur = dy;
    for s in steps.iter().rev() {
        let saved = || shape_error("the saved forward state does not match the network");
        let g = match s {
            Native::Conv(c) => match tape.pop() {
                Some(Saved::Shape(d)) => c.input_grad_slice(cur.as_slice(), &d)?,
                _ => return Err(saved()),
            },
            Native::Relu => match tape.pop() {
                Some(Saved::Mask(m)) => {
                    let mut g = cur.into_owned();
                    relu_grad_in_place(&mut g, &m);
                    g
                }
                _ => return Err(saved()),
            },
            Native::SoftClamp3 => match tape.pop() {
                Some(Saved::Tanh(t)) => {
                    // d/dx 3 tanh(x / 3) = (1 - tanh^2(x / 3)), in candle's order of operations:
                    // the scale by 3, tanh' as -(t^2 - 1), the scale by 1/3.
                    let mut g = cur.into_owned();
                    g.par_chunks_mut(CHUNK)
                        .zip(t.par_chunks(CHUNK))
                        .for_each(|(g, t)| {
                            g.iter_mut().zip(t).for_each(|(g, t)| {
                                let d = 0.0 - (*g * 3.0) * (t * t - 1.0);
                                *g = d * THIRD;
                            })
                        });
                    g
                }
                _ => return Err(saved()),
            },
            Native::Upsample2x => match tape.pop() {
                Some(Saved::Shape([n, h, w, c])) => {
                    down2_sum_slice(cur.as_slice(), [n, 2 * h, 2 * w, c])
                }
                _ => return Err(saved()),
            },
            Native::GroupNorm { op, gamma, .. } => match tape.pop() {
                Some(Saved::NormInput(x, d)) => op.backward_slice(&x, &d, gamma, cur.as_slice())?.0,
                _ => return Err(saved()),
            },
            Native::Residual(body) => {
                let mut g = back(body, Input::Borrowed(cur.as_slice()), tape)?;
                add_in_place(&mut g, cur.as_slice());
                g
            }
        };
        cur = Input::Owned(g);
    }
    Ok(cur.into_owned())
}

/// One forward of a fused network; it keeps its tape for the backward when one can follow.
struct FusedOp {
    net: Arc<[Native]>,
    /// The frozen precision of the forward, used again by the backward.
    precision: FrozenPrecision,
    /// Whether the input tracks gradients, so that a backward may follow and the forward keeps
    /// a tape. Without one the forward fuses each ReLU into the step before it.
    keep_tape: bool,
    tape: Mutex<Option<Vec<Saved>>>,
}

fn dims4(d: &[usize]) -> Result<[usize; 4]> {
    <[usize; 4]>::try_from(d).map_err(|_| shape_error("expects an NHWC input"))
}

impl FusedOp {
    /// The forward with its tape.
    fn forward(&self, x: &[f32], dims: [usize; 4]) -> Result<(Vec<f32>, [usize; 4], Vec<Saved>)> {
        let mut tape = Vec::new();
        let (y, d) = with_frozen_precision(self.precision, || {
            run(&self.net, Input::Borrowed(x), dims, Some(&mut tape))
        })?;
        Ok((y, d, tape))
    }

    /// The forward without a tape: the steps before each halving of the resolution on strips
    /// of rows where the input is tall enough ([`run_lean`]), the same bits either way.
    fn forward_only(&self, x: &[f32], dims: [usize; 4]) -> Result<(Vec<f32>, [usize; 4])> {
        with_frozen_precision(self.precision, || {
            run_lean(&self.net, Input::Borrowed(x), dims, STRIPS)
        })
    }
}

/// [`run`] without a tape, each run of steps before a halving of the resolution on strips of
/// rows sized by `strips` where it has a [`StripPlan`], the rest whole.
fn run_lean(
    steps: &[Native],
    x: Input,
    dims: [usize; 4],
    strips: StripSize,
) -> Result<(Vec<f32>, [usize; 4])> {
    match StripPlan::of(steps) {
        Some(plan) => run_striped(steps, plan, x, dims, strips),
        None => run(steps, x, dims, None),
    }
}

/// How tall the strips of [`run_striped`] are: about `pixels` input pixels (rows times
/// width), and at least `rows_per_halo` output rows per row of the prefix's halo, so that the
/// rows a strip computes twice stay a bounded share of the prefix's work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct StripSize {
    pixels: usize,
    rows_per_halo: usize,
}

/// The strips of a forward without a tape: about half a MiB of f32 values per channel of the
/// widest full-resolution activation (a 64-channel activation of a strip is 32 MiB, against
/// 256 MiB for a whole 1,024 px image), and at least 16 output rows per halo row, so that the
/// rows computed twice are at most about 1/16 of a prefix's work.
const STRIPS: StripSize = StripSize {
    pixels: 1 << 17,
    rows_per_halo: 16,
};

/// How the steps of a network before its first halving of the resolution can run on
/// horizontal strips of their input (the rest of the network may have a plan of its own):
/// every step up to it is local along the rows (stride-1 convolutions with `k / 2` padding,
/// ReLUs, residuals of those), so a strip that carries `halo` rows of context above and below
/// gives the rows it keeps exactly as the whole input would. This is where a forward without a tape needs most memory (the encoder's
/// full-resolution activations), and where it is not needed at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct StripPlan {
    /// Steps in the prefix, its last the stride-2 convolution.
    len: usize,
    /// Receptive radius in input rows of the steps before that convolution.
    halo: usize,
    /// That convolution's kernel side and padding.
    k: usize,
    pad: usize,
}

impl StripPlan {
    /// The plan for `steps`, or `None` where they do not start with such a prefix, or where the
    /// step after it would change how the prefix's output is written (a ReLU fused into it, a
    /// bf16 convolution that takes it rounded).
    fn of(steps: &[Native]) -> Option<Self> {
        /// Receptive radius in rows of steps that keep the resolution and are local, or `None`.
        fn radius(steps: &[Native]) -> Option<usize> {
            steps.iter().try_fold(0, |r, s| match s {
                Native::Relu => Some(r),
                Native::Conv(c) => match c.geometry() {
                    (k, 1, pad) if k % 2 == 1 && pad == k / 2 => Some(r + pad),
                    _ => None,
                },
                Native::Residual(body) => radius(body).map(|b| r + b),
                _ => None,
            })
        }
        let last = steps.iter().position(|s| match s {
            Native::Conv(c) => c.geometry().1 != 1,
            _ => false,
        })?;
        let Native::Conv(c) = &steps[last] else {
            return None;
        };
        let (k, stride, pad) = c.geometry();
        if stride != 2 || matches!(steps.get(last + 1), Some(Native::Relu | Native::Conv(_))) {
            return None;
        }
        Some(Self {
            len: last + 1,
            halo: radius(&steps[..last])?,
            k,
            pad,
        })
    }

    /// Output rows per strip of about `strips.pixels` input pixels `width` wide, at least
    /// `strips.rows_per_halo` per halo row and at least one.
    fn out_rows(&self, width: usize, strips: StripSize) -> usize {
        (strips.pixels / width.max(1) / 2)
            .max(strips.rows_per_halo * self.halo)
            .max(1)
    }

    /// The prefix's output side for an input side `n`.
    fn out_side(&self, n: usize) -> usize {
        (n + 2 * self.pad).saturating_sub(self.k) / 2 + 1
    }
}

/// [`run`] without a tape, with the prefix of `plan` run on strips of whole rows sized by
/// `strips`, and the rest of the steps on the whole of the prefix's
/// output through [`run_lean`] (so a next prefix runs on strips too, of its own rows). An
/// input whose prefix output fits in one strip runs whole.
///
/// A strip's input starts on an even row, so that its output rows are the whole output's, and
/// reaches `plan.halo` rows and the last convolution's window beyond the rows it keeps; the
/// zero padding at a strip's cut then reaches none of them. Every step of the prefix computes
/// each output value from the same inputs in the same order whatever the rows around it, so
/// the bits are those of the whole input.
fn run_striped(
    steps: &[Native],
    plan: StripPlan,
    x: Input,
    dims: [usize; 4],
    strips: StripSize,
) -> Result<(Vec<f32>, [usize; 4])> {
    let [n, h, w, c] = dims;
    let (h_out, w_out) = (plan.out_side(h), plan.out_side(w));
    let out_rows = plan.out_rows(w, strips);
    if h_out <= out_rows || h < plan.k {
        return run(steps, x, dims, None);
    }
    let prefix = &steps[..plan.len];
    let mut out = Vec::new();
    let mut c_out = 0;
    for b in 0..n {
        let image = &x.as_slice()[b * h * w * c..(b + 1) * h * w * c];
        for o0 in (0..h_out).step_by(out_rows) {
            let o1 = (o0 + out_rows).min(h_out);
            // Input rows that the kept outputs read, with the halo: rows `2 o - pad` to
            // `2 o - pad + k - 1` for output row `o`.
            let lo = (2 * o0).saturating_sub(plan.pad + plan.halo) & !1;
            let hi = (2 * (o1 - 1) + plan.k + plan.halo)
                .saturating_sub(plan.pad)
                .min(h);
            let strip = &image[lo * w * c..hi * w * c];
            let (y, [_, hy, wy, cy]) =
                run(prefix, Input::Borrowed(strip), [1, hi - lo, w, c], None)?;
            let first = o0 - lo / 2;
            if wy != w_out || first + (o1 - o0) > hy {
                return Err(shape_error("a strip's output does not cover its rows"));
            }
            if out.is_empty() {
                c_out = cy;
                out.reserve_exact(n * h_out * w_out * cy);
            }
            out.extend_from_slice(&y[first * wy * cy..(first + o1 - o0) * wy * cy]);
        }
    }
    drop(x);
    run_lean(
        &steps[plan.len..],
        Input::Owned(out),
        [n, h_out, w_out, c_out],
        strips,
    )
}

impl CustomOp1 for FusedOp {
    fn name(&self) -> &'static str {
        "frozen-net"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, dims) = (storage_slice(s, l)?, dims4(l.dims())?);
        if !self.keep_tape {
            let (y, d) = self.forward_only(x, dims)?;
            return Ok((CpuStorage::F32(y), Shape::from(d.to_vec())));
        }
        let (y, d, tape) = self.forward(x, dims)?;
        *self
            .tape
            .lock()
            .map_err(|_| shape_error("a panic poisoned the saved state"))? = Some(tape);
        Ok((CpuStorage::F32(y), Shape::from(d.to_vec())))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let saved = self
            .tape
            .lock()
            .map_err(|_| shape_error("a panic poisoned the saved state"))?
            .take();
        // A second backward through the same graph finds the tape used: run the forward again.
        let mut tape = match saved {
            Some(t) => t,
            None => with_slice(arg, |x| self.forward(x, dims4(arg.dims())?))??.2,
        };
        let dx = with_slice(grad, |dy| {
            with_frozen_precision(self.precision, || {
                back(&self.net, Input::Borrowed(dy), &mut tape)
            })
        })??;
        if !tape.is_empty() {
            return Err(shape_error("the backward left saved state unused"));
        }
        Ok(Some(tensor(dx, arg.dims())?))
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::{DType, Device, Tensor, Var};
    use candle_nn::VarBuilder;

    use super::*;
    use crate::backend::with_ops_backend;
    use crate::layers::{Conv2dConfig, Grad};

    fn seeded(shape: &[usize], seed: u64, scale: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let v: Vec<f32> = (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn conv(ci: usize, co: usize, k: usize, stride: usize, seed: u64) -> FrozenStep {
        let mut ts = HashMap::new();
        ts.insert("weight".to_string(), seeded(&[co, ci, k, k], seed, 0.4));
        ts.insert("bias".to_string(), seeded(&[co], seed + 1, 0.2));
        let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
        let cfg = Conv2dConfig {
            kernel: k,
            stride,
            padding: k / 2,
            bias: true,
        };
        FrozenStep::Conv(Conv2d::new(vb, ci, co, cfg, Grad::Frozen).expect("conv"))
    }

    fn norm(c: usize) -> FrozenStep {
        let mut ts = HashMap::new();
        ts.insert(
            "weight".to_string(),
            (seeded(&[c], 5, 0.5) + 1.0).expect("w"),
        );
        ts.insert("bias".to_string(), seeded(&[c], 6, 0.5));
        let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
        FrozenStep::GroupNorm(GroupNorm::new(vb, 2, c, 1e-5).expect("norm"))
    }

    /// Output and input gradient of `sum(net(x) * r)`, fused or layered.
    fn run_net(net: &FrozenNet, x: &Tensor, fused: bool) -> (Vec<f32>, Vec<f32>) {
        with_ops_backend(OpsBackend::Fast, || {
            let xv = Var::from_tensor(x).expect("var");
            let y = if fused {
                net.forward(xv.as_tensor())
            } else {
                net.forward_layered(xv.as_tensor())
            }
            .expect("forward");
            let r = seeded(y.dims(), 99, 1.0);
            let g = (&y * &r)
                .and_then(|l| l.sum_all())
                .and_then(|l| l.backward())
                .expect("backward");
            let flat = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
            (
                flat(&y),
                flat(g.get(xv.as_tensor()).expect("input gradient")),
            )
        })
    }

    #[test]
    fn every_step_kind_fused_equals_its_layers() {
        let cases: Vec<(&str, Vec<FrozenStep>)> = vec![
            ("conv", vec![conv(4, 6, 3, 1, 1)]),
            ("strided conv", vec![conv(4, 6, 3, 2, 2)]),
            ("relu", vec![conv(4, 6, 3, 1, 3), FrozenStep::Relu]),
            ("clamp", vec![FrozenStep::SoftClamp3, conv(4, 6, 1, 1, 4)]),
            (
                "upsample",
                vec![FrozenStep::Upsample2x, conv(4, 6, 3, 1, 5)],
            ),
            ("norm", vec![conv(4, 6, 1, 1, 6), norm(6)]),
            (
                "residual",
                vec![FrozenStep::Residual(vec![
                    conv(4, 4, 3, 1, 7),
                    FrozenStep::Relu,
                    conv(4, 4, 3, 1, 8),
                ])],
            ),
            (
                "nested",
                vec![
                    FrozenStep::Residual(vec![conv(4, 4, 1, 1, 9), norm(4), FrozenStep::Relu]),
                    FrozenStep::Residual(vec![conv(4, 4, 3, 1, 10), FrozenStep::Relu]),
                    FrozenStep::Relu,
                    FrozenStep::Upsample2x,
                ],
            ),
        ];
        let x = seeded(&[2, 5, 7, 4], 42, 2.0);
        for (name, steps) in cases {
            let net = FrozenNet::new(steps).expect("net");
            assert!(net.fused(), "{name}: not fused");
            let (yf, gf) = run_net(&net, &x, true);
            let (yl, gl) = run_net(&net, &x, false);
            // The same arithmetic in the same order: the same bits.
            assert_eq!(yf, yl, "{name}: outputs differ");
            assert_eq!(gf, gl, "{name}: gradients differ");
        }
    }

    /// Without a tape the forward fuses ReLUs into the step before them and, in bf16, hands
    /// rounded activations from one convolution to the next; the bits must stay those of the
    /// layers one by one.
    #[test]
    fn a_forward_without_a_tape_gives_the_bits_of_its_layers() {
        let cases: Vec<(&str, Vec<FrozenStep>)> = vec![
            ("conv relu", vec![conv(4, 6, 3, 1, 11), FrozenStep::Relu]),
            (
                "conv relu conv (rounded between)",
                vec![
                    conv(4, 6, 3, 1, 12),
                    FrozenStep::Relu,
                    conv(6, 4, 3, 2, 13),
                    conv(4, 4, 1, 1, 14),
                ],
            ),
            (
                "odd channels (not rounded)",
                vec![conv(4, 5, 3, 1, 15), FrozenStep::Relu, conv(5, 4, 3, 1, 16)],
            ),
            (
                "block",
                vec![
                    FrozenStep::Residual(vec![conv(4, 4, 1, 1, 17), norm(4)]),
                    FrozenStep::Residual(vec![
                        conv(4, 4, 3, 1, 18),
                        FrozenStep::Relu,
                        conv(4, 4, 3, 1, 19),
                        FrozenStep::Relu,
                        conv(4, 4, 3, 1, 20),
                    ]),
                    FrozenStep::Relu,
                    FrozenStep::Upsample2x,
                    FrozenStep::SoftClamp3,
                ],
            ),
        ];
        let x = seeded(&[2, 9, 11, 4], 43, 2.0);
        let precisions: &[FrozenPrecision] = if crate::bf16::bf16_supported() {
            &[FrozenPrecision::F32, FrozenPrecision::Bf16]
        } else {
            &[FrozenPrecision::F32]
        };
        for &p in precisions {
            for (name, steps) in &cases {
                let net = FrozenNet::new(steps.clone()).expect("net");
                let native = net.native.clone().expect("fused");
                let (dims, xs) = (
                    dims4(x.dims()).expect("dims"),
                    x.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("x"),
                );
                let (y_only, d_only, y_tape) = with_ops_backend(OpsBackend::Fast, || {
                    with_frozen_precision(p, || {
                        let (y, d) = run(&native, Input::Borrowed(&xs), dims, None).expect("run");
                        let mut tape = Vec::new();
                        let (yt, _) = run(&native, Input::Borrowed(&xs), dims, Some(&mut tape))
                            .expect("run with a tape");
                        (y, d, yt)
                    })
                });
                let layered = with_ops_backend(OpsBackend::Fast, || {
                    with_frozen_precision(p, || net.forward_layered(&x))
                })
                .expect("layered");
                let want = layered
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .expect("v");
                assert_eq!(
                    d_only.to_vec(),
                    layered.dims().to_vec(),
                    "{name} {p:?}: shape"
                );
                assert_eq!(y_only, want, "{name} {p:?}: without a tape");
                assert_eq!(y_tape, want, "{name} {p:?}: with a tape");
                // And through the candle op, whose input tracks no gradient.
                let y_op = with_ops_backend(OpsBackend::Fast, || {
                    with_frozen_precision(p, || net.forward(&x))
                })
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("op");
                assert_eq!(y_op, want, "{name} {p:?}: the op");
            }
        }
    }

    /// A taef2-like encoder: a convolution and a block at the input's resolution, a stride-2
    /// convolution, a block and a stride-2 convolution at half of it, then a block and a
    /// convolution at a quarter.
    fn encoder_like(c: usize) -> Vec<FrozenStep> {
        let block = |seed| {
            FrozenStep::Residual(vec![
                conv(c, c, 3, 1, seed),
                FrozenStep::Relu,
                conv(c, c, 3, 1, seed + 2),
                FrozenStep::Relu,
                conv(c, c, 3, 1, seed + 4),
            ])
        };
        vec![
            conv(3, c, 3, 1, 31),
            block(33),
            FrozenStep::Relu,
            conv(c, c, 3, 2, 41),
            block(43),
            FrozenStep::Relu,
            conv(c, c, 3, 2, 51),
            block(55),
            FrozenStep::Relu,
            conv(c, 4, 3, 1, 61),
        ]
    }

    #[test]
    fn the_steps_before_each_halving_on_strips_give_the_bits_of_the_whole_input() {
        let net = FrozenNet::new(encoder_like(6)).expect("net");
        let native = net.native.clone().expect("fused");
        let plan = StripPlan::of(&native).expect("a strip plan");
        // The first convolution and the block's three: four rows of context; the stride-2
        // convolution is the fourth step. At half resolution a second prefix, a block and the
        // next stride-2 convolution, runs on strips of its own.
        assert_eq!((plan.len, plan.halo, plan.k, plan.pad), (4, 4, 3, 1));
        // A wide image's strips keep 16 output rows per halo row; a narrow one's follow the
        // pixel budget.
        assert_eq!(plan.out_rows(1 << 20, STRIPS), 16 * plan.halo);
        assert_eq!(plan.out_rows(256, STRIPS), 256);
        let second = StripPlan::of(&native[plan.len..]).expect("a second strip plan");
        assert_eq!((second.len, second.halo), (3, 3));
        assert_eq!(StripPlan::of(&native[plan.len + second.len..]), None);
        let precisions: &[FrozenPrecision] = if crate::bf16::bf16_supported() {
            &[FrozenPrecision::F32, FrozenPrecision::Bf16]
        } else {
            &[FrozenPrecision::F32]
        };
        // Even and odd heights; strips of one output row up to one fewer than the first
        // prefix's output (the second prefix's strips about twice as many rows of its own),
        // partial last strips, two images in the batch.
        for (h, w) in [(48usize, 13usize), (45, 8), (17, 24)] {
            let x = seeded(&[2, h, w, 3], h as u64, 2.0);
            let xs = x.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("x");
            let dims = [2, h, w, 3];
            for &p in precisions {
                with_ops_backend(OpsBackend::Fast, || {
                    with_frozen_precision(p, || {
                        let whole = run(&native, Input::Borrowed(&xs), dims, None).expect("run");
                        for out_rows in [1, 2, 5, 7, plan.out_side(h) - 1] {
                            let strips = StripSize {
                                pixels: 2 * out_rows * w,
                                rows_per_halo: 0,
                            };
                            assert_eq!(plan.out_rows(w, strips), out_rows);
                            let striped = run_lean(&native, Input::Borrowed(&xs), dims, strips)
                                .expect("striped");
                            assert_eq!(striped.1, whole.1, "{h}x{w} {p:?} {out_rows}: shape");
                            assert!(
                                striped.0 == whole.0,
                                "{h}x{w} {p:?} strips of {out_rows} rows: other values"
                            );
                        }
                    })
                });
            }
        }
    }

    #[test]
    fn a_prefix_that_is_not_local_along_the_rows_runs_whole() {
        let plan = |steps: Vec<FrozenStep>| {
            let net = FrozenNet::new(steps).expect("net");
            StripPlan::of(&net.native.expect("fused"))
        };
        // A group norm's statistics are the whole input's.
        assert_eq!(
            plan(vec![conv(3, 4, 1, 1, 1), norm(4), conv(4, 4, 3, 2, 2)]),
            None
        );
        // No halving of the resolution, an upsampling before it, or a ReLU fused into it.
        assert_eq!(plan(vec![conv(3, 4, 3, 1, 3), conv(4, 4, 3, 1, 4)]), None);
        assert_eq!(
            plan(vec![FrozenStep::Upsample2x, conv(3, 4, 3, 2, 5)]),
            None
        );
        assert_eq!(plan(vec![conv(3, 4, 3, 2, 6), FrozenStep::Relu]), None);
        assert!(plan(vec![conv(3, 4, 3, 2, 7)]).is_some());
    }
}
