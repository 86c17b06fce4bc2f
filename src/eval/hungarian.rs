//! Minimum-cost assignment (the Hungarian algorithm, Kuhn–Munkres with row/column potentials and
//! shortest augmenting paths, O(n² m)) on a dense `f64` cost matrix (an `ndarray` view, so a
//! tall matrix is solved through its transpose without a copy).
//!
//! Our own ~60 lines rather than `pathfinding::kuhn_munkres`: that one needs `Ord` weights (float
//! costs scaled to integers, losing precision) and a maximisation flip, for a dependency we would
//! use once.

use crate::{Error, Result};
use ndarray::ArrayView2;

/// Assigns each row of an `n x m` cost matrix (any n, m) to a distinct column so the total cost
/// is minimal; returns `(row, col)` pairs, `min(n, m)` of them, sorted by row.
pub fn assign(cost: ArrayView2<f64>) -> Result<Vec<(usize, usize)>> {
    if let Some(((i, j), c)) = cost.indexed_iter().find(|(_, c)| !c.is_finite()) {
        return Err(Error::msg(format!(
            "assignment: cost[{i}][{j}] = {c} is not finite"
        )));
    }
    let (n, m) = cost.dim();
    if n == 0 || m == 0 {
        return Ok(Vec::new());
    }
    if n > m {
        // The shortest-path formulation needs rows <= columns: solve the transpose.
        let mut p: Vec<(usize, usize)> =
            assign(cost.t())?.into_iter().map(|(c, r)| (r, c)).collect();
        p.sort_unstable();
        return Ok(p);
    }
    // Rows/cols 1-based inside, 0 = the virtual start column (e-maxx formulation).
    let c = |i: usize, j: usize| cost[[i - 1, j - 1]];
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; m + 1]);
    let mut owner = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        owner[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = owner[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let cur = c(i0, j) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[owner[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if owner[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            owner[j0] = owner[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = (1..=m)
        .filter(|&j| owner[j] != 0)
        .map(|j| (owner[j] - 1, j - 1))
        .collect();
    pairs.sort_unstable();
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array2};

    fn total(cost: &Array2<f64>, p: &[(usize, usize)]) -> f64 {
        p.iter().map(|&(i, j)| cost[[i, j]]).sum()
    }

    /// Every injective map of the smaller side into the larger.
    fn brute(cost: ArrayView2<f64>) -> f64 {
        fn rec(cost: ArrayView2<f64>, i: usize, used: &mut Vec<bool>) -> f64 {
            if i == cost.nrows() {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..cost.ncols() {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[[i, j]] + rec(cost, i + 1, used));
                    used[j] = false;
                }
            }
            best
        }
        let cost = if cost.nrows() <= cost.ncols() {
            cost
        } else {
            cost.reversed_axes()
        };
        rec(cost, 0, &mut vec![false; cost.ncols()])
    }

    #[test]
    fn matches_brute_force() {
        // A small LCG so the test needs no rand crate and is reproducible.
        let mut s: u64 = 0x9E3779B97F4A7C15;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        for trial in 0..200 {
            let n = 1 + trial % 6;
            let m = 1 + (trial / 6) % 6;
            let cost = Array2::from_shape_simple_fn((n, m), || {
                let x = next();
                // Some ties and negative costs too.
                if trial % 3 == 0 {
                    (x * 4.0).floor() - 1.0
                } else {
                    x * 10.0 - 3.0
                }
            });
            let p = assign(cost.view()).unwrap();
            assert_eq!(p.len(), n.min(m));
            let mut rows: Vec<_> = p.iter().map(|x| x.0).collect();
            let mut cols: Vec<_> = p.iter().map(|x| x.1).collect();
            rows.dedup();
            cols.sort_unstable();
            cols.dedup();
            assert_eq!((rows.len(), cols.len()), (n.min(m), n.min(m)));
            let want = brute(cost.view());
            assert!(
                (total(&cost, &p) - want).abs() < 1e-9,
                "{n}x{m}: {p:?} vs {want}"
            );
        }
    }

    #[test]
    fn hand_checked_and_errors() {
        // The classic 3x3 example: optimum 5 (row0->col1, row1->col0, row2->col2).
        let c = array![[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]];
        assert_eq!(assign(c.view()).unwrap(), vec![(0, 1), (1, 0), (2, 2)]);
        // A tall matrix is solved through its transpose.
        assert_eq!(assign(c.t()).unwrap(), vec![(0, 1), (1, 0), (2, 2)]);
        let e = assign(array![[1.0, f64::NAN]].view())
            .unwrap_err()
            .to_string();
        assert!(e.contains("cost[0][1] = NaN"), "{e}");
        assert!(assign(Array2::<f64>::zeros((0, 4)).view())
            .unwrap()
            .is_empty());
    }
}
