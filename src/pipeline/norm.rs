//! Choosing a dataset's statistics from a checkpoint's `norm_stats.json` (the OpenVLA
//! `dataset_statistics.json` layout written by `videovla stats`, see [`crate::data::stats`]) and
//! mapping predicted actions back to robot units (BOUNDS_Q99 on the masked dimensions).

use crate::data::stats::{read_norm_stats, DimStats, NormStats};
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// A loaded `norm_stats.json`.
#[derive(Debug, Clone)]
pub struct NormStatsFile {
    pub stats: NormStats,
    pub path: PathBuf,
}

impl NormStatsFile {
    pub fn load(path: &Path) -> Result<Self> {
        let stats = read_norm_stats(path)?;
        if stats.is_empty() {
            return Err(Error::checkpoint(path, "norm stats hold no dataset"));
        }
        for (k, d) in &stats {
            let a = &d.action;
            let n = a.q01.len();
            if [a.q99.len(), a.mask.len(), a.min.len(), a.max.len()]
                .iter()
                .any(|&l| l != n)
            {
                return Err(Error::checkpoint(
                    path,
                    format!("dataset `{k}`: q01/q99/min/max/mask have different lengths"),
                ));
            }
            // Unnormalising maps [-1, 1] onto [q01, q99]: inverted or non-finite bounds would
            // silently flip or poison the actions sent to the robot.
            for (d, (lo, hi)) in a.q01.iter().zip(&a.q99).enumerate() {
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Err(Error::checkpoint(
                        path,
                        format!("dataset `{k}` action dim {d}: expected finite q01 <= q99, found q01 {lo}, q99 {hi}"),
                    ));
                }
            }
        }
        Ok(Self {
            stats,
            path: path.to_path_buf(),
        })
    }

    /// The action stats for `key`; with no key the file must hold exactly one dataset.
    pub fn select(&self, key: Option<&str>) -> Result<(&str, &DimStats)> {
        let keys: Vec<&str> = self.stats.keys().map(String::as_str).collect();
        match key {
            None if keys.len() == 1 => Ok((keys[0], &self.stats[keys[0]].action)),
            None => Err(Error::msg(format!(
                "{} holds stats for several datasets; pick one with --unnorm-key ({})",
                self.path.display(),
                keys.join(", ")
            ))),
            Some(k) => match self.stats.get_key_value(k) {
                Some((name, d)) => Ok((name.as_str(), &d.action)),
                None => {
                    let hint = crate::util::did_you_mean(k, keys.iter().copied())
                        .map(|s| format!("did you mean `{s}`? "))
                        .unwrap_or_default();
                    Err(Error::msg(format!(
                        "unknown --unnorm-key `{k}` ({hint}valid keys in {}: {})",
                        self.path.display(),
                        keys.join(", ")
                    )))
                }
            },
        }
    }
}

/// Unnormalises one action chunk `[K][D]` (dimensions beyond the stats pass through).
pub fn unnormalize_chunk(stats: &DimStats, chunk: &[Vec<f32>]) -> Result<Vec<Vec<f32>>> {
    chunk
        .iter()
        .map(|a| {
            if a.len() != stats.q01.len() {
                return Err(Error::msg(format!(
                    "actions have {} dimensions but the norm stats have {}",
                    a.len(),
                    stats.q01.len()
                )));
            }
            let mut v = a.clone();
            stats.unnormalize(&mut v);
            Ok(v)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(dir: &Path) -> PathBuf {
        let p = dir.join("norm_stats.json");
        let a = |lo: f32, hi: f32, mask: bool| {
            serde_json::json!({"mean": [0.0, 0.0], "std": [1.0, 1.0], "min": [lo, 0.0], "max": [hi, 1.0],
                "q01": [lo, 0.0], "q99": [hi, 1.0], "mask": [true, mask]})
        };
        let s = serde_json::json!({
            "fractal20220817_data": {"action": a(-2.0, 2.0, false), "num_transitions": 10, "num_trajectories": 1},
            "bridge_orig": {"action": a(0.0, 1.0, true), "num_transitions": 10, "num_trajectories": 1}
        });
        std::fs::write(&p, s.to_string()).unwrap();
        p
    }

    #[test]
    fn unnormalises_masked_dims_only() {
        let dir = tempfile::tempdir().unwrap();
        let f = NormStatsFile::load(&file(dir.path())).unwrap();
        let (_, s) = f.select(Some("fractal20220817_data")).unwrap();
        let u = unnormalize_chunk(s, &[vec![0.5, 0.7]]).unwrap();
        assert!((u[0][0] - 1.0).abs() < 1e-6 && u[0][1] == 0.7, "{u:?}");
        assert!(unnormalize_chunk(s, &[vec![0.5]])
            .unwrap_err()
            .to_string()
            .contains("1 dimensions"));
    }

    #[test]
    fn inverted_quantiles_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = file(dir.path());
        let text =
            std::fs::read_to_string(&p)
                .unwrap()
                .replacen("\"q99\":[2.0", "\"q99\":[-3.0", 1);
        assert!(text.contains("-3.0"), "{text}");
        std::fs::write(&p, text).unwrap();
        let e = NormStatsFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("q01 <= q99") && e.contains("dim 0"), "{e}");
    }

    #[test]
    fn key_selection_errors_list_keys() {
        let dir = tempfile::tempdir().unwrap();
        let f = NormStatsFile::load(&file(dir.path())).unwrap();
        let e = f.select(None).unwrap_err().to_string();
        assert!(
            e.contains("bridge_orig") && e.contains("fractal20220817_data"),
            "{e}"
        );
        let e = f.select(Some("fractal")).unwrap_err().to_string();
        assert!(e.contains("did you mean `fractal20220817_data`"), "{e}");
    }
}
