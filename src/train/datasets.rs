//! The datasets of a run: opened per `data.datasets` / `data.holdout.datasets`, split into
//! train / held-out episodes, normalised by one statistics table, and drawn from by a seeded
//! random-access rule (a dataset by weight, an episode, a start step) through a bounded
//! episode cache.

use super::config::{DataSection, TrainConfig};
use super::seed::{self, mix};
use super::split::{split_episodes, Holdout};
use crate::data::loader::pick_weighted;
use crate::data::open::open_dataset;
use crate::data::registry::Registry;
use crate::data::rlds::{Episode, ReadOptions};
use crate::data::source::OpenedDataset;
use crate::data::stats::{
    dataset_stats, read_norm_stats, write_norm_stats, DimStats, NormStats, ProprioPolicy,
};
use crate::data::transforms::StdEpisode;
use crate::data::window::{make_windows, Window, WindowSpec};
use crate::util::rng::Rng;
use crate::{Error, Result};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One dataset of the run with its split.
pub struct DataSet {
    pub ds: OpenedDataset,
    pub train: Vec<usize>,
    pub held: Vec<usize>,
    pub weight: f64,
    /// Name of the `norm_stats` entry that normalises this dataset.
    pub stats_key: String,
}

impl DataSet {
    /// The held-out or the training episodes.
    fn pool(&self, held: bool) -> &[usize] {
        if held {
            &self.held
        } else {
            &self.train
        }
    }
}

/// Decoded episodes kept in memory (FIFO, at most `cap`).
pub struct EpisodeCache {
    map: HashMap<(usize, usize), Arc<(Episode, StdEpisode)>>,
    order: VecDeque<(usize, usize)>,
    cap: usize,
}

impl EpisodeCache {
    pub fn new(cap: usize) -> Self {
        Self {
            map: HashMap::new(),
            order: VecDeque::new(),
            cap,
        }
    }

    /// Episode `e` of dataset `d`, read through `read` on a miss.
    pub fn get(
        &mut self,
        key: (usize, usize),
        read: impl FnOnce() -> Result<(Episode, StdEpisode)>,
    ) -> Result<Arc<(Episode, StdEpisode)>> {
        if let Some(x) = self.map.get(&key) {
            return Ok(x.clone());
        }
        let x = Arc::new(read()?);
        if self.cap > 0 {
            if self.order.len() >= self.cap {
                if let Some(old) = self.order.pop_front() {
                    self.map.remove(&old);
                }
            }
            self.order.push_back(key);
            self.map.insert(key, x.clone());
        }
        Ok(x)
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.map.len()
    }
}

/// The data side of a run.
pub struct Datasets {
    pub sets: Vec<DataSet>,
    pub stats: NormStats,
    pub spec: WindowSpec,
    cache: EpisodeCache,
}

/// The window spec of a recipe.
pub fn window_spec(r: &TrainConfig) -> Result<WindowSpec> {
    let (height, width) = r.config.image_size();
    let spec = WindowSpec {
        num_frames: r.config.model.sample_frames,
        frame_stride: r.data.window.frame_stride,
        action_chunk: r.data.window.action_chunk,
        height,
        width,
        action_order: r.data.window.action_order,
    };
    spec.validate()?;
    Ok(spec)
}

impl Datasets {
    /// Opens and splits the datasets; the statistics come from `saved` (a resumed checkpoint's
    /// `norm_stats.json`), else [`resolve_stats`].
    pub fn open(r: &TrainConfig, saved: Option<&Path>) -> Result<Self> {
        Self::open_section(&r.data, r.seed, window_spec(r)?, saved)
    }

    /// [`Self::open`] from a data section, the run seed (it draws the held-out fraction) and
    /// the window spec (also what `videovla train-vae` reads its clips through).
    pub fn open_section(
        data: &DataSection,
        seed: u64,
        spec: WindowSpec,
        saved: Option<&Path>,
    ) -> Result<Self> {
        let registry = Registry::load(data.registry.as_deref().map(Path::new))?;
        let entries = data
            .datasets
            .iter()
            .map(|d| (d, false))
            .chain(data.holdout.datasets.iter().map(|d| (d, true)));
        let mut sets = Vec::new();
        for (i, (d, val_only)) in entries.enumerate() {
            let dir = PathBuf::from(d.path.as_deref().unwrap_or(&data.root));
            let ds = open_dataset(&dir, &d.name, &registry, ReadOptions::default())?;
            let n = ds.num_episodes();
            if n == 0 {
                return Err(Error::msg(format!("dataset `{}` has no episodes", d.name)));
            }
            let holdout = match data.holdout.episodes.get(&ds.name) {
                _ if val_only => Holdout::All,
                Some(list) => Holdout::Episodes(list),
                None => Holdout::Fraction {
                    fraction: data.holdout.fraction,
                    seed: mix(&[seed, seed::SPLIT, i as u64]),
                },
            };
            let s = split_episodes(&ds.name, n, holdout)?;
            tracing::info!(
                "{}: {n} episodes ({} train, {} held out: {:?})",
                ds.name,
                s.train.len(),
                s.held.len(),
                s.held
            );
            sets.push(DataSet {
                stats_key: d.stats.clone().unwrap_or_else(|| ds.name.clone()),
                ds,
                train: s.train,
                held: s.held,
                weight: d.weight,
            });
        }
        let stats = match saved {
            Some(p) => read_norm_stats(p)?,
            None => resolve_stats(data, &sets)?,
        };
        if let Some(s) = sets.iter().find(|s| !stats.contains_key(&s.stats_key)) {
            return Err(Error::msg(format!(
                "dataset `{}` is normalised by the statistics of `{}`, which is not a training dataset",
                s.ds.name, s.stats_key
            )));
        }
        Ok(Self {
            sets,
            stats,
            spec,
            cache: EpisodeCache::new(data.episode_cache),
        })
    }

    /// Action statistics that normalise `dataset`.
    pub fn stats_of(&self, dataset: &str) -> Option<&DimStats> {
        let key = self
            .sets
            .iter()
            .find(|s| s.ds.name == dataset)
            .map_or(dataset, |s| s.stats_key.as_str());
        self.stats.get(key).map(|s| &s.action)
    }

    /// The window of a seeded draw over the train or held-out episodes: a dataset by weight
    /// among those with episodes in the pool, an episode and a start step uniformly; its frames
    /// only if `decode(dataset, episode, start)`.
    pub fn draw(
        &mut self,
        seed: u64,
        held: bool,
        decode: &dyn Fn(&str, usize, usize) -> bool,
    ) -> Result<Window> {
        let mut r = Rng::new(seed);
        let w: Vec<f64> = self
            .sets
            .iter()
            .map(|s| {
                if s.pool(held).is_empty() {
                    0.0
                } else {
                    s.weight
                }
            })
            .collect();
        let d = pick_weighted(&w, r.uniform())
            .ok_or_else(|| Error::msg("no episodes to draw windows from"))?;
        let pool = self.sets[d].pool(held);
        let e = pool[r.range(0, pool.len())];
        let name = self.sets[d].ds.name.clone();
        let mut w =
            self.episode_windows(d, e, |n| vec![r.range(0, n)], &|t| decode(&name, e, t))?;
        w.pop().ok_or_else(|| {
            Error::msg(format!(
                "{} episode {e}: no window drawn",
                self.sets[d].ds.name
            ))
        })
    }

    /// The windows of episode `e` of dataset `d` (index into `sets`) starting at the steps
    /// `starts(n)` picks, `n` being the episode's step count (>= 1); those whose start `decode`
    /// rejects come without their frames.
    pub fn episode_windows(
        &mut self,
        d: usize,
        e: usize,
        starts: impl FnOnce(usize) -> Vec<usize>,
        decode: &dyn Fn(usize) -> bool,
    ) -> Result<Vec<Window>> {
        let set = &self.sets[d];
        let ep = self.cache.get((d, e), || set.ds.episode(e))?;
        let (raw, std) = (&ep.0, &ep.1);
        let n = std.actions.len();
        if n == 0 {
            return Err(Error::msg(format!(
                "{} episode {e} has no steps",
                set.ds.name
            )));
        }
        let st = self.stats.get(&set.stats_key).map(|x| &x.action);
        let s = &set.ds;
        make_windows(
            &s.name,
            e,
            raw,
            std,
            &s.config.image_key,
            &s.config.instruction_key,
            &self.spec,
            st,
            &starts(n),
            decode,
        )
    }
}

/// The statistics of a fresh run: read from `data.norm_stats` when that file exists, else
/// computed once over each dataset's training episodes (no frames are decoded) and, when
/// `data.norm_stats` names a file, written there for the next run.
pub fn resolve_stats(data: &DataSection, sets: &[DataSet]) -> Result<NormStats> {
    let file = data.norm_stats.as_deref().map(Path::new);
    let given = match file {
        Some(p) if p.is_file() => Some(read_norm_stats(p)?),
        _ => None,
    };
    let mut stats = NormStats::new();
    for set in sets {
        let name = &set.ds.name;
        if set.stats_key != *name || set.train.is_empty() {
            continue;
        }
        let st = match &given {
            Some(g) => g
                .get(name)
                .cloned()
                .ok_or_else(|| Error::msg(format!("data.norm_stats has no entry for `{name}`")))?,
            None => dataset_stats(
                &set.ds,
                set.train.iter().copied(),
                data.window.action_order,
                ProprioPolicy::Skip,
                false,
                &|| {},
            )?,
        };
        stats.insert(name.clone(), st);
    }
    if let (Some(p), None) = (file, &given) {
        write_norm_stats(p, &stats)?;
        tracing::info!(
            "norm stats written to {} (read from there next time)",
            p.display()
        );
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::rlds::Episode;

    #[test]
    fn episode_cache_is_bounded_fifo() {
        let mut c = EpisodeCache::new(2);
        let reads = std::cell::Cell::new(0);
        let read = || {
            reads.set(reads.get() + 1);
            let raw = Episode {
                num_steps: 0,
                steps: Default::default(),
                meta: Default::default(),
            };
            let std = StdEpisode {
                actions: vec![],
                source_steps: vec![],
            };
            Ok((raw, std))
        };
        for key in [(0, 0), (0, 1), (0, 0), (1, 0), (0, 1), (0, 0)] {
            c.get(key, read).unwrap();
        }
        // Hit on the second (0, 0); (1, 0) evicts (0, 0), then (0, 1) is still held and
        // (0, 0) is read again, evicting (0, 1).
        assert_eq!(reads.get(), 4);
        assert_eq!(c.len(), 2);
        let mut none = EpisodeCache::new(0);
        none.get((0, 0), read).unwrap();
        none.get((0, 0), read).unwrap();
        assert_eq!((reads.get(), none.len()), (6, 0));
    }
}
