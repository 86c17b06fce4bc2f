//! Action and proprio statistics and OpenVLA's bounds-q99 normalisation.
//!
//! Statistics mirror OpenVLA `get_dataset_statistics` (`prismatic/vla/datasets/rlds/utils/
//! data_utils.py`: mean, std (ddof 0), min, max, q01, q99 over all standardised transitions, for
//! the action and the proprio); the file layout mirrors its `dataset_statistics.json`:
//! `{name: {action: {..., mask}, proprio: {...}, num_transitions, num_trajectories}}`.
//! Normalisation is `NormalizationType.BOUNDS_Q99`: `clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1,
//! -1, 1)` where `mask` (the gripper is not normalised: it stays in {0,1}), and 0 for dims where
//! min == max.
//!
//! `proprio` is present only for datasets whose registry entry has a `proprio` spec
//! ([`super::proprio`]); OpenVLA writes zeros shaped like the action when a dataset has no state
//! keys, which carry no information, so the entry is left out instead. The proprio `mask` is
//! omitted (an empty mask means every dim is normalised, as OpenVLA's
//! `normalize_action_and_proprio` defaults a missing mask to all true).

use super::proprio::ProprioRows;
use super::transforms::{ActionOrder, ACTION_DIM, GRIPPER_DIM};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Added to the q01..q99 range (OpenVLA's epsilon).
const RANGE_EPS: f32 = 1e-8;
const Q_LOW: f64 = 0.01;
const Q_HIGH: f64 = 0.99;

/// Per-dimension statistics of one quantity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DimStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub max: Vec<f32>,
    pub min: Vec<f32>,
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    /// Dims that are normalised (false: passed through, e.g. the absolute gripper). Empty (and
    /// omitted from the JSON) means every dim, as for `proprio`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mask: Vec<bool>,
}

/// One dataset's entry in `norm_stats.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    pub action: DimStats,
    /// Statistics of the proprio rows (registry `proprio` spec), in the spec's order (not
    /// affected by `action_order`); absent for datasets without a spec and in older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio: Option<DimStats>,
    pub num_transitions: usize,
    pub num_trajectories: usize,
    /// Order of the action dims these statistics were computed in.
    #[serde(default)]
    pub action_order: ActionOrder,
}

/// `norm_stats.json`: dataset name → statistics.
pub type NormStats = BTreeMap<String, DatasetStats>;

/// numpy `quantile(..., method="linear")` of sorted values.
fn quantile_sorted(v: &[f32], q: f64) -> f32 {
    let h = (v.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let t = (h - lo as f64) as f32;
    let (a, b) = (v[lo], v[hi]);
    // numpy's _lerp: subtract from the upper end when t >= 0.5 (keeps monotonicity).
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

/// mean / std (ddof 0) / min / max / q01 / q99 per column of `n` rows of `dim` values;
/// `col(d)` returns column `d`.
fn dim_stats(n: usize, dim: usize, col: impl Fn(usize) -> Vec<f32>, mask: Vec<bool>) -> DimStats {
    let mut s = DimStats {
        mean: vec![],
        std: vec![],
        max: vec![],
        min: vec![],
        q01: vec![],
        q99: vec![],
        mask,
    };
    for d in 0..dim {
        let mut col = col(d);
        debug_assert_eq!(col.len(), n);
        let mean = col.iter().map(|&x| f64::from(x)).sum::<f64>() / n as f64;
        let var = col
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        col.sort_by(f32::total_cmp);
        s.mean.push(mean as f32);
        s.std.push(var.sqrt() as f32);
        s.min.push(col[0]);
        s.max.push(col[n - 1]);
        s.q01.push(quantile_sorted(&col, Q_LOW));
        s.q99.push(quantile_sorted(&col, Q_HIGH));
    }
    s
}

/// Statistics over standardised actions of every episode (`actions[e][t]`); `proprio` is left
/// `None` (see [`compute_proprio_stats`]).
pub fn compute_stats(
    episodes: &[Vec<[f32; ACTION_DIM]>],
    order: ActionOrder,
) -> Result<DatasetStats> {
    let n: usize = episodes.iter().map(Vec::len).sum();
    if n == 0 {
        return Err(Error::msg("no transitions to compute statistics over"));
    }
    let mask = (0..ACTION_DIM).map(|d| d != GRIPPER_DIM).collect();
    let col = |d: usize| episodes.iter().flatten().map(|a| a[d]).collect();
    Ok(DatasetStats {
        action: dim_stats(n, ACTION_DIM, col, mask),
        proprio: None,
        num_transitions: n,
        num_trajectories: episodes.len(),
        action_order: order,
    })
}

/// Statistics over the proprio rows of every episode (all dims normalised: empty mask). Every
/// episode must have the same width (`episodes[i]` is reported as episode i).
pub fn compute_proprio_stats(episodes: &[ProprioRows]) -> Result<DimStats> {
    let n: usize = episodes.iter().map(ProprioRows::len).sum();
    let Some(first) = episodes.first() else {
        return Err(Error::msg("no proprio rows to compute statistics over"));
    };
    if let Some((i, e)) = episodes
        .iter()
        .enumerate()
        .find(|(_, e)| e.dim != first.dim)
    {
        return Err(Error::msg(format!(
            "proprio: episode {i} has {} dims per step, episode 0 has {}",
            e.dim, first.dim
        )));
    }
    if n == 0 || first.dim == 0 {
        return Err(Error::msg("no proprio rows to compute statistics over"));
    }
    let dim = first.dim;
    let col = |d: usize| {
        episodes
            .iter()
            .flat_map(|e| e.data.iter().skip(d).step_by(dim).copied())
            .collect()
    };
    Ok(dim_stats(n, dim, col, Vec::new()))
}

impl DimStats {
    fn check(&self, a: &[f32]) {
        debug_assert_eq!(a.len(), self.q01.len());
    }

    /// Whether dim `d` is normalised (an empty mask: every dim).
    fn masked(&self, d: usize) -> bool {
        self.mask.get(d).copied().unwrap_or(true)
    }

    /// Bounds-q99 normalisation to [-1, 1] with clipping (OpenVLA BOUNDS_Q99).
    pub fn normalize(&self, a: &mut [f32]) {
        self.check(a);
        for (d, x) in a.iter_mut().enumerate() {
            if self.min[d] == self.max[d] {
                *x = 0.0;
            } else if self.masked(d) {
                let (lo, hi) = (self.q01[d], self.q99[d]);
                *x = (2.0 * (*x - lo) / (hi - lo + RANGE_EPS) - 1.0).clamp(-1.0, 1.0);
            }
        }
    }

    /// Inverse of [`normalize`](Self::normalize) for masked dims (`predict_action`):
    /// `0.5 (n + 1) (q99 - q01) + q01`.
    pub fn unnormalize(&self, a: &mut [f32]) {
        self.check(a);
        for (d, x) in a.iter_mut().enumerate() {
            if self.masked(d) {
                let (lo, hi) = (self.q01[d], self.q99[d]);
                *x = 0.5 * (*x + 1.0) * (hi - lo) + lo;
            }
        }
    }
}

/// Writes `norm_stats.json` atomically (temp file in the same directory, fsync, rename), so an
/// interrupted `videovla stats` never leaves a truncated file behind.
pub fn write_norm_stats(path: &Path, stats: &NormStats) -> Result<()> {
    let text = serde_json::to_string_pretty(stats).map_err(|e| Error::msg(e.to_string()))?;
    crate::util::fs::write_atomic(path, (text + "\n").as_bytes())
}

pub fn read_norm_stats(path: &Path) -> Result<NormStats> {
    crate::error::read_json(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear() {
        let v: Vec<f32> = (0..11).map(|x| x as f32).collect();
        assert_eq!(quantile_sorted(&v, 0.01), 0.1);
        assert_eq!(quantile_sorted(&v, 0.99), 9.9);
        assert_eq!(quantile_sorted(&[3.0], 0.5), 3.0);
    }

    #[test]
    fn normalize_roundtrip_and_clip() {
        let eps: Vec<Vec<[f32; 7]>> = vec![(0..100)
            .map(|i| {
                let x = i as f32 / 99.0;
                [x, -x, 2.0 * x, 0.5, x, x, (i % 2) as f32]
            })
            .collect()];
        let st = compute_stats(&eps, ActionOrder::TranslationFirst).unwrap();
        let mut a = [0.5, -0.5, 1.0, 0.5, 5.0, 0.5, 1.0];
        st.action.normalize(&mut a);
        assert!(a[0].abs() < 1e-5 && a[4] == 1.0, "{a:?}");
        assert_eq!(a[3], 0.0, "constant dim maps to 0");
        assert_eq!(a[6], 1.0, "gripper passes through");
        let mut b = [0.25, -0.25, 0.5, 0.5, 0.25, 0.25, 0.0];
        let orig = b;
        st.action.normalize(&mut b);
        st.action.unnormalize(&mut b);
        for d in [0, 1, 2, 4, 5, 6] {
            assert!((b[d] - orig[d]).abs() < 1e-5, "dim {d}: {b:?}");
        }
    }

    #[test]
    fn proprio_stats_serde_and_width_check() {
        // Two episodes of 2-D proprio: dim 0 = 0..=10, dim 1 constant.
        let rows = |r: std::ops::Range<i32>| ProprioRows {
            dim: 2,
            data: r.flat_map(|i| [i as f32, 3.0]).collect(),
        };
        let p = compute_proprio_stats(&[rows(0..4), rows(4..11)]).unwrap();
        assert_eq!(p.mean, vec![5.0, 3.0]);
        assert_eq!((p.min[0], p.max[0]), (0.0, 10.0));
        assert_eq!((p.q01[0], p.q99[0]), (0.1, 9.9));
        assert!(p.mask.is_empty());
        let bad = ProprioRows {
            dim: 3,
            data: vec![0.0; 3],
        };
        let e = compute_proprio_stats(&[rows(0..2), bad])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("episode 1 has 3 dims") && e.contains("episode 0 has 2"),
            "{e}"
        );

        let eps = vec![vec![[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 1.0]; 2]];
        let mut st = compute_stats(&eps, ActionOrder::TranslationFirst).unwrap();
        // Without proprio the JSON is the pre-proprio layout (older readers, checkpoints).
        let old = serde_json::to_value(&st).unwrap();
        assert!(old.get("proprio").is_none());
        assert_eq!(serde_json::from_value::<DatasetStats>(old).unwrap(), st);
        st.proprio = Some(p.clone());
        let v = serde_json::to_value(&st).unwrap();
        assert!(v["proprio"].get("mask").is_none(), "proprio mask omitted");
        assert_eq!(v["action"]["mask"].as_array().unwrap().len(), 7);
        let back: DatasetStats = serde_json::from_value(v).unwrap();
        assert_eq!(back, st);
        // An empty mask normalises every dim (OpenVLA's default mask).
        let mut x = [5.0, 3.0];
        p.normalize(&mut x);
        assert!(x[0].abs() < 1e-6, "the middle of q01..q99 -> 0: {x:?}");
        assert_eq!(x[1], 0.0, "constant dim -> 0");
    }
}
