//! Raw `f32` slice access to CPU tensors and storages for the custom ops, and a bounds-checked `gemm` wrapper.

use candle_core::{CpuStorage, Device, Layout, Result, Storage, Tensor};

/// The contiguous `f32` data behind a custom op's input.
pub(super) fn storage_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => {
            candle_core::bail!("fast nn op: input must be contiguous (call .contiguous() first)")
        }
    }
}

/// Runs `f` on the contiguous `f32` data of a CPU tensor.
pub(super) fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => Ok(f(storage_slice(s, layout)?)),
        _ => candle_core::bail!("fast nn op: only CPU tensors are supported"),
    }
}

/// Copies a CPU tensor's data out as a `Vec<f32>`.
pub(super) fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    with_slice(t, |s| s.to_vec())
}

/// A CPU tensor of the given shape from owned data.
pub(super) fn tensor(data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(data, shape, &Device::Cpu)
}

/// A matrix operand: data with its row and column strides (in elements).
#[derive(Clone, Copy)]
pub(super) struct Mat<'a> {
    pub(super) data: &'a [f32],
    pub(super) row_stride: usize,
    pub(super) col_stride: usize,
}

impl<'a> Mat<'a> {
    /// A row-major matrix with `cols` columns.
    pub(super) fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub(super) fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: cols,
        }
    }

    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0
            || cols == 0
            || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
}

/// `dst (m x n, row-major) = [dst +] lhs (m x k) @ rhs (k x n)`, single-threaded (callers
/// parallelise over tiles).
pub(super) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: Mat,
    rhs: Mat,
) {
    assert!(dst.len() >= m * n, "gemm: dst too small");
    assert!(lhs.fits(m, k) && rhs.fits(k, n), "gemm: operand too small");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the asserts above guarantee that every element gemm reads, `lhs[i*rs + p*cs]` for
    // i < m, p < k (and likewise for rhs), and every element it writes, `dst[i*n + j]` for
    // i < m, j < n, lies inside the borrowed slices; `dst` is a unique borrow, so it aliases
    // neither operand. gemm computes `dst = alpha*dst + beta*lhs@rhs`, reading `dst` only when
    // `read_dst` is true.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}
