//! Choice between the fast NHWC kernels and stock candle ops: process-wide (`SPACER_STOCK_OPS=1`, `set_ops_backend`) or for one closure on one thread (`with_ops_backend`).

use std::cell::Cell;
use std::sync::atomic::{AtomicU8, Ordering};

/// Environment variable that, set to `1`, makes the facade use stock candle ops.
pub const STOCK_OPS_ENV: &str = "SPACER_STOCK_OPS";

/// Which implementation the facade's layers run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpsBackend {
    /// NHWC im2col + gemm custom ops with dedicated backward passes (the default).
    Fast,
    /// Stock candle ops (NCHW permutes around candle's conv2d, group norm, upsample): the
    /// reference the fast path is tested against.
    Stock,
}

const UNSET: u8 = 0;
const FAST: u8 = 1;
const STOCK: u8 = 2;

static BACKEND: AtomicU8 = AtomicU8::new(UNSET);

thread_local! {
    /// Per-thread override set by [`with_ops_backend`].
    static OVERRIDE: Cell<u8> = const { Cell::new(UNSET) };
}

/// The backend layers use on this thread: a [`with_ops_backend`] override, else the last
/// [`set_ops_backend`], else `Stock` when `SPACER_STOCK_OPS=1`, else `Fast`.
pub fn ops_backend() -> OpsBackend {
    match OVERRIDE.with(Cell::get) {
        FAST => return OpsBackend::Fast,
        STOCK => return OpsBackend::Stock,
        _ => {}
    }
    match BACKEND.load(Ordering::Relaxed) {
        FAST => OpsBackend::Fast,
        STOCK => OpsBackend::Stock,
        _ => {
            let stock = std::env::var(STOCK_OPS_ENV).is_ok_and(|v| v == "1");
            let b = if stock { STOCK } else { FAST };
            // Another thread may have set it meanwhile; keep theirs.
            let _ = BACKEND.compare_exchange(UNSET, b, Ordering::Relaxed, Ordering::Relaxed);
            ops_backend()
        }
    }
}

fn code(backend: OpsBackend) -> u8 {
    match backend {
        OpsBackend::Fast => FAST,
        OpsBackend::Stock => STOCK,
    }
}

/// Restores the previous per-thread override when dropped (also on panic).
struct Restore(u8);

impl Drop for Restore {
    fn drop(&mut self) {
        OVERRIDE.with(|o| o.set(self.0));
    }
}

/// Runs `f` with `backend` for every layer built or run on this thread inside it (layers
/// dispatch on the calling thread, so tests and benches can compare both side by side).
pub fn with_ops_backend<R>(backend: OpsBackend, f: impl FnOnce() -> R) -> R {
    let _restore = Restore(OVERRIDE.with(|o| o.replace(code(backend))));
    f()
}

/// Selects the backend for every layer from now on (layers dispatch at each forward call, so
/// one model can be timed with both).
pub fn set_ops_backend(backend: OpsBackend) {
    BACKEND.store(code(backend), Ordering::Relaxed);
}
