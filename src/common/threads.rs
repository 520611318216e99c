//! Where the kernels' parallel loops start from.

/// Runs `work` and returns its result; where rayon's global pool has one thread, on that
/// thread (in place if the caller is it).
///
/// A parallel loop started from outside the pool is handed to it while the caller sleeps,
/// and every hand-over wakes a thread. With one pool thread that is all a loop does: PMN's
/// training step at one thread measured 655–723 ms started from the main thread against
/// 553–557 ms on the pool. With two threads the loops are split between them either way,
/// and the step measured 466–540 ms on the pool against 425–529 ms from the caller, so it
/// stays there (`results/performance-log.md`, 2026-12-25).
pub fn on_pool<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    match rayon::current_num_threads() {
        1 => rayon::scope(|_| work()),
        _ => work(),
    }
}
