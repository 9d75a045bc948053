//! bf16 matrix products for the frozen convolutions (AMX tiles, else AVX-512 BF16 dot products; f32 in and out, f32 accumulation) and the switch that turns them on.
//!
//! A product `out (rows x n) = a (rows x k) @ b (k x n)` rounds `a` and `b` to bf16 (round to
//! nearest even) and accumulates in f32, as PyTorch's bf16 autocast does on this CPU. `b` is a
//! constant (a frozen weight matrix), packed once: `k` is padded to a multiple of 32, `n` to a
//! multiple of 16, and word `[j][c]` of a column panel holds `(b[2j][c], b[2j+1][c])` as two bf16
//! halves of one `u32` (low half the even row). That is the operand layout of both `vdpbf16ps` and
//! AMX's `tdpbf16ps` (a 16-row B tile is 16 pairs of rows by 16 columns). `a` is rounded into a
//! per-thread buffer whose row `r` word `j` holds `(a[r][2j], a[r][2j+1])` (an AMX A tile is 16
//! such rows of 16 words), with rows padded to a multiple of 32.
//!
//! AMX needs the kernel's permission for its tile state, asked once per process
//! (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`); where it is refused or absent, the
//! AVX-512 BF16 kernel runs (about the f32 speed on this CPU: one `vdpbf16ps` per cycle does the
//! work of two f32 FMAs, which issue two per cycle).

use std::cell::{Cell, RefCell};
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU8, Ordering};

/// Environment variable that, set to `1`, makes frozen convolutions compute in bf16.
pub const FROZEN_BF16_ENV: &str = "SPACER_FROZEN_BF16";

/// Precision of the frozen convolutions (the autoencoder's): the trainable layers always run
/// in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrozenPrecision {
    /// f32 products (the default; equal to stock candle within 1e-4).
    #[default]
    F32,
    /// bf16 products with f32 accumulation on CPUs with AVX-512 BF16; f32 elsewhere.
    Bf16,
    /// int8 products (exact 32-bit sums, `crate::int8`) for the convolutions that have an
    /// input range and a depth that is a multiple of four, on CPUs with AVX-512 VNNI; every
    /// other frozen convolution as [`Self::Bf16`].
    Int8,
}

const UNSET: u8 = 0;
const F32: u8 = 1;
const BF16: u8 = 2;
const INT8: u8 = 3;

static PRECISION: AtomicU8 = AtomicU8::new(UNSET);

thread_local! {
    static OVERRIDE: Cell<u8> = const { Cell::new(UNSET) };
    /// Per-thread bf16 row buffer of the left operand.
    static A_BF16: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
    /// Per-thread f32 result tile (rows padded to the micro-kernel height, columns to 16).
    static C_TILE: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

fn code(p: FrozenPrecision) -> u8 {
    match p {
        FrozenPrecision::F32 => F32,
        FrozenPrecision::Bf16 => BF16,
        FrozenPrecision::Int8 => INT8,
    }
}

/// The precision frozen convolutions use on this thread: a [`with_frozen_precision`]
/// override, else the last [`set_frozen_precision`], else `Bf16` when `SPACER_FROZEN_BF16=1`,
/// else `F32`.
pub fn frozen_precision() -> FrozenPrecision {
    let from = |c: u8| match c {
        F32 => Some(FrozenPrecision::F32),
        BF16 => Some(FrozenPrecision::Bf16),
        INT8 => Some(FrozenPrecision::Int8),
        _ => None,
    };
    if let Some(p) = from(OVERRIDE.with(Cell::get)) {
        return p;
    }
    if let Some(p) = from(PRECISION.load(Ordering::Relaxed)) {
        return p;
    }
    let bf16 = std::env::var(FROZEN_BF16_ENV).is_ok_and(|v| v == "1");
    let c = if bf16 { BF16 } else { F32 };
    let _ = PRECISION.compare_exchange(UNSET, c, Ordering::Relaxed, Ordering::Relaxed);
    frozen_precision()
}

/// The precision inference runs the frozen layers in: `choice` when given, else
/// `SPACER_FROZEN_BF16` (`1`: bf16, `0`: f32), else int8 where the CPU has AVX-512 VNNI (the
/// encoder's convolutions in int8, about 1.4x faster than bf16 for the whole costmap, with the
/// validation costmaps within 0.0005 MAE: `docs/KERNELS.md`, "int8 at inference"), else bf16
/// where it has the AVX-512 BF16 dot product (the taef2 encoder about 4x faster than f32, and
/// the costmaps move by well under the evaluation's resolution: "bf16 at inference"), else
/// f32. Training does not use this: its config's `frozen_precision` (default f32) decides.
pub fn inference_precision(choice: Option<FrozenPrecision>) -> FrozenPrecision {
    if let Some(p) = choice {
        return p;
    }
    match std::env::var(FROZEN_BF16_ENV).as_deref() {
        Ok("1") => FrozenPrecision::Bf16,
        Ok("0") => FrozenPrecision::F32,
        _ if crate::int8::int8_supported() => FrozenPrecision::Int8,
        _ if bf16_supported() => FrozenPrecision::Bf16,
        _ => FrozenPrecision::F32,
    }
}

/// Selects the frozen convolutions' precision for the whole process from now on.
pub fn set_frozen_precision(p: FrozenPrecision) {
    PRECISION.store(code(p), Ordering::Relaxed);
}

struct Restore(u8);

impl Drop for Restore {
    fn drop(&mut self) {
        OVERRIDE.with(|o| o.set(self.0));
    }
}

/// Runs `f` with frozen convolutions in precision `p` on this thread (they dispatch on the
/// calling thread, so tests and benches can time both side by side).
pub fn with_frozen_precision<R>(p: FrozenPrecision, f: impl FnOnce() -> R) -> R {
    let _restore = Restore(OVERRIDE.with(|o| o.replace(code(p))));
    f()
}

/// Whether this CPU has the AVX-512 BF16 dot product (else the bf16 precision runs in f32).
pub fn bf16_supported() -> bool {
    avx512_bf16()
}

fn avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `x` rounded to bf16 (round to nearest, ties to even; NaN stays NaN), as its 16 bits.
pub(super) fn bf16_bits(x: f32) -> u16 {
    if x.is_nan() {
        return 0x7fc0;
    }
    let b = x.to_bits();
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// The f32 value of bf16 bits.
#[cfg(test)]
fn bf16_value(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

/// Columns per panel of the packed right operand: two 16-lane vectors, or two AMX tiles.
const PANEL: usize = 32;
/// Rows of the AVX-512 micro-kernel.
const MR: usize = 8;
/// Row padding of the left operand: two AMX tiles of 16 rows.
const ROW_PAD: usize = 32;
/// Pair padding of both operands: one AMX tile row holds 16 pairs.
const PAIR_PAD: usize = 16;

/// Whether AMX bf16 tiles are available and this process may use them (asked once).
fn amx_enabled() -> bool {
    static ENABLED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ENABLED.get_or_init(|| {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            avx512_bf16() && amx::request_permission()
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        {
            false
        }
    })
}

/// A constant `(k, n)` f32 matrix rounded to bf16 and packed for [`gemm_bf16`].
#[derive(Debug, Clone)]
pub(super) struct PackedBf16 {
    /// Panels of `PANEL` columns (the last one `n_pad % PANEL` wide when that is 16), each
    /// `pairs x width` words, concatenated.
    words: Vec<u32>,
    k: usize,
    /// Row pairs, padded to a multiple of [`PAIR_PAD`].
    pairs: usize,
    n: usize,
    n_pad: usize,
}

impl PackedBf16 {
    /// Rows `k` of the matrix packed (before padding).
    pub(super) fn depth(&self) -> usize {
        self.k
    }

    /// Packs the row-major `(k, n)` matrix `b`.
    pub(super) fn new(b: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(b.len(), k * n, "PackedBf16: matrix size");
        let pairs = k.div_ceil(2 * PAIR_PAD) * PAIR_PAD;
        let n_pad = n.div_ceil(16) * 16;
        let at = |r: usize, c: usize| {
            if r < k && c < n {
                u32::from(bf16_bits(b[r * n + c]))
            } else {
                0
            }
        };
        let mut words = Vec::with_capacity(pairs * n_pad);
        let mut c0 = 0;
        while c0 < n_pad {
            let width = PANEL.min(n_pad - c0);
            for j in 0..pairs {
                for c in c0..c0 + width {
                    words.push(at(2 * j, c) | (at(2 * j + 1, c) << 16));
                }
            }
            c0 += width;
        }
        Self {
            words,
            k,
            pairs,
            n,
            n_pad,
        }
    }
}

#[cfg(test)]
/// Rounds the row-major `(rows, k)` f32 matrix `a` into `dst`, `pairs` words per row (zeros past
/// `k`), then zero rows up to `rows_pad`.
fn round_rows(a: &[f32], rows: usize, k: usize, pairs: usize, rows_pad: usize, dst: &mut [u32]) {
    let used = k.div_ceil(2);
    for r in 0..rows {
        let src = &a[r * k..(r + 1) * k];
        let out = &mut dst[r * pairs..(r + 1) * pairs];
        round_row(src, &mut out[..used]);
        out[used..].fill(0);
    }
    dst[rows * pairs..rows_pad * pairs].fill(0);
}

fn round_row(src: &[f32], out: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if bf16_supported() {
        // SAFETY: the CPU has AVX-512F and AVX-512 BF16 (checked just above).
        unsafe { avx512::round_row(src, out) };
        return;
    }
    round_row_scalar(src, out);
}

fn round_row_scalar(src: &[f32], out: &mut [u32]) {
    for (j, w) in out.iter_mut().enumerate() {
        let lo = u32::from(bf16_bits(src[2 * j]));
        let hi = src.get(2 * j + 1).map_or(0, |&v| u32::from(bf16_bits(v)));
        *w = lo | (hi << 16);
    }
}

/// `x` rounded to bf16, element `i` in half `i % 2` (low first) of word `i / 2`: byte for byte a
/// `[u16]` of the rounded values ([`as_halves`]), so convolutions round their input once rather
/// than once per im2col copy. In parallel, with the SIMD rounding where the CPU has it.
pub(super) fn round_to_words(x: &[f32]) -> Vec<u32> {
    use rayon::prelude::*;
    /// Floats per parallel chunk (even, so that chunks start on a word).
    const CHUNK: usize = 1 << 14;
    let len = x.len().div_ceil(2);
    let mut words = Vec::with_capacity(len);
    words.spare_capacity_mut()[..len]
        .par_chunks_mut(CHUNK / 2)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(w, src)| round_into(src, w));
    // SAFETY: the chunks cover the first `len` words, and `round_into` writes each.
    unsafe { words.set_len(len) };
    words
}

/// Rounds `src` into the `ceil(src.len() / 2)` words of `out`, writing every one of them.
pub(super) fn round_into(src: &[f32], out: &mut [MaybeUninit<u32>]) {
    // Zeroed here, where the words are in cache, rather than in a pass over a whole allocation
    // before it.
    out.iter_mut().for_each(|v| {
        v.write(0);
    });
    // SAFETY: every word of `out` was written just above.
    round_row(src, unsafe { out.assume_init_mut() });
}

/// The bf16 halves of `words` as a slice of 16-bit values (twice as many).
pub(super) fn as_halves(words: &[u32]) -> &[u16] {
    bytemuck::cast_slice(words)
}

/// [`as_halves`] for writing.
pub(super) fn as_halves_mut(words: &mut [u32]) -> &mut [u16] {
    bytemuck::cast_slice_mut(words)
}

/// The layout of the left operand [`gemm_bf16_words`] takes for `rows` rows against `b`:
/// `(pairs per row, padded rows)`, so `pairs * rows_pad` words in all.
pub(super) fn left_layout(rows: usize, b: &PackedBf16) -> (usize, usize) {
    (b.pairs, rows.div_ceil(ROW_PAD) * ROW_PAD)
}

/// Runs `f` on this thread's left-operand buffer of at least `len` words (contents left from
/// earlier calls: `f` must write every word it uses). `f` must not re-enter rayon.
pub(super) fn with_left_buffer<R>(len: usize, f: impl FnOnce(&mut [u32]) -> R) -> R {
    A_BF16.with(|abuf| {
        let mut abuf = abuf.borrow_mut();
        if abuf.len() < len {
            abuf.resize(len, 0);
        }
        f(&mut abuf[..len])
    })
}

/// `out (rows x n)` = (or `+=` with `accumulate`) `a (rows x k) @ b`, `a` row-major f32, in
/// bf16 with f32 accumulation (the reference the tests hold [`gemm_bf16_words`] to; the
/// convolutions round their input once and call that directly). Single-threaded (callers split rows over rayon). Needs
/// [`bf16_supported`]; panics otherwise or on mismatched sizes (internal callers check both).
#[cfg(test)]
pub(super) fn gemm_bf16(rows: usize, a: &[f32], b: &PackedBf16, out: &mut [f32], accumulate: bool) {
    assert!(
        a.len() >= rows * b.k && out.len() >= rows * b.n,
        "gemm_bf16: operand sizes"
    );
    let (pairs, rows_pad) = left_layout(rows, b);
    with_left_buffer(rows_pad * pairs, |abuf| {
        round_rows(a, rows, b.k, pairs, rows_pad, abuf);
        gemm_bf16_words(rows, abuf, b, |r, src| {
            let dst = &mut out[r * b.n..(r + 1) * b.n];
            if accumulate {
                dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
            } else {
                dst.copy_from_slice(src);
            }
        });
    });
}

/// `a (rows x k) @ b` with the left operand already rounded: `a` holds
/// [`left_layout`]`(rows, b)`, row `r` word `j` = `(a[r][2j], a[r][2j + 1])`, zeros past `k`
/// and in the padding rows. Each of the `rows` product rows (`b`'s `n` columns) is handed to
/// `store(r, row)` once, so that callers write it where and how they need it (a bias, an
/// activation) in one pass.
pub(super) fn gemm_bf16_words(
    rows: usize,
    a: &[u32],
    b: &PackedBf16,
    store: impl FnMut(usize, &[f32]),
) {
    // SAFETY: no block reads anywhere but `a`.
    unsafe { gemm_bf16_direct(rows, a, b, None, store) }
}

/// Whether the products may read some of their left operand straight from memory
/// ([`gemm_bf16_direct`]): both kernels can (AMX tiles and AVX-512 BF16).
pub(super) fn direct_operands() -> bool {
    bf16_supported()
}

/// Left-operand blocks read in place: `(at, stride)`, where `at(r0, q)` is `Some(first row)`
/// for each chunk `q` (pairs `16 q ..+ 16`) of a 32-row block `r0` read in place, whose 32 rows
/// are `stride` bytes apart, and `None` for a block read from `a`.
pub(super) type Direct<'a> = (&'a dyn Fn(usize, usize) -> Option<*const u32>, usize);

/// [`gemm_bf16_words`], with the 32-row blocks `direct` names read in place rather than from
/// `a` (their rows of `a` are never read). Only where [`direct_operands`] holds.
///
/// # Safety
/// For every block `direct` names and every chunk of it, the 32 rows from `at(r0, q)`,
/// `stride` bytes apart, must each be 64 readable bytes (16 words).
pub(super) unsafe fn gemm_bf16_direct(
    rows: usize,
    a: &[u32],
    b: &PackedBf16,
    direct: Option<Direct>,
    mut store: impl FnMut(usize, &[f32]),
) {
    assert!(bf16_supported(), "gemm_bf16 needs AVX-512 BF16");
    let (pairs, rows_pad) = left_layout(rows, b);
    assert!(
        a.len() >= rows_pad * pairs,
        "gemm_bf16_words: operand sizes"
    );
    C_TILE.with(|cbuf| {
        let mut cbuf = cbuf.borrow_mut();
        if cbuf.len() < rows_pad * b.n_pad {
            cbuf.resize(rows_pad * b.n_pad, 0.0);
        }
        let c = &mut cbuf[..rows_pad * b.n_pad];
        let a = &a[..rows_pad * pairs];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F and BF16 are present (asserted above), and AMX is used only once
        // the kernel granted it; `a` holds `rows_pad` (a multiple of 32) rows of `pairs` (a
        // multiple of 16) words, every panel of `b.words` holds `pairs` rows of its width,
        // and `c` holds `rows_pad` rows of `n_pad` floats: the kernels read and write only
        // inside these (see `avx512::panels` and `amx::panels`).
        unsafe {
            match direct {
                Some((at, stride)) if amx_enabled() => {
                    // SAFETY: in-place blocks by the caller's contract, the others inside `a`.
                    let lda = pairs * 4;
                    amx::panels_at(pairs, rows_pad, b, c, |r0, j| match at(r0, j / 16) {
                        Some(p) => (p, p.cast::<u8>().add(16 * stride).cast(), stride),
                        None => (
                            a[r0 * pairs + j..].as_ptr(),
                            a[(r0 + 16) * pairs + j..].as_ptr(),
                            lda,
                        ),
                    });
                }
                Some((at, stride)) => {
                    // Each 8-row group's chunk of 16 pairs: in place (the rows of its 32-row
                    // block from the group's first, `stride / 4` words apart) or from `a`.
                    // (`at` is asked once per block and chunk.)
                    let chunks = pairs / PAIR_PAD;
                    let groups = ROW_PAD / MR;
                    let mut rows_at = vec![(std::ptr::null(), 0); rows_pad / MR * chunks];
                    for r0 in (0..rows_pad).step_by(ROW_PAD) {
                        for q in 0..chunks {
                            let block = at(r0, q);
                            for m in 0..groups {
                                let r = r0 + m * MR;
                                rows_at[(r / MR) * chunks + q] = match block {
                                    // SAFETY: the block's 32 rows are readable (the caller's
                                    // contract), and rows `r - r0 ..+ MR` of them are read.
                                    Some(p) => (p.add((r - r0) * (stride / 4)), stride / 4),
                                    None => (a[r * pairs + PAIR_PAD * q..].as_ptr(), pairs),
                                };
                            }
                        }
                    }
                    avx512::panels_at(&rows_at, chunks, rows_pad, b, c)
                }
                None if amx_enabled() => amx::panels(a, pairs, rows_pad, b, c),
                None => avx512::panels(a, pairs, rows_pad, b, c),
            }
        };
        for r in 0..rows {
            store(r, &c[r * b.n_pad..r * b.n_pad + b.n]);
        }
    });
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{PackedBf16, MR, PAIR_PAD, PANEL};

    /// Rounds `src` into bf16 pairs, 32 floats per conversion.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn round_row(src: &[f32], out: &mut [u32]) {
        let full = src.len() / 32;
        for i in 0..full {
            // SAFETY: `32 * i + 32 <= src.len()` and `16 * i + 16 <= out.len()` (out holds
            // `ceil(len / 2)` words); unaligned loads and stores.
            unsafe {
                let lo = _mm512_loadu_ps(src.as_ptr().add(32 * i));
                let hi = _mm512_loadu_ps(src.as_ptr().add(32 * i + 16));
                let h: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_storeu_si512(out.as_mut_ptr().add(16 * i).cast(), h);
            }
        }
        super::round_row_scalar(&src[32 * full..], &mut out[16 * full..]);
    }

    /// All panels of `b` against all `rows_pad` rows of `a` (`pairs` words per row) into `c`
    /// (`rows_pad x b.n_pad`, overwritten).
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512 BF16; `a.len() >= rows_pad * pairs` with
    /// `rows_pad % MR == 0`, `c.len() >= rows_pad * b.n_pad`, and `pairs == b.pairs`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn panels(
        a: &[u32],
        pairs: usize,
        rows_pad: usize,
        b: &PackedBf16,
        c: &mut [f32],
    ) {
        debug_assert!(a.len() >= rows_pad * pairs && pairs.is_multiple_of(PAIR_PAD));
        let chunks = pairs / PAIR_PAD;
        let rows_at: Vec<(*const u32, usize)> = (0..rows_pad / MR)
            .flat_map(|g| (0..chunks).map(move |q| (g, q)))
            .map(|(g, q)| (a[g * MR * pairs + PAIR_PAD * q..].as_ptr(), pairs))
            .collect();
        // SAFETY: every group's chunk lies inside `a` (MR rows of `pairs` words from row
        // `g * MR`); the rest is forwarded.
        unsafe { panels_at(&rows_at, chunks, rows_pad, b, c) }
    }

    /// [`panels`] with the left operand wherever `rows_at` says: entry `g * chunks + q` is
    /// the first word of pairs `16 q ..+ 16` of row `g * MR` and the words between
    /// consecutive rows (`pairs` for a row-major matrix; a convolution reading its input in
    /// place passes its pixels' `c_in / 2`).
    ///
    /// # Safety
    /// AVX-512F and BF16; `rows_at` holds `rows_pad / MR * chunks` entries, each valid for
    /// MR rows of 16 words its stride apart, `chunks == b.pairs / 16`, `rows_pad % MR == 0`
    /// and `c.len() >= rows_pad * b.n_pad`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn panels_at(
        rows_at: &[(*const u32, usize)],
        chunks: usize,
        rows_pad: usize,
        b: &PackedBf16,
        c: &mut [f32],
    ) {
        let pairs = chunks * PAIR_PAD;
        debug_assert!(pairs == b.pairs && rows_at.len() == rows_pad / MR * chunks);
        debug_assert!(c.len() >= rows_pad * b.n_pad);
        let mut c0 = 0;
        let mut off = 0;
        while c0 < b.n_pad {
            let width = PANEL.min(b.n_pad - c0);
            let panel = &b.words[off..off + pairs * width];
            for (g, group) in rows_at.chunks_exact(chunks).enumerate() {
                let c_at = g * MR * b.n_pad + c0;
                // SAFETY: `group` holds this group's chunks (valid by the contract), `panel`
                // `pairs` rows of `width` words, and rows `g MR ..+ MR` of `c` have columns
                // `c0..c0 + width` inside `n_pad`; the features are enabled on this function.
                unsafe {
                    if width == PANEL {
                        tile::<2>(group, panel, c.as_mut_ptr().add(c_at), b.n_pad);
                    } else {
                        tile::<1>(group, panel, c.as_mut_ptr().add(c_at), b.n_pad);
                    }
                }
            }
            off += pairs * width;
            c0 += width;
        }
    }

    /// One `MR x 16V` tile: `c[r][..] = sum_j a[r][j] . panel[j][..]`, row `r`'s pairs
    /// `16 q ..+ 16` at `group[q].0 + r * group[q].1`.
    ///
    /// # Safety
    /// AVX-512F and BF16; each entry of `group` valid for MR rows of 16 words its stride
    /// apart, `panel` holding `16 * group.len() * 16V` words, and `c` pointing at `MR` rows
    /// of at least `16V` writable floats, `ldc` apart.
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[inline]
    unsafe fn tile<const V: usize>(
        group: &[(*const u32, usize)],
        panel: &[u32],
        c: *mut f32,
        ldc: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; MR];
        let bp = panel.as_ptr();
        for (q, &(ap, lda)) in group.iter().enumerate() {
            for jj in 0..PAIR_PAD {
                let j = PAIR_PAD * q + jj;
                // SAFETY: `j < pairs`, so `bp + j*16V + 16v` is inside the panel, and
                // `ap + r*lda + jj` inside the chunk's rows by the contract.
                unsafe {
                    let mut bv = [_mm512_setzero_si512(); V];
                    for (v, slot) in bv.iter_mut().enumerate() {
                        *slot = _mm512_loadu_si512(bp.add(j * 16 * V + 16 * v).cast());
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let av = _mm512_set1_epi32(*ap.add(r * lda + jj) as i32);
                        for (v, slot) in row.iter_mut().enumerate() {
                            // The bf16 vector types are plain 512-bit vectors: a transmute
                            // only reinterprets the bits.
                            *slot = _mm512_dpbf16_ps(
                                *slot,
                                std::mem::transmute::<__m512i, __m512bh>(av),
                                std::mem::transmute::<__m512i, __m512bh>(bv[v]),
                            );
                        }
                    }
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, slot) in row.iter().enumerate() {
                // SAFETY: row `r < MR` of `c` has `16V` writable floats from column 0.
                unsafe { _mm512_storeu_ps(c.add(r * ldc + 16 * v), *slot) };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod amx {
    use std::arch::asm;

    use super::{PackedBf16, PANEL, ROW_PAD};

    /// Asks Linux for this process's permission to use the AMX tile data state.
    #[cfg(target_os = "linux")]
    pub(super) fn request_permission() -> bool {
        // CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE.
        let leaf = std::arch::x86_64::__cpuid_count(7, 0);
        if leaf.edx & (1 << 22) == 0 || leaf.edx & (1 << 24) == 0 {
            return false;
        }
        const SYS_ARCH_PRCTL: i64 = 158;
        const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
        const XFEATURE_XTILEDATA: i64 = 18;
        let ret: i64;
        // SAFETY: `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` only changes which
        // register state the kernel lets this process use; it reads and writes no memory. The
        // `syscall` instruction clobbers rcx and r11, declared here.
        unsafe {
            asm!(
                "syscall",
                inlateout("rax") SYS_ARCH_PRCTL => ret,
                in("rdi") ARCH_REQ_XCOMP_PERM,
                in("rsi") XFEATURE_XTILEDATA,
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack),
            );
        }
        ret == 0
    }

    /// The tile configuration: palette 1, eight tiles of 16 rows by 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: TileConfig = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// [`super::avx512::panels`] with AMX tiles: blocks of 32 rows by one panel, four (or two)
    /// 16 x 16 f32 accumulator tiles, 32 products per tile instruction.
    ///
    /// # Safety
    /// AMX-TILE and AMX-BF16 present and permitted; `a.len() >= rows_pad * pairs` with
    /// `rows_pad % 32 == 0`, `pairs % 16 == 0`, `pairs == b.pairs`, and
    /// `c.len() >= rows_pad * b.n_pad`.
    pub(super) unsafe fn panels(
        a: &[u32],
        pairs: usize,
        rows_pad: usize,
        b: &PackedBf16,
        c: &mut [f32],
    ) {
        debug_assert!(a.len() >= rows_pad * pairs);
        let lda = pairs * 4;
        // SAFETY: forwarded; each block's rows lie inside `a` (rows_pad x pairs words).
        unsafe {
            panels_at(pairs, rows_pad, b, c, |r0, j| {
                (
                    a[r0 * pairs + j..].as_ptr(),
                    a[(r0 + 16) * pairs + j..].as_ptr(),
                    lda,
                )
            })
        }
    }

    /// [`panels`] with each 32-row block's left operand wherever `at(r0, j)` says: the first
    /// words of pair `j` (a multiple of 16) of rows `r0` and `r0 + 16`, and the bytes between
    /// consecutive rows (`pairs * 4` for a row-major matrix; a convolution reading its input
    /// directly passes pixels `c_in * 2` bytes apart).
    ///
    /// # Safety
    /// As [`panels`], with `a` replaced by: for every block `r0` (a multiple of 32 below
    /// `rows_pad`) and `j` (a multiple of 16 below `pairs`), both pointers of `at(r0, j)` valid
    /// for 16 reads of 64 bytes, the returned stride apart.
    pub(super) unsafe fn panels_at(
        pairs: usize,
        rows_pad: usize,
        b: &PackedBf16,
        c: &mut [f32],
        at: impl Fn(usize, usize) -> (*const u32, *const u32, usize),
    ) {
        debug_assert!(
            rows_pad.is_multiple_of(ROW_PAD) && pairs.is_multiple_of(16) && pairs == b.pairs
        );
        debug_assert!(c.len() >= rows_pad * b.n_pad);
        // SAFETY: CONFIG is a valid 64-byte palette-1 configuration; loading it only sets this
        // thread's tile shapes.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack, readonly)) };
        let ldc = b.n_pad * 4;
        let (mut c0, mut off) = (0, 0);
        while c0 < b.n_pad {
            let width = PANEL.min(b.n_pad - c0);
            let ldb = width * 4;
            for r0 in (0..rows_pad).step_by(ROW_PAD) {
                let cp = c[r0 * b.n_pad + c0..].as_mut_ptr();
                let bp = b.words[off..].as_ptr();
                // SAFETY (all tile loads and stores below): an A tile reads 16 rows of 64 bytes
                // `lda` apart from a pointer of `at(r0, j)`, valid by the caller's contract; a
                // B tile reads 16 panel rows of 64 bytes (16 words at
                // column 0 or 16 of a `width`-word row) from pair j, inside the panel's
                // pairs x width words; a C tile writes 16 rows of 16 floats at column c0 or
                // c0 + 16 < n_pad, `ldc` apart, from row r0 or r0 + 16 < rows_pad.
                unsafe {
                    if width == PANEL {
                        asm!(
                            "tilezero tmm0",
                            "tilezero tmm1",
                            "tilezero tmm2",
                            "tilezero tmm3",
                            options(nostack, nomem)
                        );
                    } else {
                        asm!("tilezero tmm0", "tilezero tmm2", options(nostack, nomem));
                    }
                    for j in (0..pairs).step_by(16) {
                        let (pa0, pa1, lda) = at(r0, j);
                        let pb0 = bp.add(j * width);
                        if width == PANEL {
                            asm!(
                                "tileloadd tmm4, [{a0} + {lda}*1]",
                                "tileloadd tmm5, [{a1} + {lda}*1]",
                                "tileloadd tmm6, [{b0} + {ldb}*1]",
                                "tileloadd tmm7, [{b1} + {ldb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm1, tmm4, tmm7",
                                "tdpbf16ps tmm2, tmm5, tmm6",
                                "tdpbf16ps tmm3, tmm5, tmm7",
                                a0 = in(reg) pa0,
                                a1 = in(reg) pa1,
                                b0 = in(reg) pb0,
                                b1 = in(reg) pb0.add(16),
                                lda = in(reg) lda,
                                ldb = in(reg) ldb,
                                options(nostack, readonly),
                            );
                        } else {
                            asm!(
                                "tileloadd tmm4, [{a0} + {lda}*1]",
                                "tileloadd tmm5, [{a1} + {lda}*1]",
                                "tileloadd tmm6, [{b0} + {ldb}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm2, tmm5, tmm6",
                                a0 = in(reg) pa0,
                                a1 = in(reg) pa1,
                                b0 = in(reg) pb0,
                                lda = in(reg) lda,
                                ldb = in(reg) ldb,
                                options(nostack, readonly),
                            );
                        }
                    }
                    let c1 = cp.add(16 * b.n_pad);
                    if width == PANEL {
                        asm!(
                            "tilestored [{c00} + {ldc}*1], tmm0",
                            "tilestored [{c01} + {ldc}*1], tmm1",
                            "tilestored [{c10} + {ldc}*1], tmm2",
                            "tilestored [{c11} + {ldc}*1], tmm3",
                            c00 = in(reg) cp,
                            c01 = in(reg) cp.add(16),
                            c10 = in(reg) c1,
                            c11 = in(reg) c1.add(16),
                            ldc = in(reg) ldc,
                            options(nostack),
                        );
                    } else {
                        asm!(
                            "tilestored [{c00} + {ldc}*1], tmm0",
                            "tilestored [{c10} + {ldc}*1], tmm2",
                            c00 = in(reg) cp,
                            c10 = in(reg) c1,
                            ldc = in(reg) ldc,
                            options(nostack),
                        );
                    }
                }
            }
            off += pairs * width;
            c0 += width;
        }
        // SAFETY: returns this thread's tile state to its initial (unused) state.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even() {
        // 1 + 2^-8 lies halfway between two bf16 values; ties go to the even one (1.0).
        assert_eq!(bf16_value(bf16_bits(1.0 + 1.0 / 256.0)), 1.0);
        // 1 + 3 * 2^-8 lies halfway between 1 + 2^-7 (odd) and 1 + 2^-6 (even).
        assert_eq!(bf16_value(bf16_bits(1.0 + 3.0 / 256.0)), 1.0 + 1.0 / 64.0);
        assert_eq!(bf16_value(bf16_bits(-2.5)), -2.5);
        assert!(bf16_value(bf16_bits(f32::NAN)).is_nan());
    }

    #[test]
    fn simd_rounding_equals_scalar_rounding() {
        if !bf16_supported() {
            return;
        }
        let src: Vec<f32> = (0..75).map(|i| ((i as f32) * 0.7311).sin() * 3.1).collect();
        let mut simd = vec![0u32; 38];
        let mut scalar = vec![0u32; 38];
        round_row(&src, &mut simd);
        round_row_scalar(&src, &mut scalar);
        assert_eq!(simd, scalar);
    }

    #[test]
    fn products_equal_f64_products_of_the_rounded_operands() {
        if !bf16_supported() {
            eprintln!("no AVX-512 BF16 on this CPU: skipped");
            return;
        }
        // Odd k, n neither a multiple of 16 nor of 32, rows not a multiple of the kernel height.
        eprintln!("AMX tiles: {}", amx_enabled());
        for (rows, k, n) in [
            (13, 9, 3),
            (8, 64, 32),
            (21, 75, 48),
            (3, 576, 64),
            (256, 576, 64),
            (40, 27, 16),
        ] {
            let a: Vec<f32> = (0..rows * k).map(|i| ((i as f32) * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i as f32) * 0.11).cos()).collect();
            let packed = PackedBf16::new(&b, k, n);
            let mut out = vec![1.0f32; rows * n];
            gemm_bf16(rows, &a, &packed, &mut out, true);
            // The AVX-512 kernel alone (the AMX one, where present, ran above).
            let rows_pad = rows.div_ceil(ROW_PAD) * ROW_PAD;
            let mut abuf = vec![0u32; rows_pad * packed.pairs];
            round_rows(&a, rows, k, packed.pairs, rows_pad, &mut abuf);
            let mut c = vec![0f32; rows_pad * packed.n_pad];
            // SAFETY: AVX-512 BF16 is present (checked above) and the buffers have the sizes
            // `panels` asks for.
            unsafe { avx512::panels(&abuf, packed.pairs, rows_pad, &packed, &mut c) };
            for r in 0..rows {
                for col in 0..n {
                    let got = c[r * packed.n_pad + col] + 1.0;
                    assert!(
                        (got - out[r * n + col]).abs() < 1e-4 * (1.0 + got.abs()),
                        "avx512 [{r}][{col}]"
                    );
                }
            }
            for r in 0..rows {
                for c in 0..n {
                    let want: f64 = (0..k)
                        .map(|i| {
                            f64::from(bf16_value(bf16_bits(a[r * k + i])))
                                * f64::from(bf16_value(bf16_bits(b[i * n + c])))
                        })
                        .sum::<f64>()
                        + 1.0;
                    let got = f64::from(out[r * n + c]);
                    assert!(
                        (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "{rows}x{k}x{n} [{r}][{c}]: {got} vs {want}"
                    );
                }
            }
        }
    }
}
