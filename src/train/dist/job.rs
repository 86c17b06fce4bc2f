//! A rank's place in a data-parallel job: torchrun's variables ([`DistConfig`]), the
//! collective ([`GradReducer`]) and the rank's share of the sample stream and noise seeds
//! ([`Shard`]).

use crate::train::seed::{self, mix};
use crate::{Error, Result};
use candle_core::Tensor;
use std::ops::Range;

/// torchrun's names for a process's place in the job.
pub const RANK_VAR: &str = "RANK";
pub const WORLD_SIZE_VAR: &str = "WORLD_SIZE";
pub const LOCAL_RANK_VAR: &str = "LOCAL_RANK";

/// This process's place in a data-parallel job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DistConfig {
    /// 0 .. world_size; rank 0 writes the run directory.
    pub rank: usize,
    pub world_size: usize,
    /// The GPU index on this machine (the default device is `cuda:LOCAL_RANK`).
    pub local_rank: usize,
}

impl DistConfig {
    /// From the environment: None when none of the three variables is set (one process).
    pub fn from_env() -> Result<Option<Self>> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// From `get(name)`; a partial or inconsistent set is an error naming the variable.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>> {
        let names = [RANK_VAR, WORLD_SIZE_VAR, LOCAL_RANK_VAR];
        let vals: Vec<Option<String>> = names.iter().map(|n| get(n)).collect();
        if vals.iter().all(Option::is_none) {
            return Ok(None);
        }
        let mut parsed = [0usize; 3];
        for (i, name) in names.iter().enumerate() {
            let set: Vec<&str> = names
                .iter()
                .zip(&vals)
                .filter(|(_, v)| v.is_some())
                .map(|(n, _)| *n)
                .collect();
            let v = vals[i].as_deref().ok_or_else(|| {
                Error::msg(format!(
                    "{} set but {name} missing: a data-parallel rank needs RANK, WORLD_SIZE and \
                     LOCAL_RANK (as torchrun sets them), or none of them for one process",
                    set.join(", ")
                ))
            })?;
            parsed[i] = v.trim().parse().map_err(|_| {
                Error::msg(format!("{name}=`{v}`: expected a non-negative integer"))
            })?;
        }
        let [rank, world_size, local_rank] = parsed;
        if world_size == 0 {
            return Err(Error::msg("WORLD_SIZE=0: expected at least 1 process"));
        }
        if rank >= world_size {
            return Err(Error::msg(format!(
                "RANK={rank} with WORLD_SIZE={world_size}: expected a rank in 0..{world_size}"
            )));
        }
        if local_rank >= world_size {
            return Err(Error::msg(format!(
                "LOCAL_RANK={local_rank} with WORLD_SIZE={world_size}: expected a local rank \
                 below the world size"
            )));
        }
        Ok(Some(Self {
            rank,
            world_size,
            local_rank,
        }))
    }

    pub fn shard(&self) -> Shard {
        Shard {
            rank: self.rank,
            world_size: self.world_size,
        }
    }
}

/// Sums tensors element-wise over the ranks of a job. Every rank calls it with tensors of the
/// same shape, dtype and order (a collective: a rank that skips a call stalls the others).
pub trait GradReducer {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// The sum over the ranks of a contiguous 1-D F32 or F64 tensor on this rank's device.
    fn all_reduce_sum(&self, t: &Tensor) -> Result<Tensor>;
}

/// A rank's part of the sample stream and of the noise seeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub rank: usize,
    pub world_size: usize,
}

impl Shard {
    /// One process.
    pub const SINGLE: Shard = Shard {
        rank: 0,
        world_size: 1,
    };

    pub fn of(reducer: Option<&dyn GradReducer>) -> Self {
        reducer.map_or(Self::SINGLE, |r| Self {
            rank: r.rank(),
            world_size: r.world_size(),
        })
    }

    /// How far the global stream advances per micro-batch of `batch` samples per rank.
    pub fn stride(&self, batch: usize) -> u64 {
        (self.world_size * batch) as u64
    }

    /// This rank's samples of the micro-batch whose global part starts at stream sample
    /// `first`: the ranks' windows tile `first .. first + stride`, in rank order, so the job
    /// draws the samples one process with batch `world_size · batch` would.
    pub fn samples(&self, first: u64, batch: usize) -> Range<u64> {
        let lo = first + (self.rank * batch) as u64;
        lo..lo + batch as u64
    }

    /// Noise seed of micro-batch `micro` of optimiser step `step`: the global micro-batch slot
    /// `micro · world_size + rank`, so one process keeps its seeds and no two ranks share one.
    pub fn step_seed(&self, seed: u64, step: usize, micro: usize) -> u64 {
        let slot = (micro * self.world_size + self.rank) as u64;
        mix(&[seed, seed::STEP, step as u64, slot])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::{TimestepSampling, TrainingObjective};
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> Result<Option<DistConfig>> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        DistConfig::from_lookup(|k| m.get(k).cloned())
    }

    #[test]
    fn the_environment_gives_the_rank_or_a_clear_error() {
        assert_eq!(env(&[]).unwrap(), None);
        let c = env(&[("RANK", "1"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "1")]).unwrap();
        assert_eq!(
            c,
            Some(DistConfig {
                rank: 1,
                world_size: 2,
                local_rank: 1
            })
        );
        let cases: &[(&[(&str, &str)], &str)] = &[
            (&[("RANK", "0"), ("WORLD_SIZE", "2")], "LOCAL_RANK missing"),
            (&[("LOCAL_RANK", "0")], "RANK missing"),
            (
                &[("RANK", "x"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "0")],
                "RANK=`x`",
            ),
            (
                &[("RANK", "2"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "0")],
                "RANK=2 with WORLD_SIZE=2",
            ),
            (
                &[("RANK", "0"), ("WORLD_SIZE", "0"), ("LOCAL_RANK", "0")],
                "WORLD_SIZE=0",
            ),
            (
                &[("RANK", "0"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "-1")],
                "LOCAL_RANK=`-1`",
            ),
        ];
        for (pairs, want) in cases {
            let e = env(pairs).unwrap_err().to_string();
            assert!(e.contains(want), "{pairs:?}: `{e}` lacks `{want}`");
        }
    }

    /// The trainer's walk over the stream: per step, `grad_accum` micro-batches each advancing
    /// the global counter by the stride.
    fn drawn(shard: Shard, batch: usize, steps: usize, accum: usize) -> Vec<u64> {
        let mut samples = 0u64;
        let mut out = Vec::new();
        for _ in 0..steps * accum {
            out.extend(shard.samples(samples, batch));
            samples += shard.stride(batch);
        }
        out
    }

    #[test]
    fn the_rank_streams_tile_the_single_process_stream() {
        for (world, batch, accum) in [(2, 3, 1), (3, 2, 2), (4, 1, 3), (5, 2, 1)] {
            let single = drawn(Shard::SINGLE, world * batch, 4, accum);
            let ranks: Vec<Vec<u64>> = (0..world)
                .map(|rank| {
                    drawn(
                        Shard {
                            rank,
                            world_size: world,
                        },
                        batch,
                        4,
                        accum,
                    )
                })
                .collect();
            // Each micro-batch: the ranks' windows in rank order are the single one's.
            let per = single.len() / (4 * accum);
            for m in 0..4 * accum {
                let joined: Vec<u64> = ranks
                    .iter()
                    .flat_map(|r| r[m * batch..(m + 1) * batch].to_vec())
                    .collect();
                assert_eq!(joined, single[m * per..(m + 1) * per], "world {world}");
            }
            let mut all: Vec<u64> = ranks.concat();
            all.sort_unstable();
            assert_eq!(all, single, "world {world}: union differs");
        }
    }

    #[test]
    fn one_process_keeps_its_noise_seeds_and_ranks_never_share_one() {
        for (step, micro) in [(0, 0), (7, 1), (3, 2)] {
            assert_eq!(
                Shard::SINGLE.step_seed(42, step, micro),
                mix(&[42, seed::STEP, step as u64, micro as u64])
            );
        }
        let mut seen = std::collections::BTreeSet::new();
        for rank in 0..4 {
            let s = Shard {
                rank,
                world_size: 4,
            };
            for micro in 0..3 {
                assert!(
                    seen.insert(s.step_seed(42, 5, micro)),
                    "rank {rank} micro {micro}"
                );
            }
        }
    }

    /// `DiscreteSampling(uniform_sampling=True)`: the ranks' strata partition [0, T), each
    /// stratum drawn by the same number of ranks (all ranks share [0, T) when no group count
    /// above 1 divides both T and the world size, as the release does).
    #[test]
    fn stratified_timesteps_cover_the_schedule() {
        for t in [1000, 999, 96] {
            let d = crate::config::DiffusionSection {
                num_train_timesteps: t,
                ..Default::default()
            };
            let mut o = TrainingObjective::from_config(&d).unwrap();
            assert_eq!(o.timestep_range().unwrap(), (0, t));
            for world in [1, 2, 3, 4, 6, 7, 8, 16, 32, 48] {
                let ranges: Vec<(usize, usize)> = (0..world)
                    .map(|rank| {
                        o.sampling = TimestepSampling::Stratified {
                            rank,
                            world_size: world,
                        };
                        o.timestep_range().unwrap()
                    })
                    .collect();
                let mut strata = ranges.clone();
                strata.sort_unstable();
                strata.dedup();
                let mut next = 0;
                for &(lo, hi) in &strata {
                    assert_eq!(
                        lo, next,
                        "T {t} world {world}: {strata:?} leave a gap or overlap"
                    );
                    assert!(hi > lo);
                    next = hi;
                }
                assert_eq!(next, t, "T {t} world {world}: {strata:?} do not reach {t}");
                let per: Vec<usize> = strata
                    .iter()
                    .map(|s| ranges.iter().filter(|r| *r == s).count())
                    .collect();
                assert!(
                    per.iter().all(|&n| n == per[0]),
                    "T {t} world {world}: {per:?}"
                );
                if t % world == 0 {
                    assert_eq!(strata.len(), world, "T {t} world {world}: one stratum each");
                }
            }
        }
        let mut o = TrainingObjective::from_config(&Default::default()).unwrap();
        let t = o.timestep_range().unwrap().1;
        // Contiguous strata in rank order (rank 0 draws the lowest timesteps).
        o.sampling = TimestepSampling::Stratified {
            rank: 1,
            world_size: 2,
        };
        assert_eq!(o.timestep_range().unwrap(), (t / 2, t));
    }
}
