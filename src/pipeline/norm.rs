//! Reading a checkpoint's `norm_stats.json` and unnormalising predicted actions.
//!
//! The file follows OpenVLA's `dataset_statistics.json`: one entry per dataset, each with an
//! `action` object holding per-dimension `mean`, `std`, `min`, `max`, `q01`, `q99` and `mask`
//! (`false` = the dimension, e.g. the gripper, is not normalised). The default normalisation is
//! OpenVLA's BOUNDS_Q99: `x_norm = clip(2 (x - q01) / (q99 - q01) - 1, -1, 1)` on masked
//! dimensions, so the model outputs are mapped back with `q01 + (x + 1) / 2 (q99 - q01)`.

use crate::{Error, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Per-dimension statistics of one stream (actions).
#[derive(Debug, Clone, Deserialize)]
pub struct StreamStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    #[serde(default)]
    pub min: Vec<f64>,
    #[serde(default)]
    pub max: Vec<f64>,
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    /// Dimensions that are normalised; absent = all.
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// Smallest q99 - q01 range treated as non-degenerate (OpenVLA adds 1e-8).
const RANGE_EPS: f64 = 1e-8;

impl StreamStats {
    /// Number of dimensions; every per-dimension list must agree.
    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    fn check(&self, what: &str) -> Result<()> {
        let n = self.q01.len();
        for (name, len) in [("q99", self.q99.len()), ("mean", self.mean.len()), ("std", self.std.len())] {
            if len != n {
                return Err(Error::msg(format!("{what}: `{name}` has {len} values but `q01` has {n}")));
            }
        }
        if let Some(m) = &self.mask {
            if m.len() != n {
                return Err(Error::msg(format!("{what}: `mask` has {} values but `q01` has {n}", m.len())));
            }
        }
        Ok(())
    }

    fn masked(&self, d: usize) -> bool {
        self.mask.as_ref().is_none_or(|m| m[d])
    }

    /// Maps a normalised action (model output, in [-1, 1] where masked) back to robot units.
    pub fn unnormalize(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .enumerate()
            .map(|(d, &x)| {
                if d >= self.dim() || !self.masked(d) {
                    return x;
                }
                let (lo, hi) = (self.q01[d], self.q99[d]);
                (0.5 * (x as f64 + 1.0) * (hi - lo + RANGE_EPS) + lo) as f32
            })
            .collect()
    }

    /// Robot units -> the model's [-1, 1] range (clipped), masked dimensions only.
    pub fn normalize(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .enumerate()
            .map(|(d, &x)| {
                if d >= self.dim() || !self.masked(d) {
                    return x;
                }
                let (lo, hi) = (self.q01[d], self.q99[d]);
                ((2.0 * (x as f64 - lo) / (hi - lo + RANGE_EPS) - 1.0).clamp(-1.0, 1.0)) as f32
            })
            .collect()
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct DatasetStats {
    pub action: StreamStats,
}

/// A whole `norm_stats.json`, by dataset name.
#[derive(Debug, Clone)]
pub struct NormStatsFile {
    pub datasets: BTreeMap<String, DatasetStats>,
    pub path: std::path::PathBuf,
}

impl NormStatsFile {
    pub fn load(path: &Path) -> Result<Self> {
        let raw: BTreeMap<String, serde_json::Value> = crate::error::read_json(path)?;
        let mut datasets = BTreeMap::new();
        for (k, v) in raw {
            // Only dataset entries carry an `action` object; other top-level keys are metadata.
            if v.get("action").is_none() {
                continue;
            }
            let d: DatasetStats = serde_json::from_value(v)
                .map_err(|e| Error::checkpoint(path, format!("dataset `{k}`: {e}")))?;
            d.action.check(&format!("{}: dataset `{k}` action stats", path.display()))?;
            datasets.insert(k, d);
        }
        if datasets.is_empty() {
            return Err(Error::checkpoint(path, "no dataset with `action` statistics"));
        }
        Ok(Self { datasets, path: path.to_path_buf() })
    }

    /// The stats for `key`; with no key the file must hold exactly one dataset.
    pub fn select(&self, key: Option<&str>) -> Result<(&str, &StreamStats)> {
        let keys: Vec<&str> = self.datasets.keys().map(String::as_str).collect();
        match key {
            None if keys.len() == 1 => Ok((keys[0], &self.datasets[keys[0]].action)),
            None => Err(Error::msg(format!(
                "{} holds stats for several datasets; pick one with --unnorm-key ({})",
                self.path.display(),
                keys.join(", ")
            ))),
            Some(k) => match self.datasets.get_key_value(k) {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn file(dir: &Path) -> std::path::PathBuf {
        let p = dir.join("norm_stats.json");
        let s = serde_json::json!({
            "fractal20220817_data": {"action": {"mean": [0.0, 0.0], "std": [1.0, 1.0], "q01": [-2.0, 0.0], "q99": [2.0, 1.0], "mask": [true, false]}},
            "bridge_orig": {"action": {"mean": [0.0, 0.0], "std": [1.0, 1.0], "q01": [0.0, 0.0], "q99": [1.0, 1.0]}}
        });
        std::fs::write(&p, s.to_string()).unwrap();
        p
    }

    #[test]
    fn roundtrip_and_mask() {
        let dir = tempfile::tempdir().unwrap();
        let f = NormStatsFile::load(&file(dir.path())).unwrap();
        let (_, s) = f.select(Some("fractal20220817_data")).unwrap();
        let u = s.unnormalize(&[0.5, 0.7]);
        assert!((u[0] - 1.0).abs() < 1e-6 && u[1] == 0.7, "{u:?}");
        let n = s.normalize(&u);
        assert!((n[0] - 0.5).abs() < 1e-6 && n[1] == 0.7);
        assert_eq!(s.normalize(&[10.0, 0.0])[0], 1.0, "clipped");
    }

    #[test]
    fn key_selection_errors_list_keys() {
        let dir = tempfile::tempdir().unwrap();
        let f = NormStatsFile::load(&file(dir.path())).unwrap();
        let e = f.select(None).unwrap_err().to_string();
        assert!(e.contains("bridge_orig") && e.contains("fractal20220817_data"), "{e}");
        let e = f.select(Some("fractal20220817")).unwrap_err().to_string();
        assert!(e.contains("did you mean `fractal20220817_data`"), "{e}");
    }
}
