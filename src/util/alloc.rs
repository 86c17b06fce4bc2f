//! Allocator tuning for the CPU tensor workload.
//!
//! A training step allocates and frees hundreds of activation and gradient buffers of
//! 1–100 MB. glibc serves blocks above its mmap threshold (128 KiB, growing to at most 32 MiB)
//! with fresh `mmap`s and trims the heap top back to the kernel at 128 KiB, so every step
//! pays a page fault and a zeroed page for every 4 KiB it touches (≈ 15% of a CPU step in
//! `perf`, and thread-wide TLB shootdowns on `munmap`). [`tune_for_tensors`] raises both
//! thresholds once at start-up, so freed buffers are reused by the next step; the peak
//! resident memory is the same (the live set is what it is), the memory simply stays mapped
//! until the process exits. Setting `GLIBC_TUNABLES` yourself keeps your own values.

/// The mmap threshold: glibc's maximum (half its 64 MiB heap size on 64-bit targets).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: libc::c_int = 32 << 20;
/// The trim threshold: keep up to 2 GiB of freed heap for reuse.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: libc::c_int = i32::MAX;

/// Raises glibc's mmap and trim thresholds (see the module docs); a no-op elsewhere, or when
/// `GLIBC_TUNABLES` is set. Returns whether it changed anything.
pub fn tune_for_tensors() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if std::env::var_os("GLIBC_TUNABLES").is_some() {
            return false;
        }
        // SAFETY: mallopt only sets allocator parameters; it is called before any thread of
        // ours allocates concurrently (start-up), and glibc serialises it anyway.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
