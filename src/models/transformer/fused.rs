//! The process-wide switch of the fused CPU kernels (attention, QK-norm/RoPE, GELU): on unless
//! `VIDEOVLA_FUSED_KERNELS=0` or [`set_fused`]`(false)`, e.g. to compare against the candle path.

use std::sync::atomic::{AtomicU8, Ordering};

/// Environment variable that disables the fused kernels when set to `0`.
pub const FUSED_ENV: &str = "VIDEOVLA_FUSED_KERNELS";

/// 0 = not decided yet (read the environment), 1 = on, 2 = off.
static FUSED: AtomicU8 = AtomicU8::new(0);

/// Turns the fused CPU kernels (attention, QK-norm/RoPE, GELU) on or off for the process.
pub fn set_fused(enabled: bool) {
    FUSED.store(if enabled { 1 } else { 2 }, Ordering::Relaxed);
}

/// Whether the fused CPU kernels are on (default on; `VIDEOVLA_FUSED_KERNELS=0` turns them off).
pub fn fused_enabled() -> bool {
    match FUSED.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let on = !matches!(std::env::var(FUSED_ENV).as_deref(), Ok("0"));
            set_fused(on);
            on
        }
    }
}
