//! A deterministic, bounded training stream: a seeded weighted mixture over datasets, decoded
//! on a small worker pool running ahead of the consumer.
//!
//! Job k (one episode visit: dataset, episode, start steps) is planned from the seed alone and
//! goes to worker k mod W; the consumer takes results round-robin, so the order of windows is
//! the same for any timing. Memory is bounded: at most `buffer` jobs are in flight (queued or
//! done but not consumed), i.e. about `buffer x windows_per_episode x WindowSpec::window_bytes()`
//! (49x3x256x256 f32 = 38.5 MB per window at the default spec).

use super::augment::{augment_windows, AugmentConfig};
use super::source::OpenedDataset;
use super::stats::NormStats;
use super::window::{make_windows, Window, WindowSpec};
use crate::util::rng::SplitMix64;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    pub seed: u64,
    /// Decoding threads.
    pub workers: usize,
    /// Episode visits in flight ahead of the consumer (bounds memory; see the module doc).
    pub buffer: usize,
    /// Windows drawn per episode visit (random start steps); 0 = every start step, in order.
    pub windows_per_episode: usize,
    /// Stop after this many episode visits (None: endless epochs).
    pub max_visits: Option<usize>,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            workers: 2,
            buffer: 4,
            windows_per_episode: 1,
            max_visits: None,
        }
    }
}

/// The index drawn by `u` in [0, 1) from `weights` (entries <= 0 are never drawn); `None`
/// when no weight is positive. Each positive weight owns a slice of [0, 1) proportional to it,
/// in order; rounding past the end falls to the last positive entry. This is the one weighted
/// draw of the data side: the loader's planner, the trainer's windows and its latent cache.
pub fn pick_weighted(weights: &[f64], u: f64) -> Option<usize> {
    let total: f64 = weights.iter().filter(|w| **w > 0.0).sum();
    let last = weights.iter().rposition(|w| *w > 0.0)?;
    let mut acc = 0.0;
    for (i, w) in weights.iter().enumerate() {
        if *w > 0.0 {
            acc += w / total;
            if u < acc {
                return Some(i);
            }
        }
    }
    Some(last)
}

/// One dataset of the mixture.
pub struct MixtureEntry {
    pub dataset: Arc<OpenedDataset>,
    pub weight: f64,
}

#[derive(Debug, Clone)]
struct Job {
    ds: usize,
    episode: usize,
    /// Seed for the start steps of this visit.
    seed: u64,
}

/// Plans job k from the seed: dataset by weight, then the next episode of that dataset's
/// shuffled epoch order.
struct Planner {
    rng: SplitMix64,
    weights: Vec<f64>,
    orders: Vec<Vec<usize>>,
    cursors: Vec<usize>,
}

impl Planner {
    fn new(seed: u64, sizes: &[usize], weights: &[f64]) -> Self {
        Self {
            rng: SplitMix64::new(seed),
            weights: weights.to_vec(),
            orders: sizes.iter().map(|_| Vec::new()).collect(),
            cursors: sizes.to_vec(),
        }
    }
    fn next(&mut self, sizes: &[usize]) -> Job {
        let u = self.rng.f64();
        let ds = pick_weighted(&self.weights, u).expect("mixture weights are > 0");
        if self.cursors[ds] >= sizes[ds] {
            let mut o: Vec<usize> = (0..sizes[ds]).collect();
            self.rng.shuffle(&mut o);
            self.orders[ds] = o;
            self.cursors[ds] = 0;
        }
        let episode = self.orders[ds][self.cursors[ds]];
        self.cursors[ds] += 1;
        Job {
            ds,
            episode,
            seed: self.rng.next_u64(),
        }
    }
}

/// Window starts for one visit.
fn starts(n: usize, k: usize, seed: u64) -> Vec<usize> {
    if k == 0 {
        return (0..n).collect();
    }
    let mut r = SplitMix64::new(seed);
    (0..k).map(|_| r.below(n)).collect()
}

fn run_job(
    mix: &[MixtureEntry],
    stats: &NormStats,
    spec: &WindowSpec,
    per_ep: usize,
    augment: &AugmentConfig,
    job: &Job,
) -> Result<Vec<Window>> {
    let d = &mix[job.ds].dataset;
    let (raw, std) = d.episode(job.episode)?;
    let st = stats.get(&d.name).map(|s| &s.action);
    let s = starts(std.actions.len(), per_ep, job.seed);
    let mut windows = make_windows(
        &d.name,
        job.episode,
        &raw,
        &std,
        &d.config.image_key,
        &d.config.instruction_key,
        spec,
        st,
        &s,
        &|_| true,
    )?;
    augment_windows(&mut windows, spec, augment, job.seed);
    Ok(windows)
}

/// The stream of windows; dropping it stops the workers.
pub struct Loader {
    results: Vec<Receiver<Result<Vec<Window>>>>,
    next_worker: usize,
    pending: std::vec::IntoIter<Window>,
    handles: Vec<JoinHandle<()>>,
    visits_left: Option<usize>,
}

impl Loader {
    /// Starts the workers. `stats` normalises each dataset's actions by its own entry (datasets
    /// without one are left raw).
    pub fn new(
        mix: Vec<MixtureEntry>,
        stats: NormStats,
        spec: WindowSpec,
        cfg: &LoaderConfig,
    ) -> Result<Self> {
        Self::with_augment(mix, stats, spec, cfg, AugmentConfig::default())
    }

    /// [`Loader::new`] with image augmentation ([`super::augment`]; off unless
    /// `augment.enabled`): one parameter set per window, drawn from the visit's seed.
    pub fn with_augment(
        mix: Vec<MixtureEntry>,
        stats: NormStats,
        spec: WindowSpec,
        cfg: &LoaderConfig,
        augment: AugmentConfig,
    ) -> Result<Self> {
        spec.validate()?;
        augment.validate()?;
        let augment = Arc::new(augment);
        if mix.is_empty()
            || mix
                .iter()
                .any(|m| m.weight.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater))
        {
            return Err(Error::msg(
                "mixture needs at least one dataset, every weight > 0",
            ));
        }
        if let Some(m) = mix.iter().find(|m| m.dataset.num_episodes() == 0) {
            return Err(Error::msg(format!(
                "dataset `{}` has no episodes",
                m.dataset.name
            )));
        }
        let workers = cfg.workers.max(1);
        let per_worker = cfg.buffer.max(1).div_ceil(workers);
        let sizes: Vec<usize> = mix.iter().map(|m| m.dataset.num_episodes()).collect();
        let weights: Vec<f64> = mix.iter().map(|m| m.weight).collect();
        let mix = Arc::new(mix);
        let stats = Arc::new(stats);
        let spec = Arc::new(spec);
        let mut job_txs: Vec<SyncSender<Job>> = Vec::new();
        let mut results = Vec::new();
        let mut handles = Vec::new();
        for _ in 0..workers {
            let (jtx, jrx) = sync_channel::<Job>(per_worker);
            let (rtx, rrx) = sync_channel::<Result<Vec<Window>>>(per_worker);
            let (mix, stats, spec) = (mix.clone(), stats.clone(), spec.clone());
            let augment = augment.clone();
            let per_ep = cfg.windows_per_episode;
            handles.push(std::thread::spawn(move || {
                for job in jrx {
                    let r = run_job(&mix, &stats, &spec, per_ep, &augment, &job);
                    if rtx.send(r).is_err() {
                        return;
                    }
                }
            }));
            job_txs.push(jtx);
            results.push(rrx);
        }
        let seed = cfg.seed;
        let max = cfg.max_visits;
        handles.push(std::thread::spawn(move || {
            let mut planner = Planner::new(seed, &sizes, &weights);
            let mut k = 0usize;
            while max.is_none_or(|m| k < m) {
                let job = planner.next(&sizes);
                if job_txs[k % job_txs.len()].send(job).is_err() {
                    return;
                }
                k += 1;
            }
        }));
        Ok(Self {
            results,
            next_worker: 0,
            pending: Vec::new().into_iter(),
            handles,
            visits_left: cfg.max_visits,
        })
    }

    /// The planned (dataset index, episode) sequence for `seed` (for inspection and tests).
    pub fn plan(seed: u64, sizes: &[usize], weights: &[f64], n: usize) -> Vec<(usize, usize)> {
        let mut p = Planner::new(seed, sizes, weights);
        (0..n)
            .map(|_| {
                let j = p.next(sizes);
                (j.ds, j.episode)
            })
            .collect()
    }
}

impl Iterator for Loader {
    type Item = Result<Window>;
    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(w) = self.pending.next() {
                return Some(Ok(w));
            }
            if self.visits_left == Some(0) {
                return None;
            }
            let r = self.results[self.next_worker].recv().ok()?;
            self.next_worker = (self.next_worker + 1) % self.results.len();
            if let Some(v) = &mut self.visits_left {
                *v -= 1;
            }
            match r {
                Ok(ws) => self.pending = ws.into_iter(),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the result channels makes workers exit on their next send; the planner
        // exits when the job channels close.
        self.results.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_is_seeded_and_weighted() {
        let a = Loader::plan(7, &[3, 5], &[1.0, 3.0], 400);
        assert_eq!(a, Loader::plan(7, &[3, 5], &[1.0, 3.0], 400));
        assert_ne!(a, Loader::plan(8, &[3, 5], &[1.0, 3.0], 400));
        let frac = a.iter().filter(|x| x.0 == 1).count() as f64 / a.len() as f64;
        assert!((frac - 0.75).abs() < 0.08, "{frac}");
        // Each epoch of a dataset visits every episode once.
        let first3: Vec<usize> = a.iter().filter(|x| x.0 == 0).take(3).map(|x| x.1).collect();
        let mut s = first3.clone();
        s.sort();
        assert_eq!(s, vec![0, 1, 2]);
    }

    #[test]
    fn weighted_pick_follows_the_weights() {
        // Slices of [0, 1): 0.25 for entry 0, nothing for the zero weight, 0.75 for entry 2.
        let w = [1.0, 0.0, 3.0];
        assert_eq!(pick_weighted(&w, 0.0), Some(0));
        assert_eq!(pick_weighted(&w, 0.2499), Some(0));
        assert_eq!(pick_weighted(&w, 0.25), Some(2));
        assert_eq!(pick_weighted(&w, 0.999_999), Some(2));
        assert_eq!(pick_weighted(&[0.0, 0.0], 0.5), None);
        assert_eq!(pick_weighted(&[2.0, 0.0], 0.9999), Some(0));
        let mut r = SplitMix64::new(3);
        let n = 20_000;
        let hits = (0..n)
            .filter(|_| pick_weighted(&w, r.f64()) == Some(2))
            .count();
        let frac = hits as f64 / n as f64;
        assert!((frac - 0.75).abs() < 0.02, "{frac}");
    }
}
