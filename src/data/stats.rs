//! Action statistics and OpenVLA's bounds-q99 normalisation.
//!
//! Statistics mirror OpenVLA `get_dataset_statistics` (`prismatic/vla/datasets/rlds/utils/
//! data_utils.py`: mean, std (ddof 0), min, max, q01, q99 over all standardised transitions);
//! the file layout mirrors its `dataset_statistics.json`: `{name: {action: {..., mask},
//! num_transitions, num_trajectories}}`. Normalisation is `NormalizationType.BOUNDS_Q99`:
//! `clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)` where `mask` (the gripper is not
//! normalised: it stays in {0,1}), and 0 for dims where min == max.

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
    /// Dims that are normalised (false: passed through, e.g. the absolute gripper).
    pub mask: Vec<bool>,
}

/// One dataset's entry in `norm_stats.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    pub action: DimStats,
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

/// Statistics over standardised actions of every episode (`actions[e][t]`).
pub fn compute_stats(
    episodes: &[Vec<[f32; ACTION_DIM]>],
    order: ActionOrder,
) -> Result<DatasetStats> {
    let n: usize = episodes.iter().map(Vec::len).sum();
    if n == 0 {
        return Err(Error::msg("no transitions to compute statistics over"));
    }
    let mut s = DimStats {
        mean: vec![],
        std: vec![],
        max: vec![],
        min: vec![],
        q01: vec![],
        q99: vec![],
        mask: (0..ACTION_DIM).map(|d| d != GRIPPER_DIM).collect(),
    };
    for d in 0..ACTION_DIM {
        let mut col: Vec<f32> = episodes.iter().flatten().map(|a| a[d]).collect();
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
    Ok(DatasetStats {
        action: s,
        num_transitions: n,
        num_trajectories: episodes.len(),
        action_order: order,
    })
}

impl DimStats {
    fn check(&self, a: &[f32]) {
        debug_assert_eq!(a.len(), self.q01.len());
    }

    /// Bounds-q99 normalisation to [-1, 1] with clipping (OpenVLA BOUNDS_Q99).
    pub fn normalize(&self, a: &mut [f32]) {
        self.check(a);
        for (d, x) in a.iter_mut().enumerate() {
            if self.min[d] == self.max[d] {
                *x = 0.0;
            } else if self.mask[d] {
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
            if self.mask[d] {
                let (lo, hi) = (self.q01[d], self.q99[d]);
                *x = 0.5 * (*x + 1.0) * (hi - lo) + lo;
            }
        }
    }
}

pub fn write_norm_stats(path: &Path, stats: &NormStats) -> Result<()> {
    let text = serde_json::to_string_pretty(stats).map_err(|e| Error::msg(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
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
}
