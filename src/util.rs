//! Small helpers shared across the library.

/// Levenshtein distance between two strings (by chars).
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != *cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// The candidate closest to `word`, if it is close enough to be a plausible typo.
pub fn did_you_mean<'a, I: IntoIterator<Item = &'a str>>(
    word: &str,
    candidates: I,
) -> Option<&'a str> {
    let limit = (word.chars().count() / 3).max(2);
    let candidates: Vec<&'a str> = candidates.into_iter().collect();
    // A unique candidate that starts with the word (`fractal` -> `fractal20220817_data`).
    let prefixed: Vec<&'a str> = candidates
        .iter()
        .copied()
        .filter(|c| word.len() >= 3 && c.starts_with(word))
        .collect();
    if prefixed.len() == 1 {
        return Some(prefixed[0]);
    }
    candidates
        .into_iter()
        .map(|c| (edit_distance(word, c), c))
        .filter(|(d, _)| *d <= limit)
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Peak resident set size of this process in bytes (`VmHWM` of /proc/self/status; None where
/// that file does not exist).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// `1.23 GiB`-style size.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.2} {}", UNITS[u])
    }
}

/// Errors when `t` holds a NaN or an infinity: `what` names the stage and tensor, the message
/// says how many values are bad. One reduction on the happy path (x - x is NaN exactly where x is
/// not finite).
pub fn ensure_finite(t: &candle_core::Tensor, what: &str) -> crate::Result<()> {
    let x = t.to_dtype(candle_core::DType::F32)?.flatten_all()?;
    let probe = (&x - &x)?.sum_all()?.to_scalar::<f32>()?;
    if probe == 0.0 {
        return Ok(());
    }
    let v = x.to_vec1::<f32>()?;
    let nan = v.iter().filter(|x| x.is_nan()).count();
    let inf = v.iter().filter(|x| x.is_infinite()).count();
    Err(crate::Error::NonFinite {
        what: what.to_string(),
        found: format!(
            "{nan} NaN and {inf} infinite of {} values (shape {:?})",
            v.len(),
            t.dims()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_counted_and_named() {
        let dev = candle_core::Device::Cpu;
        let ok = candle_core::Tensor::new(&[1f32, -2.0, 0.0], &dev).unwrap();
        ensure_finite(&ok, "x").unwrap();
        let bad = candle_core::Tensor::new(&[1f32, f32::NAN, f32::INFINITY, 2.0], &dev).unwrap();
        let e = ensure_finite(&bad, "denoise: actions")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("denoise: actions") && e.contains("1 NaN and 1 infinite of 4"),
            "{e}"
        );
        let big = candle_core::Tensor::new(&[f32::MAX, f32::MAX], &dev).unwrap();
        ensure_finite(&big, "x").unwrap();
    }

    #[test]
    fn suggests_close_names_only() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        let keys = ["num_layers", "num_attention_heads", "patch_size"];
        assert_eq!(did_you_mean("num_layerz", keys), Some("num_layers"));
        assert_eq!(
            did_you_mean("fractal", ["fractal20220817_data", "bridge"]),
            Some("fractal20220817_data")
        );
        assert_eq!(
            did_you_mean("xyz", ["fractal20220817_data", "bridge"]),
            None
        );
        assert_eq!(did_you_mean("zzzzzz", keys), None);
    }
}
