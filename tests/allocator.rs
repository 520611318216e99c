//! The CLI's allocator settings (`tactile_bench::allocator`): a freed buffer larger than
//! glibc's largest `mmap` threshold (32 MiB) comes back from the heap without faulting its
//! pages in again. One test in its own process, so that no other thread shares the heap meanwhile.

#![cfg(all(target_os = "linux", target_env = "gnu"))]

/// Minor page faults of the calling thread so far.
fn minor_faults() -> i64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes one rusage into the buffer given.
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_THREAD, usage.as_mut_ptr()) }, 0);
    // SAFETY: written by the successful call above.
    unsafe { usage.assume_init() }.ru_minflt
}

/// Allocates `values` floats, writes every one and returns the buffer's sum (so that the
/// writes are not optimised away).
fn touch(values: usize) -> f32 {
    let buf: Vec<f32> = std::hint::black_box(vec![1.0; values]);
    buf.iter().step_by(1024).sum()
}

#[test]
fn a_freed_48_mib_buffer_is_reused_without_page_faults() {
    assert!(tactile_bench::allocator::keep_freed_memory(), "mallopt rejected the settings");
    let values = 12 << 20; // 48 MiB
    let pages = (values * 4 / 4096) as i64;
    touch(values);
    let before = minor_faults();
    touch(values);
    let faults = minor_faults() - before;
    assert!(faults < pages / 20, "the second 48 MiB buffer faulted {faults} of its {pages} pages in again");
}
