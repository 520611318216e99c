//! Which implementation the models' own operations take.
//!
//! f32 tensors on the CPU run the hand-written kernels (the convolutions and ConvLSTM steps of
//! [`super::conv`], pooling and upsampling, the fused LSTM gates, Adam's update loop). Every
//! other device — a CUDA GPU — runs the **composed path**: the same functions written with
//! candle's own operations (`conv2d`, `conv_transpose2d`, `matmul`, reductions and element-wise
//! operations), which candle implements on every device, gradients included. Model code is one
//! code path per model; only the operations look at the device.
//!
//! The composed path can be forced on the CPU, so that a machine without a GPU runs — and its
//! tests check against the fast kernels — exactly the code a GPU runs: set
//! `TACTILE_COMPOSED_OPS=1` in the environment (read once), or call [`set_composed_on_cpu`].
//! The setting is process-wide.

use candle_core::{DType, Tensor};
use std::sync::atomic::{AtomicU8, Ordering};

/// The forced setting: 0 = not decided yet (read the environment), 1 = fast kernels on the
/// CPU, 2 = composed operations everywhere.
static COMPOSED: AtomicU8 = AtomicU8::new(0);

/// The environment variable that forces the composed path on the CPU when it is `1`.
pub const ENV: &str = "TACTILE_COMPOSED_OPS";

/// Forces (`true`) or releases (`false`) the composed path on the CPU for the whole process.
pub fn set_composed_on_cpu(on: bool) {
    COMPOSED.store(if on { 2 } else { 1 }, Ordering::SeqCst);
}

/// Whether CPU tensors take the composed path (see the module doc).
pub fn composed_on_cpu() -> bool {
    match COMPOSED.load(Ordering::SeqCst) {
        0 => {
            let on = std::env::var(ENV).is_ok_and(|v| v == "1");
            // Another thread may have decided meanwhile; its decision stands.
            let _ = COMPOSED.compare_exchange(0, if on { 2 } else { 1 }, Ordering::SeqCst, Ordering::SeqCst);
            COMPOSED.load(Ordering::SeqCst) == 2
        }
        v => v == 2,
    }
}

/// Whether an operation on `t` runs the hand-written CPU kernel: f32 on the CPU, and the
/// composed path not forced.
pub fn fast(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32 && !composed_on_cpu()
}
