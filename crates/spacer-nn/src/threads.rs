//! Thread setup for the kernels: flush-to-zero / denormals-are-zero on every thread that runs them.

/// MXCSR bit 15: flush denormal results to zero.
#[cfg(target_arch = "x86_64")]
const MXCSR_FTZ: u32 = 1 << 15;
/// MXCSR bit 6: treat denormal inputs as zero.
#[cfg(target_arch = "x86_64")]
const MXCSR_DAZ: u32 = 1 << 6;

/// Sets flush-to-zero and denormals-are-zero for the current thread.
///
/// Tiny gradients otherwise turn into denormal floats, which make the matrix products of the
/// backward pass many times slower (measured about 15x on the weight gradients). On targets other
/// than x86_64 this does nothing.
pub fn set_flush_to_zero() {
    #[cfg(target_arch = "x86_64")]
    #[allow(deprecated)]
    // `_mm_setcsr` is deprecated in favour of inline assembly; it still works.
    // SAFETY: SSE is part of the x86_64 baseline, so the MXCSR intrinsics exist on every x86_64
    // CPU. Setting FTZ and DAZ only changes how this thread rounds subnormal floats; it touches
    // no memory and no other control bit (we OR into the value just read).
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | MXCSR_FTZ | MXCSR_DAZ);
    }
}

/// Whether flush-to-zero and denormals-are-zero are both set on the current thread
/// (always `false` off x86_64).
pub fn flush_to_zero_enabled() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        #[allow(deprecated)]
        // SAFETY: reading MXCSR has no side effect and SSE is baseline on x86_64.
        let csr = unsafe { std::arch::x86_64::_mm_getcsr() };
        csr & (MXCSR_FTZ | MXCSR_DAZ) == MXCSR_FTZ | MXCSR_DAZ
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Sets flush-to-zero on the calling thread and builds rayon's global pool (used by candle, gemm
/// and the fast kernels) with a start handler that sets it on every worker.
///
/// `n_threads = None` lets rayon decide (`RAYON_NUM_THREADS`, else one per core). Call it once,
/// early, before any tensor work; if the global pool already exists (someone built it before,
/// or a rayon call already started it) the error says so and the existing pool stays, which only
/// loses the flush-to-zero setting on its workers.
pub fn init_threads(n_threads: Option<usize>) -> candle_core::Result<()> {
    set_flush_to_zero();
    let mut builder = rayon::ThreadPoolBuilder::new().start_handler(|_| set_flush_to_zero());
    if let Some(n) = n_threads {
        builder = builder.num_threads(n);
    }
    builder.build_global().map_err(|e| {
        candle_core::Error::Msg(format!(
            "cannot build the rayon thread pool with flush-to-zero ({e}); \
             call spacer_model::init_threads before any other parallel work"
        ))
    })
}
