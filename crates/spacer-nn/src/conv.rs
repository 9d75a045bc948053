//! Fast NHWC convolution: im2col over tiles of output pixels + `gemm` (or bf16 products for frozen layers), as candle custom ops with an input-only (frozen) or input + weight + bias (trainable) backward.
//!
//! Layouts: activations NHWC; the weight matrix `wk` is `(k*k*in_c, out_c)` with row index
//! `(ky*k + kx)*in_c + ci`, matching the im2col columns, so a forward tile is
//! `cols (pixels x k*k*in_c) @ wk`. The input gradient is a stride-1 convolution of the output
//! gradient (zero-dilated for stride > 1) with the spatially flipped, transposed kernel; the
//! weight gradient is `sum over tiles of cols^T @ grad_tile`.

use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::bf16::{
    as_halves, as_halves_mut, bf16_supported, direct_operands, frozen_precision, gemm_bf16_direct,
    gemm_bf16_words, left_layout, round_into, round_to_words, with_left_buffer, FrozenPrecision,
    PackedBf16,
};
use crate::cpu::{gemm, storage_slice, tensor, to_vec, with_slice, Mat};
use crate::int8::{gemm_i8, int8_supported, padded_rows, InputQuant, PackedI8};

/// Output pixels per tile: keeps a 3x3x64 column tile (256 x 576 floats, 590 kB) in L2.
const TILE: usize = 256;

thread_local! {
    /// Per-thread im2col tile buffer, reused across tiles and calls.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Per-thread im2col tile of quantised inputs (the int8 path).
    static COLS_U8: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's column buffer, at least `len` long. `f` must not re-enter rayon
/// (it would let this thread start another tile while the buffer is borrowed).
fn with_cols<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    COLS.with(|c| {
        let mut c = c.borrow_mut();
        if c.len() < len {
            c.resize(len, 0.0);
        }
        f(&mut c[..len])
    })
}

/// Shapes of one convolution call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct ConvGeom {
    n: usize,
    h: usize,
    w: usize,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl ConvGeom {
    fn new(x_dims: &[usize], c_out: usize, k: usize, stride: usize, pad: usize) -> Result<Self> {
        let &[n, h, w, c_in] = x_dims else {
            candle_core::bail!("conv2d expects an NHWC input, got shape {x_dims:?}")
        };
        if h + 2 * pad < k || w + 2 * pad < k {
            candle_core::bail!(
                "conv2d: input {h}x{w} with padding {pad} is smaller than the {k}x{k} kernel"
            )
        }
        Ok(Self {
            n,
            h,
            w,
            c_in,
            c_out,
            k,
            stride,
            pad,
            oh: (h + 2 * pad - k) / stride + 1,
            ow: (w + 2 * pad - k) / stride + 1,
        })
    }

    /// Columns of the im2col matrix.
    fn kc(&self) -> usize {
        self.k * self.k * self.c_in
    }

    /// Rows of the im2col matrix (output pixels).
    fn pixels(&self) -> usize {
        self.n * self.oh * self.ow
    }

    /// A 1x1, stride-1, unpadded conv: the input already is the column matrix.
    fn pointwise(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0
    }

    fn out_dims(&self) -> [usize; 4] {
        [self.n, self.oh, self.ow, self.c_out]
    }
}

/// Writes the im2col rows of output pixels `p0 .. p0 + rows` into `cols`, `row_len >= kc`
/// values per row (`zero` for padding and past `kc`). Generic so that the bf16 path copies its
/// once-rounded 16-bit input the same way the f32 path copies floats.
fn fill_cols<T: Copy>(
    src: &[T],
    g: &ConvGeom,
    p0: usize,
    rows: usize,
    row_len: usize,
    zero: T,
    cols: &mut [T],
) {
    let (k, c) = (g.k, g.c_in);
    let kc = g.kc();
    for (i, row) in cols[..rows * row_len].chunks_exact_mut(row_len).enumerate() {
        let p = p0 + i;
        let (b, oy, ox) = (p / (g.oh * g.ow), (p / g.ow) % g.oh, p % g.ow);
        for ky in 0..k {
            let seg = &mut row[ky * k * c..(ky + 1) * k * c];
            let iy = (oy * g.stride + ky).wrapping_sub(g.pad);
            if iy >= g.h {
                seg.fill(zero);
                continue;
            }
            let src_row = &src[(b * g.h + iy) * g.w * c..][..g.w * c];
            // The kernel row's taps are consecutive input pixels: one copy when all are inside.
            let ix0 = (ox * g.stride).wrapping_sub(g.pad);
            if ix0 < g.w && ix0 + k <= g.w {
                seg.copy_from_slice(&src_row[ix0 * c..(ix0 + k) * c]);
                continue;
            }
            for (kx, dst) in seg.chunks_exact_mut(c).enumerate() {
                let ix = (ox * g.stride + kx).wrapping_sub(g.pad);
                if ix >= g.w {
                    dst.fill(zero);
                } else {
                    dst.copy_from_slice(&src_row[ix * c..(ix + 1) * c]);
                }
            }
        }
        row[kc..].fill(zero);
    }
}

/// The weight matrix `(kc, c_out)` of a convolution: f32, or packed bf16 (frozen layers only).
#[derive(Clone, Copy)]
enum Weights<'a> {
    F32(&'a [f32]),
    Bf16(&'a PackedBf16),
}

/// What a forward convolution applies to each output value after its bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum ConvOutput {
    /// Nothing: the convolution's output as it is.
    Plain,
    /// `max(x, 0)`, with exactly [`crate::pointwise`]'s ReLU arithmetic (`x > 0 ? x : 0`), so
    /// that a convolution with its ReLU fused gives the bits of the two run one after the other.
    Relu,
}

impl ConvOutput {
    #[inline(always)]
    fn apply(self, v: f32) -> f32 {
        match self {
            Self::Plain => v,
            Self::Relu => {
                if v > 0.0 {
                    v
                } else {
                    0.0
                }
            }
        }
    }
}

/// Forward convolution: `x` NHWC (`g.n, g.h, g.w, g.c_in`), `wk` `(kc, c_out)` -> NHWC output.
fn forward(x: &[f32], g: &ConvGeom, wk: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    forward_with(x, g, Weights::F32(wk), bias, ConvOutput::Plain)
}

/// [`forward`] with either precision of the weight matrix, and `act` applied to the output.
fn forward_with(
    x: &[f32],
    g: &ConvGeom,
    wk: Weights,
    bias: Option<&[f32]>,
    act: ConvOutput,
) -> Vec<f32> {
    let wk = match wk {
        Weights::F32(wk) => wk,
        Weights::Bf16(packed) => return forward_bf16(x, g, packed, bias, act),
    };
    let (co, kc) = (g.c_out, g.kc());
    let mut out = vec![0f32; g.pixels() * co];
    out.par_chunks_mut(TILE * co)
        .enumerate()
        .for_each(|(t, o)| {
            let rows = o.len() / co;
            let p0 = t * TILE;
            let product = |lhs: &[f32], o: &mut [f32]| {
                let acc = start_with_bias(o, bias);
                gemm(TILE, co, kc, o, acc, Mat::rows(lhs, kc), Mat::rows(wk, co))
            };
            if rows < TILE {
                // A partial tile is multiplied as a whole one, its missing rows zero: the
                // product's blocking depends on its row count, and so would the bits of every
                // row. So an output pixel's value does not depend on where the tiles fall (a
                // strip of rows gives the whole image's bits).
                let mut full = vec![0f32; TILE * co];
                with_cols(TILE * kc, |cols| {
                    if g.pointwise() {
                        cols[..rows * kc].copy_from_slice(&x[p0 * kc..(p0 + rows) * kc]);
                    } else {
                        fill_cols(x, g, p0, rows, kc, 0.0, cols);
                    }
                    cols[rows * kc..].fill(0.0);
                    product(cols, &mut full);
                });
                o.copy_from_slice(&full[..rows * co]);
            } else if g.pointwise() {
                product(&x[p0 * kc..(p0 + rows) * kc], o);
            } else {
                with_cols(rows * kc, |cols| {
                    fill_cols(x, g, p0, rows, kc, 0.0, cols);
                    product(cols, o);
                });
            }
            if act != ConvOutput::Plain {
                // The tile is still in cache.
                o.iter_mut().for_each(|v| *v = act.apply(*v));
            }
        });
    out
}

/// Fills every output row of the tile `o` with `bias`; whether the product must add to it.
fn start_with_bias(o: &mut [f32], bias: Option<&[f32]>) -> bool {
    if let Some(b) = bias {
        for r in o.chunks_exact_mut(b.len()) {
            r.copy_from_slice(b);
        }
    }
    bias.is_some()
}

/// A bf16 convolution's output: f32, or rounded to bf16 as it is written (the words of
/// [`round_to_words`]) for a next convolution that would round it anyway.
pub(super) enum Bf16Out {
    F32(Vec<f32>),
    Rounded(Vec<u32>),
}

/// The bf16 forward: the input is rounded to bf16 once, then each tile's im2col rows are copied
/// as 16-bit values straight into the product's left-operand layout (rows padded to the kernel's
/// height, each row to the packed weight's depth), so nothing is rounded twice and no f32 column
/// tile is written. Each product row is written once, with its bias and `act` (the output is
/// never zeroed first: every value is written exactly once).
fn forward_bf16(
    x: &[f32],
    g: &ConvGeom,
    packed: &PackedBf16,
    bias: Option<&[f32]>,
    act: ConvOutput,
) -> Vec<f32> {
    let words = round_to_words(x);
    match forward_rounded(
        &as_halves(&words)[..x.len()],
        g,
        packed,
        bias,
        act,
        false,
        true,
    ) {
        Bf16Out::F32(y) => y,
        Bf16Out::Rounded(_) => unreachable!("an f32 output was asked for"),
    }
}

/// [`forward_bf16`] of an input already rounded (`xh`, NHWC), its output rounded too with
/// `rounded` when `c_out` is even (rows then start on a word), else f32. With `allow_in_place`
/// the blocks that can read the input in place do ([`InPlace`]; the same bits).
fn forward_rounded(
    xh: &[u16],
    g: &ConvGeom,
    packed: &PackedBf16,
    bias: Option<&[f32]>,
    act: ConvOutput,
    rounded: bool,
    allow_in_place: bool,
) -> Bf16Out {
    let co = g.c_out;
    assert_eq!(
        packed.depth(),
        g.kc(),
        "bf16 conv: packed weights for another geometry"
    );
    let len = g.pixels() * co;
    // One tile: its im2col rows, the product, each row written by `put(row, values)`.
    let in_place = allow_in_place && InPlace::of(g);
    let tile = |t: usize, rows: usize, put: &mut dyn FnMut(usize, &[f32])| {
        let (pairs, rows_pad) = left_layout(rows, packed);
        let p0 = t * TILE;
        let read_in_place =
            |r0: usize| in_place && r0 + BLOCK <= rows && InPlace::block(g, p0 + r0);
        with_left_buffer(rows_pad * pairs, |a| {
            let halves = as_halves_mut(a);
            let row_len = 2 * pairs;
            // The im2col rows of the blocks that cannot read the input in place.
            for r0 in (0..rows_pad).step_by(BLOCK) {
                if read_in_place(r0) {
                    continue;
                }
                let n = rows.saturating_sub(r0).min(BLOCK);
                fill_cols(
                    xh,
                    g,
                    p0 + r0,
                    n,
                    row_len,
                    0u16,
                    &mut halves[r0 * row_len..],
                );
                halves[(r0 + n) * row_len..(r0 + BLOCK) * row_len].fill(0);
            }
            if !in_place {
                gemm_bf16_words(rows, a, packed, |r, src| put(r, src));
                return;
            }
            let at =
                |r0: usize, q: usize| read_in_place(r0).then(|| InPlace::chunk(xh, g, p0 + r0, q));
            // SAFETY: `InPlace::chunk` points at 32 interior pixels' channels `32 q ..+ 32` of
            // one input row (`InPlace::block` holds), `c_in * 2` bytes apart: each row is 64
            // bytes inside `xh`.
            unsafe {
                gemm_bf16_direct(rows, a, packed, Some((&at, g.c_in * 2)), |r, src| {
                    put(r, src)
                })
            };
        });
    };
    if rounded && co.is_multiple_of(2) {
        let mut out: Vec<u32> = Vec::with_capacity(len / 2);
        out.spare_capacity_mut()[..len / 2]
            .par_chunks_mut(TILE * co / 2)
            .enumerate()
            .for_each(|(t, o)| {
                let rows = 2 * o.len() / co;
                let mut f = Vec::with_capacity(rows * co);
                tile(t, rows, &mut |r, src| {
                    store_row(
                        &mut f.spare_capacity_mut()[r * co..(r + 1) * co],
                        src,
                        bias,
                        act,
                    )
                });
                // SAFETY: `tile` handed every one of the `rows` rows to the closure above,
                // which wrote all `co` values of each.
                unsafe { f.set_len(rows * co) };
                round_into(&f, o);
            });
        // SAFETY: the tiles cover the first `len / 2` words, and `round_into` writes each.
        unsafe { out.set_len(len / 2) };
        return Bf16Out::Rounded(out);
    }
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(TILE * co)
        .enumerate()
        .for_each(|(t, o)| {
            tile(t, o.len() / co, &mut |r, src| {
                store_row(&mut o[r * co..(r + 1) * co], src, bias, act)
            });
        });
    // SAFETY: the tiles cover the first `len` values, and `tile` hands every one of a tile's
    // rows to the closure above, which writes all `co` values of each.
    unsafe { out.set_len(len) };
    Bf16Out::F32(out)
}

/// Rows of the products' left-operand blocks (two AMX tiles of 16).
const BLOCK: usize = 32;

/// A 3 x 3, stride 1, pad 1 convolution whose input channels are a multiple of 32 reads the
/// left operand of a block of 32 output pixels straight from its rounded input, with no im2col
/// copy, when the 32 pixels lie in one output row and away from the image's border: the rows of
/// chunk `q` (32 values of depth, inside one tap since `32 | c_in`) are then 32 consecutive input
/// pixels, `c_in` values apart. The products and their order are those of the im2col path.
struct InPlace;

impl InPlace {
    /// Whether convolutions of geometry `g` can read blocks in place (on this CPU).
    fn of(g: &ConvGeom) -> bool {
        direct_operands()
            && g.k == 3
            && g.stride == 1
            && g.pad == 1
            && g.c_in.is_multiple_of(32)
            && g.ow >= BLOCK + 2
            && g.oh >= 3
    }

    /// Whether the block of output pixels `p ..+ 32` lies in one row, away from the border.
    fn block(g: &ConvGeom, p: usize) -> bool {
        let (oy, ox) = ((p / g.ow) % g.oh, p % g.ow);
        ox >= 1 && ox + BLOCK < g.ow && oy >= 1 && oy + 1 < g.oh
    }

    /// The first row of chunk `q` of the block from output pixel `p`: input pixel
    /// `(oy + ky - 1, ox + kx - 1)` of the chunk's tap, from its channel `32 q mod c_in`.
    fn chunk(xh: &[u16], g: &ConvGeom, p: usize, q: usize) -> *const u32 {
        let (b, oy, ox) = (p / (g.oh * g.ow), (p / g.ow) % g.oh, p % g.ow);
        let (tap, ch) = ((BLOCK * q) / g.c_in, (BLOCK * q) % g.c_in);
        let (ky, kx) = (tap / 3, tap % 3);
        let pixel = (b * g.h + oy + ky - 1) * g.w + ox + kx - 1;
        xh[pixel * g.c_in + ch..].as_ptr().cast()
    }
}

/// Writes one output row: `act(bias + product)` (the sum the f32 path forms by accumulating
/// onto the bias), or `act(product)` without a bias. Compiled for AVX-512 where the CPU has it.
fn store_row(dst: &mut [MaybeUninit<f32>], src: &[f32], bias: Option<&[f32]>, act: ConvOutput) {
    #[inline(always)]
    fn body(dst: &mut [MaybeUninit<f32>], src: &[f32], bias: Option<&[f32]>, act: ConvOutput) {
        match (bias, act) {
            (Some(b), ConvOutput::Relu) => {
                for ((d, s), b) in dst.iter_mut().zip(src).zip(b) {
                    d.write(ConvOutput::Relu.apply(b + s));
                }
            }
            (Some(b), ConvOutput::Plain) => {
                for ((d, s), b) in dst.iter_mut().zip(src).zip(b) {
                    d.write(b + s);
                }
            }
            (None, act) => {
                for (d, s) in dst.iter_mut().zip(src) {
                    d.write(act.apply(*s));
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn wide(dst: &mut [MaybeUninit<f32>], src: &[f32], bias: Option<&[f32]>, act: ConvOutput) {
        body(dst, src, bias, act)
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        unsafe { wide(dst, src, bias, act) };
        return;
    }
    body(dst, src, bias, act)
}

/// `wk (k*k*ci, co)` -> the flipped, transposed kernel `(k*k*co, ci)` of the input gradient.
fn flip_transpose(wk: &[f32], k: usize, ci: usize, co: usize) -> Vec<f32> {
    let mut out = vec![0f32; k * k * co * ci];
    for ky in 0..k {
        for kx in 0..k {
            let src_tap = ((k - 1 - ky) * k + (k - 1 - kx)) * ci;
            let dst_tap = (ky * k + kx) * co;
            for c in 0..ci {
                for o in 0..co {
                    out[(dst_tap + o) * ci + c] = wk[(src_tap + c) * co + o];
                }
            }
        }
    }
    out
}

/// Input gradient of a convolution with geometry `g`, from the output gradient `dy` (NHWC
/// `g.out_dims()`) and the flipped kernel.
fn input_grad(dy: &[f32], g: &ConvGeom, w_flip: &[f32]) -> Vec<f32> {
    input_grad_with(dy, g, Weights::F32(w_flip))
}

/// [`input_grad`] with either precision of the flipped kernel.
fn input_grad_with(dy: &[f32], g: &ConvGeom, w_flip: Weights) -> Vec<f32> {
    // Spatial size of the (dilated) gradient so that a stride-1 conv with padding k-1-pad
    // returns exactly h x w.
    let (hd, wd) = (g.h + 2 * g.pad + 1 - g.k, g.w + 2 * g.pad + 1 - g.k);
    let dilated;
    let d = if g.stride == 1 {
        dy
    } else {
        let co = g.c_out;
        let mut buf = vec![0f32; g.n * hd * wd * co];
        buf.par_chunks_mut(hd * wd * co)
            .zip(dy.par_chunks(g.oh * g.ow * co))
            .for_each(|(dst, src)| {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        let at = ((oy * g.stride) * wd + ox * g.stride) * co;
                        let from = (oy * g.ow + ox) * co;
                        dst[at..at + co].copy_from_slice(&src[from..from + co]);
                    }
                }
            });
        dilated = buf;
        &dilated[..]
    };
    let back = ConvGeom {
        n: g.n,
        h: hd,
        w: wd,
        c_in: g.c_out,
        c_out: g.c_in,
        k: g.k,
        stride: 1,
        pad: g.k - 1 - g.pad,
        oh: g.h,
        ow: g.w,
    };
    forward_with(d, &back, w_flip, None, ConvOutput::Plain)
}

/// Weight gradient `(kc, c_out)` and bias gradient `(c_out,)` from the input `x` and `dy`.
fn weight_grad(x: &[f32], g: &ConvGeom, dy: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let (co, kc) = (g.c_out, g.kc());
    let total = g.pixels();
    let zero = || (vec![0f32; kc * co], vec![0f32; co]);
    (0..total.div_ceil(TILE))
        .into_par_iter()
        .fold(zero, |(mut gw, mut gb), t| {
            let p0 = t * TILE;
            let rows = TILE.min(total - p0);
            let dy_tile = &dy[p0 * co..(p0 + rows) * co];
            // gw (kc x co) += cols^T (kc x rows) @ dy_tile (rows x co)
            if g.pointwise() {
                let lhs = &x[p0 * kc..(p0 + rows) * kc];
                gemm(
                    kc,
                    co,
                    rows,
                    &mut gw,
                    true,
                    Mat::transposed(lhs, kc),
                    Mat::rows(dy_tile, co),
                );
            } else {
                with_cols(rows * kc, |cols| {
                    fill_cols(x, g, p0, rows, kc, 0.0, cols);
                    gemm(
                        kc,
                        co,
                        rows,
                        &mut gw,
                        true,
                        Mat::transposed(cols, kc),
                        Mat::rows(dy_tile, co),
                    );
                });
            }
            for r in dy_tile.chunks_exact(co) {
                for (b, v) in gb.iter_mut().zip(r) {
                    *b += v;
                }
            }
            (gw, gb)
        })
        .reduce(zero, |(mut a, mut ab), (b, bb)| {
            a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
            ab.iter_mut().zip(&bb).for_each(|(x, y)| *x += y);
            (a, ab)
        })
}

/// OIHW weight tensor -> `(k*k*in_c, out_c)` matrix (differentiable: permute + reshape).
pub(super) fn weight_matrix(weight_oihw: &Tensor) -> Result<Tensor> {
    let (co, ci, kh, kw) = weight_oihw.dims4()?;
    weight_oihw
        .permute((2, 3, 1, 0))?
        .contiguous()?
        .reshape((kh * kw * ci, co))
}

/// The constant data of a frozen convolution.
#[derive(Debug, Clone)]
struct FrozenData {
    wk: Vec<f32>,
    w_flip: Vec<f32>,
    /// `wk` and `w_flip` packed for bf16 products, on CPUs that have them.
    bf16: Option<(PackedBf16, PackedBf16)>,
    /// The int8 forward, once an input range was given ([`FrozenConv::with_input_range`]) on a
    /// CPU that has the products.
    int8: Option<Int8Form>,
    bias: Option<Vec<f32>>,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

/// Convolution with constant weights: backward returns only the input gradient.
#[derive(Debug, Clone)]
pub(super) struct FrozenConv(Arc<FrozenData>);

impl FrozenConv {
    /// Prepares the weight matrices of a frozen OIHW weight and optional bias.
    pub(super) fn new(
        weight_oihw: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        let (c_out, c_in, k, _) = weight_oihw.dims4()?;
        let wk = to_vec(&weight_matrix(weight_oihw)?)?;
        let w_flip = flip_transpose(&wk, k, c_in, c_out);
        let bias = bias.map(to_vec).transpose()?;
        let bf16 = bf16_supported().then(|| {
            (
                PackedBf16::new(&wk, k * k * c_in, c_out),
                PackedBf16::new(&w_flip, k * k * c_out, c_in),
            )
        });
        Ok(Self(Arc::new(FrozenData {
            wk,
            w_flip,
            bf16,
            int8: None,
            bias,
            c_in,
            c_out,
            k,
            stride,
            pad,
        })))
    }

    fn geom(&self, x_dims: &[usize]) -> Result<ConvGeom> {
        let d = &self.0;
        let g = ConvGeom::new(x_dims, d.c_out, d.k, d.stride, d.pad)?;
        if g.c_in != d.c_in {
            candle_core::bail!(
                "conv2d: input has {} channels, the layer expects {}",
                g.c_in,
                d.c_in
            )
        }
        Ok(g)
    }

    /// The packed bf16 matrices when this thread asks for bf16 (or for int8, where this
    /// convolution has no int8 form) and the CPU has them.
    fn bf16(&self) -> Option<&(PackedBf16, PackedBf16)> {
        match frozen_precision() {
            FrozenPrecision::Bf16 => self.0.bf16.as_ref(),
            FrozenPrecision::Int8 if self.0.int8.is_none() => self.0.bf16.as_ref(),
            FrozenPrecision::Int8 | FrozenPrecision::F32 => None,
        }
    }

    /// The int8 form when this thread asks for int8 and the convolution has one.
    fn int8(&self) -> Option<&Int8Form> {
        match frozen_precision() {
            FrozenPrecision::Int8 => self.0.int8.as_ref(),
            FrozenPrecision::Bf16 | FrozenPrecision::F32 => None,
        }
    }

    /// The quantisation of this convolution's input, when this thread runs it in int8.
    pub(super) fn int8_input(&self) -> Option<InputQuant> {
        self.int8().map(|f| f.quant)
    }

    /// The int8 forward of an input already quantised with [`Self::int8_input`] (`q`, the
    /// NHWC levels of shape `x_dims`), its output quantised with `out` when given (see
    /// [`Int8Out`]). An error where this thread does not run the convolution in int8.
    pub(super) fn forward_int8_slice(
        &self,
        q: &[u8],
        x_dims: &[usize],
        act: ConvOutput,
        out: Option<InputQuant>,
    ) -> Result<(Int8Out, [usize; 4])> {
        let g = self.geom(x_dims)?;
        let Some(f) = self.int8() else {
            candle_core::bail!("conv2d: quantised input reached a convolution that is not int8")
        };
        if q.len() != g.n * g.h * g.w * g.c_in {
            candle_core::bail!(
                "conv2d: {} levels for an input of shape {x_dims:?}",
                q.len()
            )
        }
        let y = forward_int8(q, &g, f, self.0.bias.as_deref(), act, out);
        Ok((y, g.out_dims()))
    }

    /// This convolution with an int8 forward for inputs in `[lo, hi]` (values outside are
    /// clamped to it), used when the thread asks for [`FrozenPrecision::Int8`]; itself where
    /// the CPU has no int8 products. An error unless `lo <= 0 <= hi` and `lo < hi`.
    pub(super) fn with_input_range(&self, lo: f32, hi: f32) -> Result<Self> {
        let Some(quant) = InputQuant::new(lo, hi) else {
            candle_core::bail!(
                "conv2d: an int8 input range must hold zero and be finite, got [{lo}, {hi}]"
            )
        };
        if !int8_supported() {
            return Ok(self.clone());
        }
        let d = &self.0;
        let packed = PackedI8::new(&d.wk, d.k * d.k * d.c_in, d.c_out);
        let mut data = FrozenData::clone(d);
        data.int8 = Some(Int8Form::new(quant, packed));
        Ok(Self(Arc::new(data)))
    }
}

/// A frozen convolution's int8 forward: how its input is quantised and its packed weights.
#[derive(Debug, Clone)]
struct Int8Form {
    quant: InputQuant,
    packed: PackedI8,
    /// `s t_c` of each output column: the input's step times the column's.
    scale: Vec<f32>,
    /// `z sum_k v_kc` of each output column: what the zero point adds to its integer sum.
    offset: Vec<i32>,
}

impl Int8Form {
    fn new(quant: InputQuant, packed: PackedI8) -> Self {
        let scale = packed.scales().iter().map(|t| t * quant.scale()).collect();
        let zero = i32::from(quant.zero());
        let offset = packed.sums().iter().map(|s| zero * s).collect();
        Self {
            quant,
            packed,
            scale,
            offset,
        }
    }
}

/// An int8 convolution's output: f32, or quantised as it is written with the range of the
/// int8 convolution that reads it next (the levels that one would compute from the f32 values).
pub(super) enum Int8Out {
    F32(Vec<f32>),
    Levels(Vec<u8>),
}

/// The int8 forward of an input already quantised (`q`, the levels of `f.quant`): each tile's
/// im2col rows copied as bytes (the zero point for padding), the exact integer product, and
/// each output row written once as `act(s t_c (sum - z sum_c) + bias)` ([`crate::int8`]), as
/// f32 or, with `out`, quantised with it.
fn forward_int8(
    q: &[u8],
    g: &ConvGeom,
    f: &Int8Form,
    bias: Option<&[f32]>,
    act: ConvOutput,
    out: Option<InputQuant>,
) -> Int8Out {
    let (co, rb, zero) = (g.c_out, f.packed.row_bytes(), f.quant.zero());
    assert_eq!(
        f.packed.depth(),
        g.kc(),
        "int8 conv: packed weights for another geometry"
    );
    let row = Int8Row {
        scale: &f.scale,
        offset: &f.offset,
        bias,
        act,
    };
    // One tile: its im2col rows, the product, each row written by `put(row, sums)`.
    let tile = |t: usize, rows: usize, put: &mut dyn FnMut(usize, &[i32])| {
        let p0 = t * TILE;
        let need = padded_rows(rows) * rb;
        COLS_U8.with(|buf| {
            let mut buf = buf.borrow_mut();
            if buf.len() < need {
                buf.resize(need, 0);
            }
            let a = &mut buf[..need];
            fill_cols(q, g, p0, rows, rb, zero, a);
            a[rows * rb..].fill(zero);
            gemm_i8(rows, a, &f.packed, |r, sums| put(r, sums));
        });
    };
    let len = g.pixels() * co;
    if let Some(next) = out {
        let mut levels = vec![0u8; len];
        levels
            .par_chunks_mut(TILE * co)
            .enumerate()
            .for_each(|(t, o)| {
                let rows = o.len() / co;
                let mut v: Vec<f32> = Vec::with_capacity(rows * co);
                tile(t, rows, &mut |r, sums| {
                    row.store(&mut v.spare_capacity_mut()[r * co..(r + 1) * co], sums)
                });
                // SAFETY: `tile` handed every one of the `rows` rows to the closure above,
                // which wrote all `co` values of each.
                unsafe { v.set_len(rows * co) };
                next.quantize_into(&v, o);
            });
        return Int8Out::Levels(levels);
    }
    let mut y: Vec<f32> = Vec::with_capacity(len);
    y.spare_capacity_mut()[..len]
        .par_chunks_mut(TILE * co)
        .enumerate()
        .for_each(|(t, o)| {
            tile(t, o.len() / co, &mut |r, sums| {
                row.store(&mut o[r * co..(r + 1) * co], sums)
            });
        });
    // SAFETY: the tiles cover the first `len` values, and `tile` hands every one of a tile's
    // rows to the closure above, which writes all `co` values of each.
    unsafe { y.set_len(len) };
    Int8Out::F32(y)
}

/// How [`forward_int8`] turns one row of integer sums into outputs.
struct Int8Row<'a> {
    /// `s t_c` of each column.
    scale: &'a [f32],
    /// `z sum_c` of each column.
    offset: &'a [i32],
    bias: Option<&'a [f32]>,
    act: ConvOutput,
}

impl Int8Row<'_> {
    /// Writes `act(scale (sum - offset) + bias)` of each column. Compiled for AVX-512 where
    /// the CPU has it.
    fn store(&self, dst: &mut [MaybeUninit<f32>], sums: &[i32]) {
        #[inline(always)]
        fn body(r: &Int8Row, dst: &mut [MaybeUninit<f32>], sums: &[i32]) {
            let values = sums
                .iter()
                .zip(r.offset)
                .zip(r.scale)
                .map(|((s, o), t)| (s - o) as f32 * t);
            match r.bias {
                Some(b) => {
                    for ((d, v), b) in dst.iter_mut().zip(values).zip(b) {
                        d.write(r.act.apply(v + b));
                    }
                }
                None => {
                    for (d, v) in dst.iter_mut().zip(values) {
                        d.write(r.act.apply(v));
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        fn wide(r: &Int8Row, dst: &mut [MaybeUninit<f32>], sums: &[i32]) {
            body(r, dst, sums)
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked just above).
            unsafe { wide(self, dst, sums) };
            return;
        }
        body(self, dst, sums)
    }
}

impl FrozenConv {
    /// The forward on raw NHWC data of shape `x_dims`: the output and its shape.
    pub(super) fn forward_slice(
        &self,
        x: &[f32],
        x_dims: &[usize],
    ) -> Result<(Vec<f32>, [usize; 4])> {
        self.forward_slice_then(x, x_dims, ConvOutput::Plain)
    }

    /// [`Self::forward_slice`] with `act` applied to every output value as it is written.
    pub(super) fn forward_slice_then(
        &self,
        x: &[f32],
        x_dims: &[usize],
        act: ConvOutput,
    ) -> Result<(Vec<f32>, [usize; 4])> {
        let g = self.geom(x_dims)?;
        if let Some(f) = self.int8() {
            let levels = f.quant.quantize(x);
            return match forward_int8(&levels, &g, f, self.0.bias.as_deref(), act, None) {
                Int8Out::F32(y) => Ok((y, g.out_dims())),
                Int8Out::Levels(_) => unreachable!("an f32 output was asked for"),
            };
        }
        let wk = match self.bf16() {
            Some((packed, _)) => Weights::Bf16(packed),
            None => Weights::F32(&self.0.wk),
        };
        Ok((
            forward_with(x, &g, wk, self.0.bias.as_deref(), act),
            g.out_dims(),
        ))
    }

    /// An identity of this convolution's constants, the same for every clone of it.
    pub(super) fn id(&self) -> usize {
        Arc::as_ptr(&self.0) as usize
    }

    /// The kernel side, stride and zero padding.
    pub(super) fn geometry(&self) -> (usize, usize, usize) {
        (self.0.k, self.0.stride, self.0.pad)
    }

    /// Whether this thread runs the convolution in bf16, so that it can take its input already
    /// rounded ([`Self::forward_rounded_slice`]).
    pub(super) fn runs_bf16(&self) -> bool {
        self.bf16().is_some()
    }

    /// The bf16 forward of an input already rounded to bf16 (`xh`, the NHWC values of shape
    /// `x_dims` as 16-bit halves), its output rounded too with `rounded` (see [`Bf16Out`]).
    /// An error where this thread does not run the convolution in bf16.
    pub(super) fn forward_rounded_slice(
        &self,
        xh: &[u16],
        x_dims: &[usize],
        act: ConvOutput,
        rounded: bool,
    ) -> Result<(Bf16Out, [usize; 4])> {
        let g = self.geom(x_dims)?;
        let Some((packed, _)) = self.bf16() else {
            candle_core::bail!("conv2d: a bf16 input reached a convolution that runs in f32")
        };
        if xh.len() != g.n * g.h * g.w * g.c_in {
            candle_core::bail!(
                "conv2d: {} bf16 values for an input of shape {x_dims:?}",
                xh.len()
            )
        }
        let y = forward_rounded(xh, &g, packed, self.0.bias.as_deref(), act, rounded, true);
        Ok((y, g.out_dims()))
    }

    /// The input gradient on raw data: `dy` of the output of an input shaped `x_dims`.
    pub(super) fn input_grad_slice(&self, dy: &[f32], x_dims: &[usize]) -> Result<Vec<f32>> {
        let g = self.geom(x_dims)?;
        if dy.len() != g.pixels() * g.c_out {
            candle_core::bail!(
                "conv2d backward: gradient of {} values for an output of shape {:?}",
                dy.len(),
                g.out_dims()
            )
        }
        let w_flip = match self.bf16() {
            Some((_, packed)) => Weights::Bf16(packed),
            None => Weights::F32(&self.0.w_flip),
        };
        Ok(input_grad_with(dy, &g, w_flip))
    }
}

impl CustomOp1 for FrozenConv {
    fn name(&self) -> &'static str {
        "nhwc-frozen-conv2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (y, dims) = self.forward_slice(storage_slice(s, l)?, l.dims())?;
        Ok((CpuStorage::F32(y), Shape::from(dims.to_vec())))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dx = with_slice(grad, |dy| self.input_grad_slice(dy, arg.dims()))??;
        Ok(Some(tensor(dx, arg.dims())?))
    }
}

/// Convolution with trainable weights: arguments `(x, wk)` or `(x, wk, bias)`, where `wk` is
/// [`weight_matrix`] of the OIHW weight.
#[derive(Debug, Clone, Copy)]
pub(super) struct TrainConv {
    pub(super) stride: usize,
    pub(super) pad: usize,
}

impl TrainConv {
    fn geom(&self, x_dims: &[usize], wk_dims: &[usize]) -> Result<ConvGeom> {
        let &[kc, c_out] = wk_dims else {
            candle_core::bail!("conv2d: weight matrix must be 2-D, got {wk_dims:?}")
        };
        let c_in = x_dims.get(3).copied().unwrap_or(0);
        let k = (1..=kc).find(|k| k * k * c_in == kc).unwrap_or(0);
        if k == 0 {
            candle_core::bail!(
                "conv2d: weight matrix {wk_dims:?} does not fit an input with {c_in} channels"
            )
        }
        ConvGeom::new(x_dims, c_out, k, self.stride, self.pad)
    }

    fn fwd(
        &self,
        x: (&CpuStorage, &Layout),
        wk: (&CpuStorage, &Layout),
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.geom(x.1.dims(), wk.1.dims())?;
        let bias = bias.map(|(s, l)| storage_slice(s, l)).transpose()?;
        let y = forward(
            storage_slice(x.0, x.1)?,
            &g,
            storage_slice(wk.0, wk.1)?,
            bias,
        );
        Ok((CpuStorage::F32(y), Shape::from(g.out_dims().to_vec())))
    }

    /// `(dx, dwk, dbias)`.
    fn grads(&self, x: &Tensor, wk: &Tensor, grad: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let g = self.geom(x.dims(), wk.dims())?;
        let grad = grad.contiguous()?;
        let wk_data = to_vec(wk)?;
        let w_flip = flip_transpose(&wk_data, g.k, g.c_in, g.c_out);
        let dx = with_slice(&grad, |dy| input_grad(dy, &g, &w_flip))?;
        let (dw, db) = with_slice(x, |xs| with_slice(&grad, |dy| weight_grad(xs, &g, dy)))??;
        Ok((
            tensor(dx, x.dims())?,
            tensor(dw, wk.dims())?,
            tensor(db, &[g.c_out])?,
        ))
    }
}

impl CustomOp2 for TrainConv {
    fn name(&self) -> &'static str {
        "nhwc-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.fwd((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wk: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.grads(x, wk, grad)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for TrainConv {
    fn name(&self) -> &'static str {
        "nhwc-conv2d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.fwd((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wk: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = self.grads(x, wk, grad)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Blocks read in place give the bits of the im2col path: every geometry the in-place path
    /// takes (with a border, partial tiles, two images), with and without a bias, both outputs.
    #[test]
    fn blocks_read_in_place_give_the_bits_of_im2col() {
        if !direct_operands() {
            eprintln!("no AVX-512 BF16: the in-place path does not run here");
            return;
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for (n, h, w, ci, co) in [(1, 5, 34, 32, 16), (2, 9, 70, 64, 64), (1, 40, 37, 64, 48)] {
            let g = ConvGeom::new(&[n, h, w, ci], co, 3, 1, 1).expect("geometry");
            assert!(InPlace::of(&g));
            let x: Vec<f32> = (0..n * h * w * ci).map(|_| next()).collect();
            let wk: Vec<f32> = (0..9 * ci * co).map(|_| next() * 0.2).collect();
            let bias: Vec<f32> = (0..co).map(|_| next()).collect();
            let packed = PackedBf16::new(&wk, 9 * ci, co);
            let words = round_to_words(&x);
            let xh = &as_halves(&words)[..x.len()];
            for b in [None, Some(bias.as_slice())] {
                for rounded in [false, true] {
                    let run = |allow| match forward_rounded(
                        xh,
                        &g,
                        &packed,
                        b,
                        ConvOutput::Relu,
                        rounded,
                        allow,
                    ) {
                        Bf16Out::F32(v) => v.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        Bf16Out::Rounded(v) => v,
                    };
                    assert_eq!(run(true), run(false), "{n}x{h}x{w}x{ci} -> {co}");
                }
            }
        }
    }
}
