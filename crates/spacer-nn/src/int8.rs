//! int8 matrix products for the frozen encoder's convolutions (AVX-512 VNNI): unsigned 8-bit
//! activations times signed 8-bit weights, summed exactly in 32-bit integers.
//!
//! A convolution's input `x` is quantised with a fixed range `[lo, hi]` (`lo <= 0 <= hi`),
//! measured once on calibration images (`docs/KERNELS.md`, "int8 at inference"):
//! `q = clamp(round(x / s) + z, 0, 255)` with `s = (hi - lo) / 255` and the zero point
//! `z = round(-lo / s)`, so that `x ~ s (q - z)` and a zero (the convolution's padding) is
//! exactly `z`. Each output column `c` of the weight matrix is quantised symmetrically,
//! `w ~ t_c v` with `v` in `[-127, 127]`. Then
//! `sum_k x_k w_kc ~ s t_c (sum_k q_k v_kc - z sum_k v_kc)`: the integer sum is exact and the
//! same whatever the order of its terms, so an output pixel's value never depends on how the
//! pixels were split into tiles or strips.
//!
//! `vpdpbusd` multiplies four unsigned bytes by four signed bytes and adds the four products
//! to a 32-bit lane, sixteen lanes per instruction: twice the products of `vdpbf16ps` per
//! instruction, and on AMD Zen 5 both issue at the same rate (`docs/KERNELS.md`). The packed
//! weight's word `[j][c]` holds rows `4j ..+ 4` of column `c`, one byte each (row `4j`
//! lowest), in panels of 32 columns; a row of the left operand is its bytes read as words,
//! four rows of depth per word.

use std::cell::RefCell;

use rayon::prelude::*;

/// Rows of the micro-kernel.
const MR: usize = 8;
/// Columns of a weight panel (two vectors of 16).
const PANEL: usize = 32;

thread_local! {
    /// Per-thread 32-bit result tile (rows padded to [`MR`], columns to 16).
    static C_TILE: RefCell<Vec<i32>> = const { RefCell::new(Vec::new()) };
}

/// Whether this CPU has the AVX-512 VNNI byte dot product (else the int8 precision is not
/// offered and the frozen convolutions run as bf16 or f32).
pub fn int8_supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The quantisation of one convolution's input: `x ~ scale (q - zero)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct InputQuant {
    scale: f32,
    inv: f32,
    zero: u8,
}

impl InputQuant {
    /// The quantisation of inputs in `[lo, hi]`; `None` unless `lo <= 0 <= hi`, `lo < hi` and
    /// both are finite.
    pub(super) fn new(lo: f32, hi: f32) -> Option<Self> {
        if !(lo.is_finite() && hi.is_finite() && lo <= 0.0 && hi >= 0.0 && lo < hi) {
            return None;
        }
        let scale = (hi - lo) / 255.0;
        let zero = (-lo / scale).round().clamp(0.0, 255.0) as u8;
        Some(Self {
            scale,
            inv: 1.0 / scale,
            zero,
        })
    }

    /// The step between two levels.
    pub(super) fn scale(&self) -> f32 {
        self.scale
    }

    /// The level of zero (the value a convolution's padding takes).
    pub(super) fn zero(&self) -> u8 {
        self.zero
    }

    /// The level of `v`: `v / scale` clamped to `[-zero, 255 - zero]` (NaN to `-zero`),
    /// rounded to the nearest integer (ties to even), plus `zero`: what the SIMD loop computes
    /// sixteen at a time.
    #[inline(always)]
    fn level(&self, v: f32) -> u8 {
        let (lo, hi) = self.bounds();
        let t = v * self.inv;
        let t = if t.is_nan() { lo } else { t.clamp(lo, hi) };
        (t.round_ties_even() as i32 + i32::from(self.zero)) as u8
    }

    /// The bounds of `v / scale` that map into `[0, 255]`.
    fn bounds(&self) -> (f32, f32) {
        let z = f32::from(self.zero);
        (-z, 255.0 - z)
    }

    /// `x` quantised, in parallel.
    pub(super) fn quantize(&self, x: &[f32]) -> Vec<u8> {
        /// Values per parallel chunk.
        const CHUNK: usize = 1 << 14;
        let mut out = vec![0u8; x.len()];
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(o, src)| self.quantize_into(src, o));
        out
    }

    /// Quantises `src` into `out` (of the same length).
    pub(super) fn quantize_into(&self, src: &[f32], out: &mut [u8]) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if int8_supported() {
            // SAFETY: the CPU has AVX-512F and BW (checked just above).
            done = unsafe { avx512::quantize(self.inv, self.bounds(), self.zero, src, out) };
        }
        for (q, v) in out[done..].iter_mut().zip(&src[done..]) {
            *q = self.level(*v);
        }
    }
}

/// A constant `(k, n)` f32 matrix quantised per column to signed bytes and packed for
/// [`gemm_i8`].
#[derive(Debug, Clone)]
pub(super) struct PackedI8 {
    /// Panels of [`PANEL`] columns (the last one 16 wide when `n_pad % 32 == 16`), each
    /// `quads x width` words, concatenated.
    words: Vec<u32>,
    k: usize,
    /// Rows of depth in groups of four (`ceil(k / 4)`).
    quads: usize,
    n: usize,
    n_pad: usize,
    /// Each column's step `t_c` (zero for an all-zero column).
    scales: Vec<f32>,
    /// Each column's sum of its levels, `sum_k v_kc` (for the zero point).
    sums: Vec<i32>,
}

impl PackedI8 {
    /// Quantises and packs the row-major `(k, n)` matrix `b`.
    pub(super) fn new(b: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(b.len(), k * n, "PackedI8: matrix size");
        let quads = k.div_ceil(4);
        let n_pad = n.div_ceil(16) * 16;
        let scales: Vec<f32> = (0..n)
            .map(|c| (0..k).fold(0f32, |m, r| m.max(b[r * n + c].abs())) / 127.0)
            .collect();
        let level = |r: usize, c: usize| -> i8 {
            if r >= k || c >= n || scales[c] == 0.0 {
                return 0;
            }
            (b[r * n + c] / scales[c]).round().clamp(-127.0, 127.0) as i8
        };
        let sums = (0..n)
            .map(|c| (0..k).map(|r| i32::from(level(r, c))).sum())
            .collect();
        let mut words = Vec::with_capacity(quads * n_pad);
        let mut c0 = 0;
        while c0 < n_pad {
            let width = PANEL.min(n_pad - c0);
            for j in 0..quads {
                for c in c0..c0 + width {
                    let bytes = [0, 1, 2, 3].map(|i| level(4 * j + i, c) as u8);
                    words.push(u32::from_le_bytes(bytes));
                }
            }
            c0 += width;
        }
        Self {
            words,
            k,
            quads,
            n,
            n_pad,
            scales,
            sums,
        }
    }

    /// Rows `k` of the matrix packed (before padding).
    pub(super) fn depth(&self) -> usize {
        self.k
    }

    /// Bytes per row of the left operand [`gemm_i8`] takes (`4 ceil(k / 4)`).
    pub(super) fn row_bytes(&self) -> usize {
        4 * self.quads
    }

    /// Each column's step.
    pub(super) fn scales(&self) -> &[f32] {
        &self.scales
    }

    /// Each column's sum of levels.
    pub(super) fn sums(&self) -> &[i32] {
        &self.sums
    }
}

/// Rows of the left operand [`gemm_i8`] takes for `rows` product rows (padded to the
/// micro-kernel's height).
pub(super) fn padded_rows(rows: usize) -> usize {
    rows.div_ceil(MR) * MR
}

/// `a (rows x k) @ b` in exact 32-bit sums: `a` holds [`padded_rows`]`(rows)` rows of
/// `b.row_bytes()` bytes (anything past `k` is multiplied by zero). Each of the `rows` product
/// rows (`b`'s `n` columns) is handed to `store(r, row)` once. Single-threaded (callers split
/// rows over rayon). Needs [`int8_supported`]; panics otherwise or on mismatched sizes.
pub(super) fn gemm_i8(rows: usize, a: &[u8], b: &PackedI8, mut store: impl FnMut(usize, &[i32])) {
    assert!(int8_supported(), "gemm_i8 needs AVX-512 VNNI");
    let rows_pad = padded_rows(rows);
    assert!(
        a.len() >= rows_pad * b.row_bytes(),
        "gemm_i8: operand sizes"
    );
    C_TILE.with(|cbuf| {
        let mut cbuf = cbuf.borrow_mut();
        if cbuf.len() < rows_pad * b.n_pad {
            cbuf.resize(rows_pad * b.n_pad, 0);
        }
        let c = &mut cbuf[..rows_pad * b.n_pad];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F, BW and VNNI are present (asserted above); `a` holds `rows_pad`
        // (a multiple of MR) rows of `4 quads` bytes, every panel of `b.words` `quads` rows of
        // its width, and `c` `rows_pad` rows of `n_pad` values (see `avx512::panels`).
        unsafe {
            avx512::panels(a, rows_pad, b, c)
        };
        for r in 0..rows {
            store(r, &c[r * b.n_pad..r * b.n_pad + b.n]);
        }
    });
}

/// The integer product [`gemm_i8`] forms, one term at a time (the reference the kernel is
/// tested against).
#[cfg(test)]
fn gemm_i8_reference(rows: usize, a: &[u8], b: &PackedI8) -> Vec<i32> {
    let rb = b.row_bytes();
    let level = |r: usize, c: usize| -> i32 {
        let (panel, within) = (c / PANEL, c % PANEL);
        let c0 = panel * PANEL;
        let width = PANEL.min(b.n_pad - c0);
        let word = b.words[c0 * b.quads + (r / 4) * width + within];
        i32::from(word.to_le_bytes()[r % 4] as i8)
    };
    let mut out = vec![0i32; rows * b.n];
    for r in 0..rows {
        for c in 0..b.n {
            out[r * b.n + c] = (0..rb)
                .map(|j| i32::from(a[r * rb + j]) * level(j, c))
                .sum();
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{PackedI8, MR, PANEL};

    /// Quantises the first multiple of 16 values of `src` into `out` as
    /// [`super::InputQuant::level`] does, and returns how many it did.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and BW; `out.len() >= src.len()`.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn quantize(
        inv: f32,
        (lo, hi): (f32, f32),
        zero: u8,
        src: &[f32],
        out: &mut [u8],
    ) -> usize {
        let n = src.len() / 16;
        let (vinv, vlo, vhi) = (_mm512_set1_ps(inv), _mm512_set1_ps(lo), _mm512_set1_ps(hi));
        let vzero = _mm512_set1_epi32(i32::from(zero));
        for i in 0..n {
            // SAFETY: `16 i + 16 <= src.len() <= out.len()`; unaligned loads and stores.
            unsafe {
                let t = _mm512_mul_ps(_mm512_loadu_ps(src.as_ptr().add(16 * i)), vinv);
                // `max` returns its second operand where the first is NaN: NaN goes to `lo`.
                let t = _mm512_min_ps(_mm512_max_ps(t, vlo), vhi);
                // Rounds to nearest even (the default rounding mode).
                let q = _mm512_add_epi32(_mm512_cvtps_epi32(t), vzero);
                _mm_storeu_si128(
                    out.as_mut_ptr().add(16 * i).cast(),
                    _mm512_cvtusepi32_epi8(q),
                );
            }
        }
        16 * n
    }

    /// All panels of `b` against all `rows_pad` rows of `a` into `c` (`rows_pad x b.n_pad`,
    /// overwritten).
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and VNNI; `a.len() >= rows_pad * 4 * b.quads` with
    /// `rows_pad % MR == 0`, and `c.len() >= rows_pad * b.n_pad`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn panels(a: &[u8], rows_pad: usize, b: &PackedI8, c: &mut [i32]) {
        let quads = b.quads;
        debug_assert!(a.len() >= rows_pad * 4 * quads && rows_pad.is_multiple_of(MR));
        debug_assert!(c.len() >= rows_pad * b.n_pad);
        let mut c0 = 0;
        let mut off = 0;
        while c0 < b.n_pad {
            let width = PANEL.min(b.n_pad - c0);
            let panel = &b.words[off..off + quads * width];
            for g in 0..rows_pad / MR {
                let ap = a[g * MR * 4 * quads..].as_ptr().cast::<u32>();
                let c_at = g * MR * b.n_pad + c0;
                // SAFETY: rows `g MR ..+ MR` of `a` hold `quads` words each (read unaligned),
                // `panel` `quads` rows of `width` words, and rows `g MR ..+ MR` of `c` have
                // columns `c0..c0 + width` inside `n_pad`; the features are enabled here.
                unsafe {
                    if width == PANEL {
                        tile::<2>(ap, quads, panel, c.as_mut_ptr().add(c_at), b.n_pad);
                    } else {
                        tile::<1>(ap, quads, panel, c.as_mut_ptr().add(c_at), b.n_pad);
                    }
                }
            }
            off += quads * width;
            c0 += width;
        }
    }

    /// One `MR x 16V` tile: `c[r][..] = sum_j a[r][j] . panel[j][..]`, row `r`'s words at
    /// `a + r * quads`.
    ///
    /// # Safety
    /// AVX-512F, BW and VNNI; `a` valid for `MR` rows of `quads` words (unaligned), `panel`
    /// holding `quads * 16V` words, and `c` pointing at `MR` rows of at least `16V` writable
    /// values, `ldc` apart.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    #[inline]
    unsafe fn tile<const V: usize>(
        a: *const u32,
        quads: usize,
        panel: &[u32],
        c: *mut i32,
        ldc: usize,
    ) {
        let mut acc = [[_mm512_setzero_si512(); V]; MR];
        let bp = panel.as_ptr();
        for j in 0..quads {
            // SAFETY: `j < quads`, so `bp + j*16V + 16v` is inside the panel, and
            // `a + r*quads + j` inside row `r` by the contract.
            unsafe {
                let mut bv = [_mm512_setzero_si512(); V];
                for (v, slot) in bv.iter_mut().enumerate() {
                    *slot = _mm512_loadu_si512(bp.add(j * 16 * V + 16 * v).cast());
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi32(a.add(r * quads + j).read_unaligned() as i32);
                    for (v, slot) in row.iter_mut().enumerate() {
                        *slot = _mm512_dpbusd_epi32(*slot, av, bv[v]);
                    }
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, slot) in row.iter().enumerate() {
                // SAFETY: row `r < MR` of `c` has `16V` writable values from column 0.
                unsafe { _mm512_storeu_si512(c.add(r * ldc + 16 * v).cast(), *slot) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random value in `[-1, 1)` for index `i` and seed `s`.
    fn noise(i: usize, s: u64) -> f32 {
        let mut x = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ s;
        x ^= x >> 29;
        x = x.wrapping_mul(0xbf58_476d_1ce4_e5b9);
        x ^= x >> 32;
        (x % 2_000_000) as f32 / 1_000_000.0 - 1.0
    }

    #[test]
    fn the_kernel_gives_the_exact_integer_products() {
        if !int8_supported() {
            eprintln!("skipped: this CPU has no AVX-512 VNNI");
            return;
        }
        // Depths that are and are not a multiple of four, widths with a 16-wide last panel,
        // row counts that are not a multiple of the kernel's height.
        for &(rows, k, n) in &[(19, 576, 64), (8, 27, 64), (33, 64, 256), (5, 256, 48)] {
            let b: Vec<f32> = (0..k * n).map(|i| noise(i, 1)).collect();
            let packed = PackedI8::new(&b, k, n);
            let rb = packed.row_bytes();
            let a: Vec<u8> = (0..padded_rows(rows) * rb)
                .map(|i| ((noise(i, 2) + 1.0) * 127.9) as u8)
                .collect();
            let want = gemm_i8_reference(rows, &a, &packed);
            let mut got = vec![0i32; rows * n];
            gemm_i8(rows, &a, &packed, |r, row| {
                got[r * n..(r + 1) * n].copy_from_slice(row)
            });
            assert_eq!(got, want, "rows {rows}, k {k}, n {n}");
        }
    }

    #[test]
    fn weights_are_quantised_per_column_within_half_a_step() {
        let (k, n) = (37, 5);
        let b: Vec<f32> = (0..k * n)
            .map(|i| noise(i, 3) * (1 + i % n) as f32)
            .collect();
        let packed = PackedI8::new(&b, k, n);
        for c in 0..n {
            let t = packed.scales()[c];
            let mut sum = 0;
            for r in 0..k {
                let word = packed.words[(r / 4) * 16 + c];
                let v = i32::from(word.to_le_bytes()[r % 4] as i8);
                sum += v;
                assert!((v as f32 * t - b[r * n + c]).abs() <= 0.5 * t + 1e-6);
            }
            assert_eq!(packed.sums()[c], sum);
        }
    }

    #[test]
    fn inputs_are_quantised_within_half_a_step_and_zero_exactly() {
        let q = InputQuant::new(-0.8, 3.0).expect("a valid range");
        let x: Vec<f32> = (0..1000).map(|i| -0.8 + 3.8 * i as f32 / 999.0).collect();
        for (v, l) in x.iter().zip(q.quantize(&x)) {
            let back = q.scale() * (f32::from(l) - f32::from(q.zero()));
            assert!((back - v).abs() <= 0.5 * q.scale() + 1e-5, "{v} -> {back}");
        }
        assert_eq!(q.quantize(&[0.0]), vec![q.zero()]);
        // Out of range (infinities too): clamped to the ends; NaN: level 0.
        let odd = [-5.0, 50.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30];
        assert_eq!(q.quantize(&odd), vec![0, 255, 0, 255, 0, 255]);
        // The SIMD loop (sixteen at a time) and the scalar tail agree value for value.
        let many: Vec<f32> = (0..16 * 7 + 5).map(|i| noise(i, 9) * 4.0).collect();
        let simd = q.quantize(&many);
        for (v, l) in many.iter().zip(&simd) {
            assert_eq!(*l, q.level(*v), "{v}");
        }
        assert!(InputQuant::new(0.5, 1.0).is_none());
        assert!(InputQuant::new(0.0, 0.0).is_none());
        assert!(InputQuant::new(-1.0, f32::INFINITY).is_none());
    }
}
