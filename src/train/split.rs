//! The train / held-out split of one dataset's episodes (`data.holdout`): a whole
//! validation-only dataset, explicit episode indices, or a seeded fraction.

use crate::util::rng::SplitMix64;
use crate::{Error, Result};

/// Episode indices of one dataset, disjoint and together `0..n`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    pub train: Vec<usize>,
    pub held: Vec<usize>,
}

/// How the held-out episodes of a dataset are chosen.
#[derive(Debug, Clone, Copy)]
pub enum Holdout<'a> {
    /// The whole dataset validates (`data.holdout.datasets`).
    All,
    /// `data.holdout.episodes.<name>`.
    Episodes(&'a [usize]),
    /// `ceil(fraction n)` episodes (at most n - 1) drawn by a generator seeded by `seed`.
    Fraction { fraction: f64, seed: u64 },
}

/// Splits the `n` episodes of dataset `name`. Every episode held out of a training dataset is
/// an error, as is an explicit index past the end.
pub fn split_episodes(name: &str, n: usize, holdout: Holdout) -> Result<Split> {
    let held: Vec<usize> = match holdout {
        Holdout::All => (0..n).collect(),
        Holdout::Episodes(list) => {
            if let Some(&bad) = list.iter().find(|&&e| e >= n) {
                return Err(Error::field(
                    format!("data.holdout.episodes.{name}"),
                    bad,
                    format!("episode indices 0..{n}"),
                ));
            }
            list.to_vec()
        }
        Holdout::Fraction { fraction, seed } => {
            let k = ((fraction * n as f64).ceil() as usize).min(n.saturating_sub(1));
            let mut o: Vec<usize> = (0..n).collect();
            SplitMix64::new(seed).shuffle(&mut o);
            let mut h = o[..k].to_vec();
            h.sort();
            h
        }
    };
    let train: Vec<usize> = (0..n).filter(|e| !held.contains(e)).collect();
    if train.is_empty() && !matches!(holdout, Holdout::All) {
        return Err(Error::msg(format!(
            "dataset `{name}`: every episode is held out"
        )));
    }
    Ok(Split { train, held })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frac(fraction: f64, seed: u64) -> Holdout<'static> {
        Holdout::Fraction { fraction, seed }
    }

    #[test]
    fn fraction_split_is_seeded_disjoint_and_complete() {
        let a = split_episodes("d", 20, frac(0.25, 5)).unwrap();
        assert_eq!(a, split_episodes("d", 20, frac(0.25, 5)).unwrap());
        assert_eq!(a.held.len(), 5);
        assert!(a.held.iter().all(|e| !a.train.contains(e)), "{a:?}");
        let mut all: Vec<usize> = a.train.iter().chain(&a.held).copied().collect();
        all.sort();
        assert_eq!(all, (0..20).collect::<Vec<_>>());
        let b = split_episodes("d", 20, frac(0.25, 6)).unwrap();
        assert_ne!(a.held, b.held, "another seed holds out other episodes");
        // At least one episode always trains.
        let one = split_episodes("d", 1, frac(0.9, 0)).unwrap();
        assert_eq!((one.train, one.held), (vec![0], vec![]));
    }

    #[test]
    fn explicit_and_whole_dataset_holdouts() {
        let s = split_episodes("d", 4, Holdout::Episodes(&[3, 1])).unwrap();
        assert_eq!((s.train, s.held), (vec![0, 2], vec![3, 1]));
        let e = split_episodes("d", 4, Holdout::Episodes(&[4]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("data.holdout.episodes.d") && e.contains("0..4"),
            "{e}"
        );
        let e = split_episodes("d", 2, Holdout::Episodes(&[0, 1]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("every episode is held out"), "{e}");
        let v = split_episodes("d", 3, Holdout::All).unwrap();
        assert_eq!((v.train, v.held), (vec![], vec![0, 1, 2]));
    }
}
