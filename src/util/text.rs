//! Text helpers for messages: typo suggestions and human-readable sizes.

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

#[cfg(test)]
mod tests {
    use super::*;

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
