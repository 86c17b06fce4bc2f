//! The worker-thread count, fixed once at start-up. candle's `utils::get_num_threads` re-reads
//! it on every call: `RAYON_NUM_THREADS` when set, otherwise the CPU mask and `/proc/cpuinfo`
//! (`num_cpus::get_physical`). Kernels ask per op, which made a demo training run open
//! `/proc/cpuinfo` ~600 times a second.

/// Sets `RAYON_NUM_THREADS` to candle's own default when the user has not set it, so the count
/// is computed once and every later `get_num_threads` is an environment read. Call before any
/// other thread exists (the start of `main`). Returns the count in effect.
pub fn pin_worker_count() -> usize {
    let n = candle_core::utils::get_num_threads();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    n
}
