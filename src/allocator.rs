//! Allocator settings for training and evaluation runs.
//!
//! A training step of the image models allocates and frees gigabytes in buffers of a few
//! to a few hundred megabytes (activations, patch matrices, gradients). glibc's defaults
//! serve such buffers with `mmap` and return freed heap memory to the kernel, so every batch
//! faults the same memory back in page by page (about 6 % of an ACTVP step in `perf`).
//! [`keep_freed_memory`] serves every buffer from the heap and keeps freed memory there for
//! reuse, once per process. Raising the `mmap` threshold to glibc's largest (32 MiB) made an
//! ACTVP training step 6–10 % and an ACTP step about 10 % faster; CDNA's buffers at 64×64
//! are larger than that, and not mapping them at all made its step about 18 % faster again
//! (results/performance-log.md). The numbers computed do not change.
//! `TACTILE_MALLOC=default` leaves glibc's defaults.

/// Freed heap memory is returned to the kernel only above this much at the top of the heap.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: libc::c_int = 1 << 30;

/// Tells glibc's allocator to keep freed memory for reuse (see the module doc); returns
/// whether the settings were applied. A no-op on other platforms or with
/// `TACTILE_MALLOC=default`.
pub fn keep_freed_memory() -> bool {
    if std::env::var("TACTILE_MALLOC").is_ok_and(|v| v == "default") {
        return false;
    }
    apply()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes allocator parameters; it is safe to call at any time.
    unsafe {
        // No buffer is mapped on its own (glibc then takes every size from the heap).
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1 && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}

#[cfg(test)]
mod tests {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_accepts_the_settings() {
        assert!(super::apply(), "mallopt rejected the thresholds");
    }
}
