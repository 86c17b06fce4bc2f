//! Memory and CPU time of this process, from Linux's `/proc/self` (None or NaN elsewhere).

/// A `/proc/self/status` field given in kB (`VmHWM:`, `VmRSS:`), in bytes.
fn status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident set size (`VmHWM`) in bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Current resident set size (`VmRSS`) in bytes.
pub fn rss_bytes() -> Option<u64> {
    status_bytes("VmRSS:")
}

/// Bytes as MiB, NaN when unknown (how the benches report memory).
pub fn mib(bytes: Option<u64>) -> f64 {
    bytes.map_or(f64::NAN, |b| b as f64 / (1024.0 * 1024.0))
}

/// Resets the peak-RSS counter so that a following measurement reports its own peak
/// (writing 5 to `clear_refs`, Linux >= 4.0; a no-op elsewhere).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// User + system CPU seconds of this process so far (NaN where `/proc/self/stat` is missing).
pub fn cpu_seconds() -> f64 {
    // Clock ticks per second: USER_HZ, 100 on every Linux architecture in use.
    const TICKS_PER_S: f64 = 100.0;
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = s.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(11) + tick(12)) / TICKS_PER_S
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn peak_is_at_least_current_and_grows_with_an_allocation() {
        let before = peak_rss_bytes().unwrap();
        assert!(rss_bytes().unwrap() <= peak_rss_bytes().unwrap());
        let big = vec![1u8; 64 << 20];
        assert!(big.iter().map(|&b| b as u64).sum::<u64>() == 64 << 20);
        assert!(peak_rss_bytes().unwrap() >= before.max(64 << 20));
        assert!(cpu_seconds() >= 0.0);
        assert!(mib(None).is_nan());
        assert_eq!(mib(Some(3 << 20)), 3.0);
    }
}
