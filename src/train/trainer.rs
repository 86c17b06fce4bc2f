//! The training loop: data windows → frozen VAE latents (+ the observation image condition) and
//! memoised T5 embeddings → `TrainingObjective` noise/loss on the DiT → backward → gradient
//! accumulation → NaN/Inf guard → global-norm clipping → AdamW; metrics, validation (held-out
//! loss and open-loop action MSE vs the mean-action baseline), plots and atomic checkpoints.
//!
//! Determinism: sample k of the stream is drawn from a generator seeded by (seed, k); every
//! random draw of optimiser step s / micro-batch j (text dropout, observation noise, image
//! dropout, timesteps, ε, VAE posterior samples) from generators seeded by (seed, s, j). So the
//! state to resume is the weights, the AdamW moments, the step and the NaN counters, and a
//! resumed run reproduces the uninterrupted one bit for bit (same device and thread count).
//!
//! With `data.latent_cache` the training samples come from a `videovla preprocess` cache
//! ([`LatentCache`]): the (seed, k) draw picks a cached training-split window, x0 is its cached
//! posterior drawn by the same rule, and the image condition is its first latent frame (no pixel
//! augmentation). Validation stays on the fly.

use super::checkpoint::{self, CheckpointData, TrainerState};
use super::config::{InitFrom, Precision, TrainConfig};
use super::metrics::{MetricsLog, TrainRecord, ValRecord};
use super::optim::{clip_grad_norm, global_norm, AdamW, AdamWParams, GradAccum};
use super::params::{fresh_tensor, TrainParams};
use crate::bundle::{resolve_source, Component};
use crate::config::Config;
use crate::data::latent_cache::{component_fingerprint, sha256_hex, LatentCache, LatentSample};
use crate::data::open::open_dataset;
use crate::data::registry::Registry;
use crate::data::rlds::{Episode, ReadOptions};
use crate::data::source::{Frames, OpenedDataset};
use crate::data::stats::{
    compute_proprio_stats, compute_stats, read_norm_stats, DimStats, NormStats,
};
use crate::data::transforms::{instruction, StdEpisode, ACTION_DIM};
use crate::data::window::{make_windows, Window, WindowSpec};
use crate::diffusion::noise::Rng;
use crate::diffusion::{
    build_sampler, NoiseSource, Prediction, SampleShape, SamplerOverrides, TrainingObjective,
};
use crate::models::t5::{encode_instructions, EmbeddingCache, EncodeOptions, T5Tokenizer};
use crate::models::transformer::{
    expected_shapes, load::read_state_dict, load::validate_and_fill, DitInputs, LoadOptions,
    Objective, Transformer,
};
use crate::models::vae::{AutoencoderKLCogVideoX, DiagonalGaussian, VaeParts};
use crate::pipeline::DitDenoiser;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Seed salts of the independent random streams.
const SPLIT_SALT: u64 = 0x5711_7000_0000_0000;
const SAMPLE_SALT: u64 = 0xDA7A_0000_0000_0001;
const STEP_SALT: u64 = 0x57E9_0000_0000_0002;
const VAL_SALT: u64 = 0x7A11_0000_0000_0003;
const POSTERIOR_SALT: u64 = 0x9057_0000_0000_0004;
/// Test hook: exit (as a kill would) right after the checkpoint of this step is written.
pub const EXIT_ENV: &str = "VIDEOVLA_TRAIN_EXIT_AFTER_CHECKPOINT";

/// Mixes seed fields into one generator seed (splitmix-style).
fn mix(fields: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &f in fields {
        h ^= f
            .wrapping_add(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(h << 6)
            .wrapping_add(h >> 2);
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    h
}

/// How to run (not part of the recipe).
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub run_dir: PathBuf,
    /// Continue from `RUN_DIR/latest` (the recipe comes from its trainer_state.json).
    pub resume: bool,
    pub device: Device,
    pub progress: bool,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub steps: usize,
    pub last_loss: Option<f64>,
    pub last_val: Option<ValRecord>,
    pub checkpoint: PathBuf,
    pub wall_s: f64,
    pub trainable_params: usize,
    pub frozen_params: usize,
    pub skipped_nonfinite: usize,
}

struct DataSet {
    ds: OpenedDataset,
    train: Vec<usize>,
    held: Vec<usize>,
    weight: f64,
    /// Name of the `norm_stats` entry that normalises this dataset.
    stats_key: String,
}

/// Decoded episodes kept in memory (FIFO, bounded).
struct EpisodeCache {
    map: HashMap<(usize, usize), Arc<(Episode, StdEpisode)>>,
    order: VecDeque<(usize, usize)>,
    cap: usize,
}

impl EpisodeCache {
    fn get(&mut self, sets: &[DataSet], d: usize, e: usize) -> Result<Arc<(Episode, StdEpisode)>> {
        if let Some(x) = self.map.get(&(d, e)) {
            return Ok(x.clone());
        }
        let x = Arc::new(sets[d].ds.episode(e)?);
        if self.cap > 0 {
            if self.order.len() >= self.cap {
                if let Some(old) = self.order.pop_front() {
                    self.map.remove(&old);
                }
            }
            self.order.push_back((d, e));
            self.map.insert((d, e), x.clone());
        }
        Ok(x)
    }
}

/// The data side of a run: datasets with their train/held-out split, stats, text embeddings.
struct Data {
    sets: Vec<DataSet>,
    cache: EpisodeCache,
    stats: NormStats,
    spec: WindowSpec,
    text: HashMap<String, Tensor>,
    /// Training samples from `data.latent_cache` (validation stays on the fly).
    latent: Option<CachedSamples>,
}

/// The training samples of a latent cache: the cache and, per entry of `Data::sets`, the
/// indices of its cached windows whose episode is in that dataset's training split.
struct CachedSamples {
    cache: LatentCache,
    per_set: Vec<Vec<usize>>,
}

impl Data {
    /// A dataset by weight among those with episodes in the pool.
    fn pick_dataset(&self, u: f64, held: bool) -> Result<usize> {
        let pool = |s: &DataSet| if held { s.held.len() } else { s.train.len() };
        let w: Vec<f64> = self
            .sets
            .iter()
            .map(|s| if pool(s) > 0 { s.weight } else { 0.0 })
            .collect();
        let total: f64 = w.iter().sum();
        if total <= 0.0 {
            return Err(Error::msg("no episodes to draw windows from"));
        }
        let mut acc = 0.0;
        let mut last = 0;
        for (i, x) in w.iter().enumerate() {
            if *x > 0.0 {
                acc += x / total;
                last = i;
                if u < acc {
                    return Ok(i);
                }
            }
        }
        Ok(last)
    }

    fn stats_of(&self, dataset: &str) -> Option<&DimStats> {
        let key = self
            .sets
            .iter()
            .find(|s| s.ds.name == dataset)
            .map_or(dataset, |s| s.stats_key.as_str());
        self.stats.get(key).map(|s| &s.action)
    }

    /// Window for a (seeded) draw over the train or held-out episodes.
    fn window(&mut self, seed: u64, held: bool) -> Result<Window> {
        let mut r = Rng::new(seed);
        let d = self.pick_dataset(r.uniform(), held)?;
        let list = if held {
            &self.sets[d].held
        } else {
            &self.sets[d].train
        };
        let e = list[r.range(0, list.len())];
        let ep = self.cache.get(&self.sets, d, e)?;
        let (raw, std) = (&ep.0, &ep.1);
        let n = std.actions.len();
        if n == 0 {
            return Err(Error::msg(format!(
                "{} episode {e} has no steps",
                self.sets[d].ds.name
            )));
        }
        let t = r.range(0, n);
        let st = self.stats.get(&self.sets[d].stats_key).map(|x| &x.action);
        let s = &self.sets[d].ds;
        let mut w = make_windows(
            &s.name,
            e,
            raw,
            std,
            &s.config.image_key,
            &s.config.instruction_key,
            &self.spec,
            st,
            &[t],
        )?;
        w.pop()
            .ok_or_else(|| Error::msg(format!("{} episode {e}: no window at {t}", s.name)))
    }

    /// Cached sample for a (seeded) draw: a dataset by weight among those with cached
    /// training windows, then a window uniformly.
    fn cached_sample(&self, seed: u64) -> Result<LatentSample> {
        let c = self
            .latent
            .as_ref()
            .ok_or_else(|| Error::msg("no latent cache"))?;
        let mut r = Rng::new(seed);
        let u = r.uniform();
        let w: Vec<f64> = self
            .sets
            .iter()
            .zip(&c.per_set)
            .map(|(s, l)| if l.is_empty() { 0.0 } else { s.weight })
            .collect();
        let total: f64 = w.iter().sum();
        let mut acc = 0.0;
        let mut d = w.iter().rposition(|&x| x > 0.0).unwrap_or(0);
        for (i, x) in w.iter().enumerate() {
            if *x > 0.0 {
                acc += x / total;
                if u < acc {
                    d = i;
                    break;
                }
            }
        }
        let list = &c.per_set[d];
        c.cache.get(list[r.range(0, list.len())])
    }

    fn text(&self, instr: &str) -> Result<&Tensor> {
        self.text
            .get(instr)
            .ok_or_else(|| Error::msg(format!("no text embedding for instruction `{instr}`")))
    }
}

/// A batch ready for the objective.
struct Batch {
    /// `[B, F, 3, H, W]` frames in [-1, 1] (None for a batch from the latent cache).
    frames: Option<Tensor>,
    /// `[B, 2C, F', h, w]` cached VAE posterior moments (mean, then log-variance; unscaled).
    moments: Option<Tensor>,
    actions: Tensor,
    text: Tensor,
    /// (dataset, episode, start step) per sample: the key of the latent memo.
    keys: Vec<(String, usize, usize)>,
}

fn make_batch(data: &Data, windows: Vec<Window>, dev: &Device) -> Result<Batch> {
    let frames = windows
        .iter()
        .map(|w| w.frames_tensor(&data.spec, dev))
        .collect::<Result<Vec<_>>>()?;
    let actions = windows
        .iter()
        .map(|w| w.actions_tensor(dev))
        .collect::<Result<Vec<_>>>()?;
    let text = windows
        .iter()
        .map(|w| data.text(&w.instruction).cloned())
        .collect::<Result<Vec<_>>>()?;
    Ok(Batch {
        frames: Some(Tensor::stack(&frames, 0)?),
        moments: None,
        actions: Tensor::stack(&actions, 0)?,
        text: Tensor::stack(&text, 0)?.to_device(dev)?,
        keys: windows
            .iter()
            .map(|w| (w.dataset.clone(), w.episode, w.step))
            .collect(),
    })
}

impl Batch {
    fn frames(&self) -> Result<&Tensor> {
        self.frames
            .as_ref()
            .ok_or_else(|| Error::msg("a latent-cache batch has no pixel frames"))
    }
}

/// A batch of latent-cache samples: moments, text embeddings and normalised actions as stored.
fn make_cached_batch(samples: &[LatentSample], dev: &Device) -> Result<Batch> {
    let moments = samples
        .iter()
        .map(|s| Ok(Tensor::cat(&[&s.video_mean, &s.video_logvar], 0)?))
        .collect::<Result<Vec<_>>>()?;
    let actions: Vec<Tensor> = samples.iter().map(|s| s.actions.clone()).collect();
    let text: Vec<Tensor> = samples.iter().map(|s| s.text_embedding.clone()).collect();
    Ok(Batch {
        frames: None,
        moments: Some(Tensor::stack(&moments, 0)?.to_device(dev)?),
        actions: Tensor::stack(&actions, 0)?.to_device(dev)?,
        text: Tensor::stack(&text, 0)?.to_device(dev)?,
        keys: samples
            .iter()
            .map(|s| (s.meta.dataset.clone(), s.meta.episode, s.meta.step))
            .collect(),
    })
}

/// Resolves a recipe path: relative to the current directory; hub ids are left alone.
fn abs_source(s: &str, c: Component) -> Result<String> {
    let p = resolve_source(s, Path::new("."), c)?;
    Ok(std::fs::canonicalize(&p)
        .unwrap_or(p)
        .to_string_lossy()
        .into_owned())
}

struct Components {
    vae: PathBuf,
    text_encoder: PathBuf,
    tokenizer: PathBuf,
    /// The videovla config written into checkpoints (absolute component sources).
    config: Config,
}

fn components(cfg: &Config) -> Result<Components> {
    let need = |s: &Option<String>, what: &str| {
        s.clone().ok_or_else(|| {
            Error::msg(format!(
                "recipe: config.{what} is not set (a local directory or hub id)"
            ))
        })
    };
    let vae = abs_source(&need(&cfg.vae.source, "vae.source")?, Component::Vae)?;
    let te = abs_source(
        &need(&cfg.text.source, "text.source")?,
        Component::TextEncoder,
    )?;
    let tok = match &cfg.text.tokenizer {
        Some(t) => abs_source(t, Component::Tokenizer)?,
        None => te.clone(),
    };
    let mut out = cfg.clone();
    out.vae.source = Some(vae.clone());
    out.text.source = Some(te.clone());
    out.text.tokenizer = Some(tok.clone());
    Ok(Components {
        vae: vae.into(),
        text_encoder: te.into(),
        tokenizer: tok.into(),
        config: out,
    })
}

/// Opens the datasets, splits episodes, computes (or reads) the norm stats and gathers the
/// instructions of every episode (one pass over the data).
fn open_data(r: &TrainConfig) -> Result<(Data, BTreeSet<String>)> {
    let registry = Registry::load(r.data.registry.as_deref().map(Path::new))?;
    let spec = WindowSpec {
        num_frames: r.config.model.sample_frames,
        frame_stride: r.data.window.frame_stride,
        action_chunk: r.data.window.action_chunk,
        height: r.config.image_size().0,
        width: r.config.image_size().1,
        action_order: r.data.window.action_order,
    };
    spec.validate()?;
    let mut sets = Vec::new();
    let entries = r
        .data
        .datasets
        .iter()
        .map(|d| (d, false))
        .chain(r.data.holdout.datasets.iter().map(|d| (d, true)));
    for (i, (d, val_only)) in entries.enumerate() {
        let dir = PathBuf::from(d.path.as_deref().unwrap_or(&r.data.root));
        let ds = open_dataset(&dir, &d.name, &registry, ReadOptions::default())?;
        let n = ds.num_episodes();
        if n == 0 {
            return Err(Error::msg(format!("dataset `{}` has no episodes", d.name)));
        }
        let held: Vec<usize> = match r.data.holdout.episodes.get(&ds.name) {
            _ if val_only => (0..n).collect(),
            Some(list) => {
                if let Some(&bad) = list.iter().find(|&&e| e >= n) {
                    return Err(Error::field(
                        format!("data.holdout.episodes.{}", ds.name),
                        bad,
                        format!("episode indices 0..{n}"),
                    ));
                }
                list.clone()
            }
            None => {
                let k = (r.data.holdout.fraction * n as f64).ceil() as usize;
                let k = k.min(n.saturating_sub(1));
                let mut o: Vec<usize> = (0..n).collect();
                let mut rng =
                    crate::util::rng::SplitMix64::new(mix(&[r.seed, SPLIT_SALT, i as u64]));
                rng.shuffle(&mut o);
                let mut h = o[..k].to_vec();
                h.sort();
                h
            }
        };
        let train: Vec<usize> = (0..n).filter(|e| !held.contains(e)).collect();
        if train.is_empty() && !val_only {
            return Err(Error::msg(format!(
                "dataset `{}`: every episode is held out",
                ds.name
            )));
        }
        tracing::info!(
            "{}: {} episodes ({} train, {} held out: {:?})",
            ds.name,
            n,
            train.len(),
            held.len(),
            held
        );
        let stats_key = d.stats.clone().unwrap_or_else(|| ds.name.clone());
        sets.push(DataSet {
            ds,
            train,
            held,
            weight: d.weight,
            stats_key,
        });
    }
    let cache = EpisodeCache {
        map: HashMap::new(),
        order: VecDeque::new(),
        cap: r.data.episode_cache,
    };
    let given = match &r.data.norm_stats {
        Some(p) => Some(read_norm_stats(Path::new(p))?),
        None => None,
    };
    let mut stats = NormStats::new();
    let mut instructions = BTreeSet::new();
    let order = r.data.window.action_order;
    for set in &sets {
        let mut eps = Vec::new();
        let mut proprio = Vec::new();
        // Proprio statistics are informational for training (the policy reads no state): a
        // dataset whose state does not fit its registry spec trains without them, with a warning.
        let mut proprio_ok = set.ds.config.proprio.is_some();
        let n = set.ds.num_episodes();
        for e in 0..n {
            // Instructions and statistics need no camera: read without frames (no video is
            // decoded); windows read their episodes through the cache later.
            let ep = set.ds.episode_with(e, Frames::None)?;
            let key = &set.ds.config.instruction_key;
            for &s in ep.1.source_steps.iter() {
                instructions.insert(instruction(&ep.0, key, s)?);
            }
            if set.train.contains(&e) && set.stats_key == set.ds.name {
                if given.is_none() && proprio_ok {
                    match set.ds.proprio(e, &ep.0, &ep.1) {
                        Ok(Some(rows)) => proprio.push(rows),
                        Ok(None) => {}
                        Err(err) => {
                            tracing::warn!("no proprio statistics for `{}`: {err}", set.ds.name);
                            proprio_ok = false;
                        }
                    }
                }
                eps.push(
                    ep.1.actions
                        .iter()
                        .map(|a| {
                            let mut a = *a;
                            order.apply(&mut a);
                            a
                        })
                        .collect::<Vec<_>>(),
                );
            }
        }
        let name = set.ds.name.clone();
        if set.stats_key != name || set.train.is_empty() {
            continue;
        }
        let st = match given.as_ref().and_then(|g| g.get(&name)) {
            Some(s) => s.clone(),
            None => {
                if given.is_some() {
                    return Err(Error::msg(format!(
                        "data.norm_stats has no entry for `{name}`"
                    )));
                }
                let mut st = compute_stats(&eps, order)?;
                if proprio_ok {
                    st.proprio = Some(compute_proprio_stats(&proprio).map_err(|e| {
                        Error::msg(format!("{name} (training episodes in order): {e}"))
                    })?);
                }
                st
            }
        };
        stats.insert(name, st);
    }
    if let Some(s) = sets.iter().find(|s| !stats.contains_key(&s.stats_key)) {
        return Err(Error::msg(format!(
            "dataset `{}` is normalised by the statistics of `{}`, which is not a training dataset",
            s.ds.name, s.stats_key
        )));
    }
    Ok((
        Data {
            sets,
            cache,
            stats,
            spec,
            text: HashMap::new(),
            latent: None,
        },
        instructions,
    ))
}

/// Opens `data.latent_cache` and checks that it was built for this recipe: the VAE and T5
/// (fingerprints), the text length, the window (frames, stride, chunk, action order, latent
/// shape) and the norm stats of its datasets. A mismatch is an error naming the recipe field and
/// both values. Only windows of training-split episodes are drawn.
fn open_cache(
    r: &TrainConfig,
    data: &Data,
    comps: &Components,
    dir: &Path,
) -> Result<CachedSamples> {
    let cache = LatentCache::open(dir)?;
    let idx = cache.index();
    let refuse = |field: &str, recipe: &str, cached: &str| {
        Error::msg(format!(
            "data.latent_cache {}: {field} is {recipe} in the recipe but {cached} in the cache \
             (rebuild the cache with `videovla preprocess` or change the recipe)",
            dir.display()
        ))
    };
    let check = |field: &str, recipe: String, cached: String| -> Result<()> {
        if recipe == cached {
            Ok(())
        } else {
            Err(refuse(field, &recipe, &cached))
        }
    };
    // Components are compared by fingerprint (the cache may have been built elsewhere).
    for (field, path, id) in [
        ("config.vae.source", &comps.vae, &idx.vae),
        ("config.text.source", &comps.text_encoder, &idx.text_encoder),
    ] {
        let fp = component_fingerprint(path)?;
        if fp != id.fingerprint {
            return Err(refuse(
                field,
                &format!("{} (fingerprint {fp})", path.display()),
                &format!("{} (fingerprint {})", id.path, id.fingerprint),
            ));
        }
    }
    let spec = &data.spec;
    let cached_window: Option<WindowSpec> = idx
        .config
        .get("window")
        .cloned()
        .and_then(|w| serde_json::from_value(w).ok());
    let defaults = WindowSpec::default();
    let cw = cached_window.as_ref().unwrap_or(&defaults);
    let s = &idx.shapes;
    let m = &r.config.model;
    let pairs: [(&str, String, String); 8] = [
        (
            "config.text.max_length",
            r.config.text.max_length.to_string(),
            s.text.first().map_or("?".into(), |x| x.to_string()),
        ),
        (
            "config.model.sample_frames",
            spec.num_frames.to_string(),
            s.frames.to_string(),
        ),
        (
            "data.window.action_chunk",
            spec.action_chunk.to_string(),
            s.actions.first().map_or("?".into(), |x| x.to_string()),
        ),
        (
            "data.window.frame_stride",
            spec.frame_stride.to_string(),
            cw.frame_stride.to_string(),
        ),
        (
            "data.window.action_order",
            format!("{:?}", spec.action_order),
            format!("{:?}", cw.action_order),
        ),
        (
            "config.vae.latent_channels",
            r.config.vae.latent_channels.to_string(),
            s.latent.first().map_or("?".into(), |x| x.to_string()),
        ),
        (
            "config.model.sample_height",
            m.sample_height.to_string(),
            s.latent.get(2).map_or("?".into(), |x| x.to_string()),
        ),
        (
            "config.model.sample_width",
            m.sample_width.to_string(),
            s.latent.get(3).map_or("?".into(), |x| x.to_string()),
        ),
    ];
    for (field, a, b) in pairs {
        check(field, a, b)?;
    }
    // The cache's norm stats are those of its datasets, hashed as `videovla preprocess` does.
    let names: BTreeSet<&str> = idx.samples.iter().map(|x| x.dataset.as_str()).collect();
    let mut used = NormStats::new();
    for n in &names {
        let set = data.sets.iter().find(|s| s.ds.name == *n).ok_or_else(|| {
            Error::msg(format!(
                "data.latent_cache {}: holds dataset `{n}`, which the recipe's data.datasets do not list",
                dir.display()
            ))
        })?;
        if let Some(st) = data.stats.get(&set.stats_key) {
            used.insert(n.to_string(), st.clone());
        }
    }
    let bytes = serde_json::to_vec(&used).map_err(|e| Error::msg(e.to_string()))?;
    let hash = sha256_hex(&bytes)[..16].to_string();
    check(
        "data.norm_stats",
        format!("norm-stats hash {hash}"),
        format!("norm-stats hash {}", idx.norm_stats_hash),
    )?;
    if (r.config.vae.scaling_factor - idx.scaling_factor).abs() > f64::EPSILON {
        tracing::info!(
            "data.latent_cache: the cache's VAE scaling_factor is {}, the recipe's \
             config.vae.scaling_factor {} scales the (unscaled) cached posterior",
            idx.scaling_factor,
            r.config.vae.scaling_factor
        );
    }
    let per_set: Vec<Vec<usize>> = data
        .sets
        .iter()
        .map(|set| {
            idx.samples
                .iter()
                .enumerate()
                .filter(|(_, x)| x.dataset == set.ds.name && set.train.contains(&x.episode))
                .map(|(i, _)| i)
                .collect()
        })
        .collect();
    let n: usize = per_set.iter().map(Vec::len).sum();
    if n == 0 {
        return Err(Error::msg(format!(
            "data.latent_cache {}: none of its {} windows is from a training-split episode",
            dir.display(),
            idx.samples.len()
        )));
    }
    tracing::info!(
        "data.latent_cache {}: training on {n} of its {} windows (the rest are held out or \
         from datasets not in the mixture); validation is encoded on the fly",
        dir.display(),
        idx.samples.len()
    );
    Ok(CachedSamples { cache, per_set })
}

/// Initial DiT state dict (f32) per `init`; names missing from the checkpoint but allowed are
/// freshly initialised from the seed. LoRA parameters are left to their `get_with_hints` init.
fn initial_state(r: &TrainConfig, path_override: Option<&Path>) -> Result<HashMap<String, Tensor>> {
    let cpu = Device::Cpu;
    let model = &r.config.model;
    let want = expected_shapes(model);
    let from = if path_override.is_some() {
        InitFrom::Videovla
    } else {
        r.init.from
    };
    if from == InitFrom::Scratch {
        return want
            .iter()
            .filter(|(k, _)| !k.contains("lora_"))
            .map(|(k, s)| Ok((k.clone(), fresh_tensor(k, s, r.seed, &cpu)?)))
            .collect();
    }
    let path = match path_override {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from(r.init.path.as_deref().unwrap_or_default()),
    };
    let opts = LoadOptions {
        config: Some(model.clone()),
        sat_config: None,
        allow_missing: r.init.allow_missing.clone(),
    };
    let mut sd = read_state_dict(&path, &opts, &cpu)?;
    let allowed = if path_override.is_some() {
        vec![]
    } else {
        r.init.allow_missing.clone()
    };
    for (k, s) in &want {
        if !sd.tensors.contains_key(k)
            && !k.contains("lora_")
            && allowed.iter().any(|p| k.starts_with(p.as_str()))
        {
            tracing::info!("initialised missing `{k}` {s:?}");
            sd.tensors
                .insert(k.clone(), fresh_tensor(k, s, r.seed, &cpu)?);
        }
    }
    // LoRA names are not in a backbone checkpoint: let their hints initialise them.
    let lora_missing: Vec<String> = want
        .keys()
        .filter(|k| k.contains("lora_") && !sd.tensors.contains_key(*k))
        .cloned()
        .collect();
    validate_and_fill(&mut sd, &lora_missing, &cpu)?;
    for k in &lora_missing {
        sd.tensors.remove(k);
    }
    sd.tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect()
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

fn mean_f64(t: &Tensor) -> Result<f64> {
    scalar(&t.to_dtype(DType::F32)?.mean_all()?)
}

/// Everything the step function needs.
struct Run<'a> {
    r: &'a TrainConfig,
    dev: &'a Device,
    compute: DType,
    vae: AutoencoderKLCogVideoX,
    objective: TrainingObjective,
    params: TrainParams,
    /// Video posterior moments per window (`data.memo_latents` entries at most).
    memo: std::sync::Mutex<HashMap<(String, usize, usize), Tensor>>,
}

struct StepLoss {
    total: Tensor,
    video: f64,
    action: f64,
}

impl Run<'_> {
    fn model(&self) -> Result<Transformer> {
        Transformer::new(&self.r.config.model, self.params.var_builder(self.dev))
    }

    fn latent_frames(&self) -> usize {
        match self.r.config.model.objective {
            Objective::ActionOnly => 1,
            _ => self.r.config.model.latent_frames(),
        }
    }

    /// Posterior sample x scaling of `[B, F, 3, H, W]` frames as `[B, F', C, h, w]`.
    fn encode(&self, frames: &Tensor, seed: u64) -> Result<Tensor> {
        let x = frames
            .permute((0, 2, 1, 3, 4))?
            .to_dtype(self.vae.dtype())?;
        let z = self.vae.encode(&x)?.sample(seed)?;
        Ok(
            (z.to_dtype(DType::F32)? * self.r.config.vae.scaling_factor)?
                .permute((0, 2, 1, 3, 4))?,
        )
    }

    fn draw(&self, post: &DiagonalGaussian, seed: u64) -> Result<Tensor> {
        Ok(match self.r.data.vae_posterior {
            super::config::Posterior::Sample => post.sample(seed)?,
            super::config::Posterior::Mode => post.mode().clone(),
        })
    }

    /// Posterior draw (`data.vae_posterior`) x scaling of cached moments `[B, 2C, F, h, w]`, as
    /// `[B, F, C, h, w]`: the rule of [`Self::encode_video`] without the encoder.
    fn scaled_draw(&self, moments: &Tensor, seed: u64) -> Result<Tensor> {
        let post = DiagonalGaussian::from_moments(moments)?;
        let z = self.draw(&post, seed)?;
        Ok(
            (z.to_dtype(DType::F32)? * self.r.config.vae.scaling_factor)?
                .permute((0, 2, 1, 3, 4))?,
        )
    }

    /// Posterior sample x scaling of each window's frames, `[B, F', C, h, w]`. The frozen
    /// encoder runs per window (so values do not depend on the batch or on the memo) and its
    /// moments are memoised; the sample is drawn fresh from `seed`.
    fn encode_video(&self, b: &Batch, seed: u64) -> Result<Tensor> {
        let mut ms = Vec::with_capacity(b.keys.len());
        for (i, key) in b.keys.iter().enumerate() {
            let hit = self.memo.lock().expect("memo lock").get(key).cloned();
            let m = match hit {
                Some(m) => m,
                None => {
                    let x = b
                        .frames()?
                        .narrow(0, i, 1)?
                        .permute((0, 2, 1, 3, 4))?
                        .to_dtype(self.vae.dtype())?;
                    let m = self.vae.encode_moments(&x)?;
                    let mut memo = self.memo.lock().expect("memo lock");
                    if memo.len() < self.r.data.memo_latents {
                        memo.insert(key.clone(), m.clone());
                    }
                    m
                }
            };
            ms.push(m);
        }
        let post = DiagonalGaussian::from_moments(&Tensor::cat(&ms, 0)?)?;
        let z = self.draw(&post, seed)?;
        Ok(
            (z.to_dtype(DType::F32)? * self.r.config.vae.scaling_factor)?
                .permute((0, 2, 1, 3, 4))?,
        )
    }

    /// Loss of one batch with every draw from `seed` (`train`: text dropout, observation noise
    /// and image dropout as the release; off for validation).
    fn loss(&self, dit: &Transformer, b: &Batch, seed: u64, train: bool) -> Result<StepLoss> {
        let mut noise = NoiseSource::seeded(seed);
        let bs = b.actions.dim(0)?;
        let frames_needed = self.latent_frames();
        let mut x0 = match &b.moments {
            Some(m) => self.scaled_draw(m, mix(&[seed, POSTERIOR_SALT, 0]))?,
            None => self.encode_video(b, mix(&[seed, POSTERIOR_SALT, 0]))?,
        };
        if x0.dim(1)? > frames_needed {
            x0 = x0.narrow(1, 0, frames_needed)?;
        }
        let text = if train {
            self.objective.drop_text(&b.text, &mut noise)?
        } else {
            b.text.clone()
        };
        let img = match &b.moments {
            // The causal VAE's first latent frame depends on pixel frame 0 alone, so it is the
            // observation's latent; pixel noise (`augment_observation`) cannot apply to it.
            Some(m) => self.scaled_draw(&m.narrow(2, 0, 1)?, mix(&[seed, POSTERIOR_SALT, 1]))?,
            None => {
                let obs = b.frames()?.narrow(1, 0, 1)?;
                let obs = if train && self.r.objective.augment_observation {
                    self.objective.augment_observation(&obs, &mut noise)?
                } else {
                    obs
                };
                self.encode(&obs, mix(&[seed, POSTERIOR_SALT, 1]))?
            }
        };
        let img = if train {
            self.objective
                .image_condition(&img, frames_needed, &mut noise)?
        } else {
            let mut o = self.objective.clone();
            o.image_dropout = 0.0;
            o.image_condition(&img, frames_needed, &mut noise)?
        };
        let nb = self.objective.noise(&x0, &b.actions, &mut noise)?;
        let ts: Vec<f32> = nb.video_timesteps.iter().map(|&t| t as f32).collect();
        let ts = Tensor::from_vec(ts, bs, self.dev)?;
        // `timestep_sync = async`: the action tokens take their own t (DitInputs::action_timestep).
        let tas = if nb.action_timesteps != nb.video_timesteps {
            let ta: Vec<f32> = nb.action_timesteps.iter().map(|&t| t as f32).collect();
            Some(Tensor::from_vec(ta, bs, self.dev)?)
        } else {
            None
        };
        let ids = Tensor::full(self.r.data.robot_id, bs, self.dev)?;
        let c = self.compute;
        let out = dit.forward(&DitInputs {
            hidden_states: &nb.video.to_dtype(c)?,
            image_latents: Some(&img.to_dtype(c)?),
            encoder_hidden_states: &text.to_dtype(c)?,
            timestep: &ts,
            action_timestep: tas.as_ref(),
            actions: Some(&nb.actions.to_dtype(c)?),
            robot_ids: Some(&ids),
            rope: None,
        })?;
        let action = out
            .action
            .ok_or_else(|| Error::msg("the DiT has no action head"))?;
        let pred = Prediction {
            video: out.video.to_dtype(DType::F32)?,
            actions: action.to_dtype(DType::F32)?,
        };
        let l = self.objective.loss(&nb, &pred, &x0, &b.actions)?;
        Ok(StepLoss {
            video: mean_f64(&l.video)?,
            action: mean_f64(&l.action)?,
            total: l.total,
        })
    }

    /// Open-loop sampling of held-out windows, `samples` chunks per window.
    fn open_loop(
        &self,
        dit: &Transformer,
        data: &Data,
        windows: &[Window],
        seed: u64,
        samples: usize,
    ) -> Result<OpenLoop> {
        let cfg = &self.r.config;
        let samples = samples.max(1);
        let mut se = [0f64; ACTION_DIM];
        let mut se_first = 0f64;
        let mut se_mean = 0f64;
        let mut n = 0usize;
        let sampler = build_sampler(&cfg.diffusion, &SamplerOverrides::default())?;
        for (ci, chunk) in windows.chunks(self.r.batch_size.max(1)).enumerate() {
            let b = make_batch(data, chunk.to_vec(), self.dev)?;
            let bs = chunk.len();
            let frames = self.latent_frames();
            let obs = b.frames()?.narrow(1, 0, 1)?;
            let img = self.encode(&obs, mix(&[seed, POSTERIOR_SALT, ci as u64]))?;
            let (_, _, c, lh, lw) = img.dims5()?;
            let img = if frames > 1 {
                Tensor::cat(
                    &[
                        &img,
                        &Tensor::zeros((bs, frames - 1, c, lh, lw), DType::F32, self.dev)?,
                    ],
                    1,
                )?
            } else {
                img
            };
            let ids = Tensor::full(self.r.data.robot_id, bs, self.dev)?;
            let mut den = DitDenoiser::new(dit, &b.text, &img, &ids, None, None)?;
            let shape = SampleShape {
                video: vec![bs, frames, c, lh, lw],
                actions: vec![bs, cfg.model.num_action_tokens, cfg.model.action_dim],
                device: self.dev.clone(),
            };
            // Sample 0 keeps the single-sample noise stream, so 1 sample = the plain metric.
            let mut draws: Vec<Vec<Vec<Vec<f32>>>> = Vec::with_capacity(samples);
            for si in 0..samples {
                let stream = if si == 0 {
                    mix(&[seed, ci as u64])
                } else {
                    mix(&[seed, ci as u64, si as u64])
                };
                let mut noise = NoiseSource::seeded(stream);
                let out = sampler.sample(&mut den, &shape, &mut noise, false)?;
                draws.push(out.actions.to_dtype(DType::F32)?.to_vec3()?);
            }
            for (wi, w) in chunk.iter().enumerate() {
                let st: &DimStats = data
                    .stats_of(&w.dataset)
                    .ok_or_else(|| Error::msg(format!("no stats for {}", w.dataset)))?;
                for (k, (gt, m)) in w.actions.iter().zip(&w.action_mask).enumerate() {
                    if !*m {
                        continue;
                    }
                    let mut g = *gt;
                    st.unnormalize(&mut g);
                    // Unnormalise each draw, then average (the mean in action units).
                    let mut avg = [0f32; ACTION_DIM];
                    let mut first = [0f32; ACTION_DIM];
                    for (si, d) in draws.iter().enumerate() {
                        let mut a: [f32; ACTION_DIM] = d[wi][k][..ACTION_DIM]
                            .try_into()
                            .map_err(|_| Error::msg("action dim mismatch"))?;
                        st.unnormalize(&mut a);
                        if si == 0 {
                            first = a;
                        }
                        for (x, y) in avg.iter_mut().zip(a) {
                            *x += y / samples as f32;
                        }
                    }
                    for d in 0..ACTION_DIM {
                        se[d] += f64::from(avg[d] - g[d]).powi(2);
                        se_first += f64::from(first[d] - g[d]).powi(2);
                        se_mean += f64::from(st.mean[d] - g[d]).powi(2);
                    }
                    n += 1;
                }
            }
        }
        let denom = (n * ACTION_DIM).max(1) as f64;
        Ok(OpenLoop {
            mse: se.iter().sum::<f64>() / denom,
            mse_first_sample: se_first / denom,
            mean_action_mse: se_mean / denom,
            per_dim: se.iter().map(|s| s / n.max(1) as f64).collect(),
        })
    }
}

/// Open-loop action errors on held-out windows (unnormalised units, masked steps only).
struct OpenLoop {
    /// MSE of the mean of the sampled chunks.
    mse: f64,
    mse_first_sample: f64,
    /// MSE of always predicting the training-set mean action.
    mean_action_mse: f64,
    per_dim: Vec<f64>,
}

fn write_plot(run_dir: &Path, log: &MetricsLog, name: &str) -> Result<()> {
    use crate::video::chart::{Series, COLORS};
    let (t, v) = log.read()?;
    let series = [
        Series {
            label: "train total",
            points: t.iter().map(|r| (r.step as f64, r.loss)).collect(),
            color: COLORS[0],
        },
        Series {
            label: "train video",
            points: t.iter().map(|r| (r.step as f64, r.video_loss)).collect(),
            color: COLORS[1],
        },
        Series {
            label: "train action",
            points: t.iter().map(|r| (r.step as f64, r.action_loss)).collect(),
            color: COLORS[2],
        },
        Series {
            label: "val total",
            points: v.iter().map(|r| (r.step as f64, r.val_loss)).collect(),
            color: COLORS[3],
        },
        Series {
            label: "open-loop MSE",
            points: v
                .iter()
                .filter_map(|r| r.open_loop_mse.map(|m| (r.step as f64, m)))
                .collect(),
            color: COLORS[4],
        },
        Series {
            label: "mean-act MSE",
            points: v
                .iter()
                .filter_map(|r| r.mean_action_mse.map(|m| (r.step as f64, m)))
                .collect(),
            color: COLORS[5],
        },
    ];
    crate::video::chart::write(
        &run_dir.join("loss.png"),
        &format!("videovla train: {name}"),
        "optimizer step",
        &series,
    )
}

/// Runs (or resumes) a training run.
pub fn train(recipe: TrainConfig, overrides: &[String], o: &TrainOptions) -> Result<TrainSummary> {
    let t_start = Instant::now();
    let run_dir = &o.run_dir;
    std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
    checkpoint::remove_stale_temps(run_dir)?;
    let resume_from = if o.resume {
        Some(checkpoint::latest(run_dir)?.ok_or_else(|| {
            Error::msg(format!(
                "--resume {}: no checkpoint yet ({} missing)",
                run_dir.display(),
                checkpoint::LATEST
            ))
        })?)
    } else {
        if checkpoint::latest(run_dir)?.is_some() {
            return Err(Error::msg(format!(
                "{} already holds a run (`latest` exists): pass --resume to continue it, or pick another --run-dir",
                run_dir.display()
            )));
        }
        None
    };
    let (r, state0) = match &resume_from {
        Some(dir) => {
            let st = checkpoint::read_state(dir)?;
            // `--set` on resume changes the saved recipe (e.g. max_steps to train longer).
            let text = serde_json::to_string(&st.recipe).map_err(|e| Error::msg(e.to_string()))?;
            let r = TrainConfig::from_json_str(&text, &dir.display().to_string(), overrides)?;
            tracing::info!("resuming {} at step {}", dir.display(), st.step);
            (r, Some(st))
        }
        None => (recipe, None),
    };
    let dev = &o.device;
    let compute = match r.precision {
        Precision::F32 => DType::F32,
        Precision::Bf16 if dev.is_cpu() => {
            return Err(Error::field(
                "precision",
                "bf16",
                "\"f32\" on CPU (candle's CPU backend has no bf16 convolutions and slow bf16 \
                 matmuls; bf16 compute with f32 master weights needs --device cuda)",
            ))
        }
        Precision::Bf16 => DType::BF16,
    };
    let comps = components(&r.config)?;
    let (mut data, instructions) = open_data(&r)?;
    // Frozen T5: every instruction once (T5 dropped afterwards), memoised in memory.
    {
        let tok = T5Tokenizer::from_path(&comps.tokenizer)?;
        let cache = r
            .data
            .text_cache
            .as_ref()
            .map(|p| EmbeddingCache::open(Path::new(p)))
            .transpose()?;
        let texts: Vec<&str> = instructions.iter().map(String::as_str).collect();
        let enc = encode_instructions(
            &tok,
            &texts,
            &EncodeOptions {
                model_dir: &comps.text_encoder,
                dtype: compute,
                device: dev,
                max_length: r.config.text.max_length,
                batch_size: 16,
                cache: cache.as_ref(),
                model_id: None,
            },
        )?;
        for (i, t) in texts.iter().enumerate() {
            data.text.insert(t.to_string(), enc.embeddings.get(i)?);
        }
        tracing::info!("{} instructions encoded", texts.len());
    }
    if let Some(dir) = &r.data.latent_cache {
        data.latent = Some(open_cache(&r, &data, &comps, dir)?);
        if r.objective.augment_observation {
            tracing::warn!(
                "data.latent_cache: the image condition is the cached first latent frame, so \
                 objective.augment_observation (pixel noise on the observation) is not applied"
            );
        }
    }
    let vae_dtype = if dev.is_cpu() { DType::F32 } else { compute };
    // Training only encodes: the decoder is never built.
    let vae = AutoencoderKLCogVideoX::load_parts(&comps.vae, vae_dtype, dev, VaeParts::Encoder)?;
    let mut objective = TrainingObjective::from_config(&r.config.diffusion)?;
    objective.video_loss_weight = match r.config.model.objective {
        Objective::Joint => r.objective.video_loss_weight,
        // no_video_loss: future video tokens present, their loss dropped; action_only: no
        // future video at all.
        Objective::NoVideoLoss | Objective::ActionOnly => 0.0,
    };
    objective.action_loss_weight = r.objective.action_loss_weight;
    objective.sync = match r.objective.timestep_sync {
        super::config::SyncArg::Sync => crate::diffusion::TimestepSync::Sync,
        super::config::SyncArg::Async => crate::diffusion::TimestepSync::Async,
    };
    objective.text_dropout = r.objective.text_dropout;
    objective.image_dropout = r.objective.image_dropout;
    let init = initial_state(
        &r,
        resume_from
            .as_ref()
            .map(|d| d.join(checkpoint::MODEL_FILE))
            .as_deref(),
    )?;
    let params = TrainParams::new(init, r.trainable.patterns.clone(), r.seed, compute);
    let run = Run {
        r: &r,
        dev,
        compute,
        vae,
        objective,
        params,
        memo: std::sync::Mutex::new(HashMap::new()),
    };
    drop(run.model()?); // registers the Vars
    let vars = run.params.trainable();
    if vars.is_empty() {
        return Err(Error::field(
            "trainable.patterns",
            format!("{:?}", r.trainable.patterns),
            "patterns matching at least one DiT parameter",
        ));
    }
    let (n_train, n_frozen) = run.params.counts();
    tracing::info!(
        "DiT: {n_train} trainable, {n_frozen} frozen parameters; effective batch {}",
        r.effective_batch()
    );
    let mut opt = AdamW::new(
        vars,
        AdamWParams {
            beta1: r.optimizer.betas[0],
            beta2: r.optimizer.betas[1],
            eps: r.optimizer.eps,
            weight_decay: r.optimizer.weight_decay,
        },
    )?;
    let mut state = match state0 {
        Some(st) => {
            opt.load(
                &resume_from
                    .as_ref()
                    .expect("resume")
                    .join(checkpoint::OPTIMIZER_FILE),
            )?;
            TrainerState {
                recipe: r.clone(),
                ..st
            }
        }
        None => TrainerState {
            step: 0,
            samples_drawn: 0,
            seed: r.seed,
            consecutive_nonfinite: 0,
            skipped_nonfinite: 0,
            elapsed_s: 0.0,
            recipe: r.clone(),
        },
    };
    let log = MetricsLog::open(run_dir, resume_from.as_ref().map(|_| state.step))?;
    let recipe_path = run_dir.join("recipe.json");
    crate::util::fs::write_atomic(&recipe_path, (r.to_json_pretty() + "\n").as_bytes())?;
    let config_json = comps.config.to_json_pretty() + "\n";

    // Fixed held-out windows (validation loss and open loop).
    let has_held = data.sets.iter().any(|s| !s.held.is_empty());
    let n_val = if has_held {
        (r.validation.batches * r.batch_size).max(r.validation.open_loop_windows)
    } else {
        0
    };
    let val_windows: Vec<Window> = (0..n_val)
        .map(|i| data.window(mix(&[r.seed, VAL_SALT, i as u64]), true))
        .collect::<Result<_>>()?;
    if !has_held {
        tracing::warn!("no held-out episodes: validation is skipped");
    }

    {
        // The DiT expects roughly unit-variance latents (CogVideoX-5B's scaling_factor 0.7 does
        // that for its VAE); say what this VAE and scaling give.
        let w = data.window(mix(&[r.seed, SAMPLE_SALT, 0]), false)?;
        let b = make_batch(&data, vec![w], dev)?;
        let z = run.encode(b.frames()?, 0)?;
        let std = scalar(&z.flatten_all()?.var(0)?)?.sqrt();
        let mean = mean_f64(&z)?;
        tracing::info!(
            "video latents x scaling_factor {}: mean {mean:.3}, std {std:.3}",
            r.config.vae.scaling_factor
        );
    }
    let bar = if o.progress {
        indicatif::ProgressBar::new(r.max_steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    bar.set_position(state.step as u64);
    let validate = |dit: &Transformer, data: &Data, step: usize| -> Result<ValRecord> {
        let mut tot = (0.0, 0.0, 0.0);
        let nb = r
            .validation
            .batches
            .min(val_windows.len() / r.batch_size.max(1));
        for i in 0..nb {
            let w = val_windows[i * r.batch_size..(i + 1) * r.batch_size].to_vec();
            let b = make_batch(data, w, dev)?;
            let l = run.loss(dit, &b, mix(&[r.seed, VAL_SALT, 1 << 32, i as u64]), false)?;
            tot.0 += scalar(&l.total)?;
            tot.1 += l.video;
            tot.2 += l.action;
        }
        let d = nb.max(1) as f64;
        let k = r.validation.open_loop_windows.min(val_windows.len());
        let ol = if k > 0 {
            Some(run.open_loop(
                dit,
                data,
                &val_windows[..k],
                mix(&[r.seed, VAL_SALT, 2 << 32]),
                r.validation.open_loop_samples,
            )?)
        } else {
            None
        };
        Ok(ValRecord {
            kind: "val".into(),
            step,
            val_loss: tot.0 / d,
            val_video_loss: tot.1 / d,
            val_action_loss: tot.2 / d,
            open_loop_mse: ol.as_ref().map(|x| x.mse),
            open_loop_mse_first_sample: ol.as_ref().map(|x| x.mse_first_sample),
            open_loop_samples: r.validation.open_loop_samples.max(1),
            mean_action_mse: ol.as_ref().map(|x| x.mean_action_mse),
            open_loop_mse_per_dim: ol.map(|x| x.per_dim),
            windows: k,
        })
    };

    let mut interval = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize);
    let mut interval_t = Instant::now();
    let mut interval_samples = 0usize;
    let mut last_loss = None;
    let mut last_val = None;
    let mut last_ckpt = resume_from.clone();
    let elapsed0 = state.elapsed_s;
    let exit_after: Option<usize> = std::env::var(EXIT_ENV).ok().and_then(|s| s.parse().ok());
    let name = r.name.clone().unwrap_or_else(|| "run".into());
    while state.step < r.max_steps {
        let step = state.step;
        let lr = super::lr::lr_at(r.optimizer.lr, &r.schedule, step, r.max_steps);
        let dit = run.model()?;
        let mut acc = GradAccum::new(opt.vars().len());
        let mut sums = (0.0, 0.0, 0.0);
        let mut finite = true;
        for micro in 0..r.grad_accum {
            let b = if data.latent.is_some() {
                let samples: Vec<LatentSample> = (0..r.batch_size)
                    .map(|_| {
                        let k = state.samples_drawn;
                        state.samples_drawn += 1;
                        data.cached_sample(mix(&[r.seed, SAMPLE_SALT, k]))
                    })
                    .collect::<Result<_>>()?;
                make_cached_batch(&samples, dev)?
            } else {
                let windows: Vec<Window> = (0..r.batch_size)
                    .map(|_| {
                        let k = state.samples_drawn;
                        state.samples_drawn += 1;
                        data.window(mix(&[r.seed, SAMPLE_SALT, k]), false)
                    })
                    .collect::<Result<_>>()?;
                make_batch(&data, windows, dev)?
            };
            let l = run.loss(
                &dit,
                &b,
                mix(&[r.seed, STEP_SALT, step as u64, micro as u64]),
                true,
            )?;
            let total = scalar(&l.total)?;
            if !total.is_finite() {
                finite = false;
                break;
            }
            sums.0 += total;
            sums.1 += l.video;
            sums.2 += l.action;
            let grads = l.total.backward()?;
            acc.add(
                opt.vars()
                    .iter()
                    .map(|(_, v)| grads.get(v.as_tensor()).cloned())
                    .collect(),
            )?;
        }
        let mut grad_norm = f64::NAN;
        if finite {
            let mut g = acc.mean(opt.vars())?;
            grad_norm = match r.clip_grad_norm {
                Some(c) => clip_grad_norm(&mut g, c)?,
                None => global_norm(&g)?,
            };
            if grad_norm.is_finite() {
                opt.step(&g, lr)?;
            } else {
                finite = false;
            }
        }
        drop(dit);
        state.step += 1;
        if finite {
            state.consecutive_nonfinite = 0;
            let a = r.grad_accum as f64;
            interval.0 += sums.0 / a;
            interval.1 += sums.1 / a;
            interval.2 += sums.2 / a;
            interval.3 += grad_norm;
            interval.4 += 1;
            last_loss = Some(sums.0 / a);
        } else {
            state.consecutive_nonfinite += 1;
            state.skipped_nonfinite += 1;
            tracing::warn!(
                "step {step}: non-finite loss or gradient, update skipped ({} in a row)",
                state.consecutive_nonfinite
            );
            if state.consecutive_nonfinite >= r.max_consecutive_nonfinite {
                return Err(Error::msg(format!(
                    "{} consecutive non-finite steps (max_consecutive_nonfinite): aborting at step {}",
                    state.consecutive_nonfinite, state.step
                )));
            }
        }
        interval_samples += r.effective_batch();
        bar.inc(1);
        let s = state.step;
        if s % r.log_every == 0 || s == r.max_steps {
            let n = interval.4.max(1) as f64;
            let dt = interval_t.elapsed().as_secs_f64();
            let rec = TrainRecord {
                kind: "train".into(),
                step: s,
                loss: interval.0 / n,
                video_loss: interval.1 / n,
                action_loss: interval.2 / n,
                lr,
                grad_norm: interval.3 / n,
                samples_per_s: interval_samples as f64 / dt.max(1e-9),
                elapsed_s: elapsed0 + t_start.elapsed().as_secs_f64(),
                skipped_steps: state.skipped_nonfinite,
            };
            bar.set_message(format!(
                "loss {:.4} (video {:.4} action {:.4}) lr {:.2e} {:.2} samples/s",
                rec.loss, rec.video_loss, rec.action_loss, lr, rec.samples_per_s
            ));
            if !o.progress {
                tracing::info!(
                    "step {s}: loss {:.4} (video {:.4} action {:.4}) lr {:.2e} |g| {:.3} {:.2} samples/s",
                    rec.loss, rec.video_loss, rec.action_loss, lr, rec.grad_norm, rec.samples_per_s
                );
            }
            log.append(&rec)?;
            interval = (0.0, 0.0, 0.0, 0.0, 0);
            interval_t = Instant::now();
            interval_samples = 0;
        }
        let val_due = has_held
            && ((r.validation.every > 0 && s % r.validation.every == 0) || s == r.max_steps);
        if val_due {
            let dit = run.model()?;
            let v = validate(&dit, &data, s)?;
            bar.suspend(|| {
                tracing::info!(
                    "step {s}: val loss {:.4} (video {:.4} action {:.4}); open-loop action MSE {} vs mean-action baseline {}",
                    v.val_loss,
                    v.val_video_loss,
                    v.val_action_loss,
                    v.open_loop_mse.map_or("-".into(), |x| format!("{x:.5}")),
                    v.mean_action_mse.map_or("-".into(), |x| format!("{x:.5}")),
                )
            });
            log.append(&v)?;
            last_val = Some(v);
        }
        if s % r.checkpoint.every == 0 || s == r.max_steps {
            state.elapsed_s = elapsed0 + t_start.elapsed().as_secs_f64();
            let model = run.params.state_dict()?;
            let dir = checkpoint::save(
                run_dir,
                &CheckpointData {
                    config_json: config_json.clone(),
                    model: &model,
                    optimizer: &opt,
                    norm_stats: &data.stats,
                    state: &state,
                },
                r.checkpoint.keep_last,
            )?;
            write_plot(run_dir, &log, &name)?;
            bar.suspend(|| tracing::info!("checkpoint {}", dir.display()));
            last_ckpt = Some(dir);
            if exit_after == Some(s) {
                tracing::warn!("{EXIT_ENV}={s}: exiting after the checkpoint");
                std::process::exit(0);
            }
        }
    }
    bar.finish_and_clear();
    let checkpoint = last_ckpt.ok_or_else(|| Error::msg("no checkpoint was written"))?;
    Ok(TrainSummary {
        steps: state.step,
        last_loss,
        last_val,
        checkpoint,
        wall_s: t_start.elapsed().as_secs_f64(),
        trainable_params: n_train,
        frozen_params: n_frozen,
        skipped_nonfinite: state.skipped_nonfinite,
    })
}
