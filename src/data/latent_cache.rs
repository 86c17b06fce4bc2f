//! The latent cache: training windows encoded once by the frozen VAE and T5 (`videovla
//! preprocess`, [`super::preprocess`]), so training never runs either network again.
//!
//! # Layout of a cache directory
//!
//! ```text
//! index.json                  CacheIndex: identity (VAE/T5 fingerprints, config hash, norm-stats
//!                             hash), shapes, every sample's metadata, the instruction table and
//!                             the completed shards (file, sample range, bytes, sha256)
//! shards.jsonl                shards completed since index.json was written (during a run only)
//! text-00000.safetensors      `embeddings` f32 [n, L, D]: T5 output of instructions
//!                             [k·text_shard_size, ...) of the instruction table (one row per
//!                             *unique* instruction)
//! shard-00000.safetensors     samples [k·shard_size, ...):
//!     video_mean    f32 [n, C, F, h, w]  VAE posterior mean (NOT multiplied by scaling_factor)
//!     video_logvar  f32 [n, C, F, h, w]  VAE posterior log-variance (clamped to [-30, 20] as
//!                                        diffusers' DiagonalGaussianDistribution)
//!     actions       f32 [n, K, A]        normalised (bounds-q99) actions, configured order
//!     actions_raw   f32 [n, K, A]        the same before normalisation
//!     action_mask   u8  [n, K]           1 = a real step, 0 = padding past the episode end
//!     frame_mask    u8  [n, T]           per *pixel* frame (T = 4k+1)
//!     instruction_id i64 [n]             row of the instruction table
//!     sample_index  i64 [n]              global sample index (checked by `verify`)
//! ```
//!
//! Every file is written to a temporary name in the same directory, fsynced and renamed. A
//! finished shard is then recorded by appending one fsynced line to `shards.jsonl` (the journal),
//! not by rewriting the index (~125 bytes of per-sample metadata a window, 125 MB for a million):
//! reading the index merges the journal, and the index is rewritten in full, journal folded in
//! and removed, only at the start and the end of a run. So an interrupted run leaves only
//! complete, recorded shards (a restart skips them and redoes the rest; a recorded shard whose
//! file is missing or has the wrong size is redone too; a torn last journal line is a shard
//! that was not recorded).
//!
//! # Reading (the trainer's API)
//!
//! ```no_run
//! use videovla::data::latent_cache::LatentCache;
//! # fn main() -> videovla::Result<()> {
//! let cache = LatentCache::open(std::path::Path::new("cache/"))?;
//! for i in 0..cache.len() {
//!     let s = cache.get(i)?; // CPU tensors
//!     // Diffusion-space video latents [C, F, h, w] = scaling_factor · (mean + std · eps),
//!     // exactly what the released `encode_first_stage` feeds the DiT (permute to [F, C, h, w]).
//!     let z = s.sample_latents(1234 + i as u64)?;
//!     let (_text, _actions) = (&s.text_embedding, &s.actions); // [L, D], [K, A]
//!     # let _ = z;
//! }
//! # Ok(()) }
//! ```
//!
//! The cache holds the *posterior* (mean and log-variance), not one sample, so every epoch can
//! draw a fresh latent as on-the-fly training would; [`LatentSample::mode_latents`] gives the
//! deterministic `scaling_factor · mean`. Shards are read whole and the last two are kept
//! (random access within a shard is free; a fully random order reloads a shard per sample, so
//! shuffle shard order and samples within a shard).

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

pub const INDEX_FILE: &str = "index.json";
/// Shards completed since `index.json` was last written, one JSON line each.
pub const JOURNAL_FILE: &str = "shards.jsonl";
pub const FORMAT: &str = "videovla-latent-cache";
pub const FORMAT_VERSION: u32 = 1;
/// Tensor names inside a video shard.
pub const T_MEAN: &str = "video_mean";
pub const T_LOGVAR: &str = "video_logvar";
pub const T_ACTIONS: &str = "actions";
pub const T_ACTIONS_RAW: &str = "actions_raw";
pub const T_ACTION_MASK: &str = "action_mask";
pub const T_FRAME_MASK: &str = "frame_mask";
pub const T_INSTRUCTION: &str = "instruction_id";
pub const T_SAMPLE: &str = "sample_index";
/// Tensor name inside a text shard.
pub const T_EMBEDDINGS: &str = "embeddings";
/// Shards kept in memory by the reader.
const SHARD_MEMO: usize = 2;

/// What one sample is, recorded in the index.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleMeta {
    /// Registry name of the dataset.
    pub dataset: String,
    /// Episode index within the dataset (as the loader numbers them).
    pub episode: usize,
    /// Start step in the standardised episode.
    pub step: usize,
    /// Row of [`CacheIndex::instructions`].
    pub instruction_id: usize,
}

/// One completed file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    /// File name inside the cache directory.
    pub file: String,
    /// First row (sample index for video shards, instruction id for text shards).
    pub start: usize,
    pub count: usize,
    pub bytes: u64,
    pub sha256: String,
}

/// Which list of [`CacheIndex`] a shard belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShardKind {
    Video,
    Text,
}

/// One line of `shards.jsonl`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JournalLine {
    kind: ShardKind,
    entry: ShardEntry,
}

/// Replaces the entry with the same `start`, keeping the list sorted by `start`.
fn insert_sorted(list: &mut Vec<ShardEntry>, e: ShardEntry) {
    match list.binary_search_by_key(&e.start, |x| x.start) {
        Ok(i) => list[i] = e,
        Err(i) => list.insert(i, e),
    }
}

/// Identity of a frozen component.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComponentId {
    pub path: String,
    /// SHA-256 (16 hex) of config.json and the weight files' names and sizes.
    pub fingerprint: String,
}

/// Tensor shapes of one sample.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleShapes {
    /// `[C, F, h, w]` of `video_mean` / `video_logvar`.
    pub latent: Vec<usize>,
    /// `[L, D]` of a text embedding.
    pub text: Vec<usize>,
    /// `[K, A]` of `actions`.
    pub actions: Vec<usize>,
    /// Pixel frames per window (frame_mask length).
    pub frames: usize,
}

/// `index.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheIndex {
    pub format: String,
    pub version: u32,
    /// SHA-256 of everything that determines the content (config without the output dir,
    /// component fingerprints, norm-stats hash); a resume with another hash is refused.
    pub config_hash: String,
    /// The preprocess config as given.
    pub config: serde_json::Value,
    pub vae: ComponentId,
    pub text_encoder: ComponentId,
    /// Tokenizer file/dir and its SHA-256 (16 hex).
    pub tokenizer: ComponentId,
    /// `scaling_factor` of the VAE (0.7 for CogVideoX-5B): diffusion latents =
    /// scaling_factor × posterior sample. Not applied to the stored moments.
    pub scaling_factor: f64,
    /// SHA-256 (16 hex) of the norm-stats entries used, and the entries themselves.
    pub norm_stats_hash: String,
    pub norm_stats: serde_json::Value,
    pub shapes: SampleShapes,
    pub shard_size: usize,
    pub text_shard_size: usize,
    /// Unique instructions; `SampleMeta::instruction_id` indexes this.
    pub instructions: Vec<String>,
    pub samples: Vec<SampleMeta>,
    /// Completed video shards, sorted by `start`.
    pub shards: Vec<ShardEntry>,
    /// Completed text shards, sorted by `start`.
    pub text_shards: Vec<ShardEntry>,
}

impl CacheIndex {
    pub fn num_shards(&self) -> usize {
        self.samples.len().div_ceil(self.shard_size.max(1))
    }
    pub fn num_text_shards(&self) -> usize {
        self.instructions
            .len()
            .div_ceil(self.text_shard_size.max(1))
    }
    /// File name of video shard `k`.
    pub fn shard_file(k: usize) -> String {
        format!("shard-{k:05}.safetensors")
    }
    /// File name of text shard `k`.
    pub fn text_file(k: usize) -> String {
        format!("text-{k:05}.safetensors")
    }
    /// Sample range of video shard `k`.
    pub fn shard_range(&self, k: usize) -> (usize, usize) {
        let s = k * self.shard_size;
        (s, self.shard_size.min(self.samples.len() - s))
    }
    /// Instruction range of text shard `k`.
    pub fn text_range(&self, k: usize) -> (usize, usize) {
        let s = k * self.text_shard_size;
        (s, self.text_shard_size.min(self.instructions.len() - s))
    }
    pub fn is_complete(&self) -> bool {
        self.shards.len() == self.num_shards() && self.text_shards.len() == self.num_text_shards()
    }
    /// Reads `index.json` with the shards of `shards.jsonl` merged in.
    pub fn read(dir: &Path) -> Result<Self> {
        let p = dir.join(INDEX_FILE);
        let mut idx: Self = crate::error::read_json(&p)?;
        if idx.format != FORMAT || idx.version != FORMAT_VERSION {
            return Err(Error::msg(format!(
                "{}: format `{}` v{}, expected `{FORMAT}` v{FORMAT_VERSION}",
                p.display(),
                idx.format,
                idx.version
            )));
        }
        let j = dir.join(JOURNAL_FILE);
        let text = match std::fs::read_to_string(&j) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(idx),
            Err(e) => return Err(Error::io(&j, e)),
        };
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        for (n, line) in lines.iter().enumerate() {
            match serde_json::from_str::<JournalLine>(line) {
                Ok(JournalLine { kind, entry }) => insert_sorted(idx.list_mut(kind), entry),
                // The append of the last line was cut short: that shard was never recorded.
                Err(_) if n + 1 == lines.len() && !text.ends_with('\n') => {
                    tracing::warn!("{}: ignoring a torn last line", j.display());
                }
                Err(e) => {
                    return Err(Error::msg(format!(
                        "{}: line {}: {e} (expected {{\"kind\": \"video\"|\"text\", \"entry\": \
                         {{file, start, count, bytes, sha256}}}})",
                        j.display(),
                        n + 1
                    )))
                }
            }
        }
        Ok(idx)
    }

    fn list_mut(&mut self, kind: ShardKind) -> &mut Vec<ShardEntry> {
        match kind {
            ShardKind::Video => &mut self.shards,
            ShardKind::Text => &mut self.text_shards,
        }
    }

    /// Writes `index.json` atomically (temp file, fsync, rename); the journal, now folded in,
    /// is removed.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let bytes = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::msg(format!("serialising the cache index: {e}")))?;
        crate::util::fs::write_atomic(&dir.join(INDEX_FILE), &bytes)?;
        let j = dir.join(JOURNAL_FILE);
        match std::fs::remove_file(&j) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(&j, e)),
            _ => Ok(()),
        }
    }

    /// Records a completed shard (its file already in place): in memory, and as one fsynced
    /// line appended to `shards.jsonl` (constant work per shard, whatever the index size).
    pub fn record(&mut self, dir: &Path, kind: ShardKind, entry: ShardEntry) -> Result<()> {
        let j = dir.join(JOURNAL_FILE);
        let mut line = serde_json::to_string(&JournalLine {
            kind,
            entry: entry.clone(),
        })
        .map_err(|e| Error::msg(format!("serialising a journal line: {e}")))?;
        line.push('\n');
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&j)
            .map_err(|e| Error::io(&j, e))?;
        f.write_all(line.as_bytes()).map_err(|e| Error::io(&j, e))?;
        f.sync_all().map_err(|e| Error::io(&j, e))?;
        insert_sorted(self.list_mut(kind), entry);
        Ok(())
    }
}

/// Lower-case hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Serialises named CPU tensors to safetensors bytes (names sorted, as the format does).
pub fn safetensors_bytes(tensors: &[(&str, &Tensor)]) -> Result<Vec<u8>> {
    let owned: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.to_string(), t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    safetensors::serialize(owned.iter().map(|(n, t)| (n.as_str(), t)), None)
        .map_err(|e| Error::msg(format!("serialising safetensors: {e}")))
}

/// Hash of a file's bytes (16 hex) — the tokenizer identity.
pub fn file_fingerprint(path: &Path) -> Result<String> {
    let mut h = Sha256::new();
    let files: Vec<PathBuf> = if path.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        v.sort();
        v
    } else {
        vec![path.to_path_buf()]
    };
    for f in files {
        h.update(std::fs::read(&f).map_err(|e| Error::io(&f, e))?);
    }
    Ok(h.finalize()
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Identity of a model directory: SHA-256 (16 hex) of `config.json` and the weight files'
/// names and sizes (as the T5 embedding cache keys its entries).
pub fn component_fingerprint(dir: &Path) -> Result<String> {
    let id = crate::models::t5::model_fingerprint(dir)?;
    Ok(id.trim_start_matches("t5-").to_string())
}

/// One cached training sample (CPU tensors).
#[derive(Debug, Clone)]
pub struct LatentSample {
    /// VAE posterior mean `[C, F, h, w]` (unscaled).
    pub video_mean: Tensor,
    /// VAE posterior log-variance `[C, F, h, w]`.
    pub video_logvar: Tensor,
    /// T5 embedding of the instruction `[L, D]`.
    pub text_embedding: Tensor,
    /// Normalised actions `[K, A]`.
    pub actions: Tensor,
    /// Actions before normalisation `[K, A]`.
    pub actions_raw: Tensor,
    pub action_mask: Vec<bool>,
    /// Per pixel frame.
    pub frame_mask: Vec<bool>,
    pub meta: SampleMeta,
    pub instruction: String,
    /// The VAE's `scaling_factor`.
    pub scaling_factor: f64,
}

impl LatentSample {
    /// `scaling_factor · (mean + exp(logvar / 2) · noise)`, `[C, F, h, w]`: a posterior sample in
    /// diffusion space (the released `encode_first_stage`: `posterior.sample() * scale_factor`).
    pub fn sample_latents_with_noise(&self, noise: &Tensor) -> Result<Tensor> {
        let std = (&self.video_logvar * 0.5)?.exp()?;
        let z = (&self.video_mean + std.mul(&noise.to_dtype(DType::F32)?)?)?;
        Ok((z * self.scaling_factor)?)
    }

    /// [`Self::sample_latents_with_noise`] with seeded, device-independent standard normal
    /// noise (the VAE's `gaussian_noise`).
    pub fn sample_latents(&self, seed: u64) -> Result<Tensor> {
        let noise = crate::models::vae::gaussian_noise(self.video_mean.dims(), seed)?;
        self.sample_latents_with_noise(&noise)
    }

    /// `scaling_factor · mean` (the posterior mode).
    pub fn mode_latents(&self) -> Result<Tensor> {
        Ok((&self.video_mean * self.scaling_factor)?)
    }

    /// Validity per *latent* frame: latent 0 is pixel frame 0, latent j ≥ 1 covers pixel frames
    /// 4(j-1)+1 ..= 4j (the causal VAE's grouping); valid when all of them are real frames.
    pub fn latent_frame_mask(&self) -> Vec<bool> {
        latent_frame_mask(&self.frame_mask)
    }
}

/// See [`LatentSample::latent_frame_mask`].
pub fn latent_frame_mask(frame_mask: &[bool]) -> Vec<bool> {
    let stride = super::window::VAE_TIME_STRIDE;
    let n = (frame_mask.len().saturating_sub(1)) / stride + 1;
    (0..n)
        .map(|j| {
            if j == 0 {
                frame_mask.first().copied().unwrap_or(false)
            } else {
                frame_mask[(j - 1) * stride + 1..=j * stride]
                    .iter()
                    .all(|&m| m)
            }
        })
        .collect()
}

type Loaded = Arc<HashMap<String, Tensor>>;

/// Read access to a complete latent cache. `Sync`: share one across loader threads.
pub struct LatentCache {
    dir: PathBuf,
    index: CacheIndex,
    memo: Mutex<Vec<(String, Loaded)>>,
}

impl LatentCache {
    /// Opens a cache directory; an incomplete cache (preprocess interrupted) is an error.
    pub fn open(dir: &Path) -> Result<Self> {
        let index = CacheIndex::read(dir)?;
        if !index.is_complete() {
            return Err(Error::msg(format!(
                "{}: incomplete latent cache ({}/{} shards, {}/{} text shards); run `videovla \
                 preprocess` again with the same config to finish it",
                dir.display(),
                index.shards.len(),
                index.num_shards(),
                index.text_shards.len(),
                index.num_text_shards()
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            index,
            memo: Mutex::new(Vec::new()),
        })
    }

    pub fn len(&self) -> usize {
        self.index.samples.len()
    }
    pub fn is_empty(&self) -> bool {
        self.index.samples.is_empty()
    }
    pub fn index(&self) -> &CacheIndex {
        &self.index
    }
    pub fn scaling_factor(&self) -> f64 {
        self.index.scaling_factor
    }
    pub fn meta(&self, i: usize) -> Option<&SampleMeta> {
        self.index.samples.get(i)
    }

    fn load(&self, file: &str) -> Result<Loaded> {
        {
            let memo = self.memo.lock().expect("memo lock");
            if let Some((_, t)) = memo.iter().find(|(f, _)| f == file) {
                return Ok(t.clone());
            }
        }
        let p = self.dir.join(file);
        let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
        let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| Error::msg(format!("{}: {e}", p.display())))?;
        let t = Arc::new(t);
        let mut memo = self.memo.lock().expect("memo lock");
        memo.retain(|(f, _)| f != file);
        memo.push((file.to_string(), t.clone()));
        if memo.len() > SHARD_MEMO {
            memo.remove(0);
        }
        Ok(t)
    }

    /// Sample `i`.
    pub fn get(&self, i: usize) -> Result<LatentSample> {
        let meta = self.index.samples.get(i).ok_or_else(|| {
            Error::msg(format!(
                "{}: sample {i} out of range ({})",
                self.dir.display(),
                self.len()
            ))
        })?;
        let k = i / self.index.shard_size;
        let entry = &self.index.shards[k];
        let shard = self.load(&entry.file)?;
        let row = i - entry.start;
        let get = |name: &str| -> Result<Tensor> {
            let t = shard.get(name).ok_or_else(|| {
                Error::msg(format!(
                    "{}: no tensor `{name}`",
                    self.dir.join(&entry.file).display()
                ))
            })?;
            Ok(t.get(row)?)
        };
        let mask = |name: &str| -> Result<Vec<bool>> {
            Ok(get(name)?
                .to_dtype(DType::U8)?
                .to_vec1::<u8>()?
                .into_iter()
                .map(|m| m != 0)
                .collect())
        };
        let tk = meta.instruction_id / self.index.text_shard_size;
        let tentry = &self.index.text_shards[tk];
        let text = self.load(&tentry.file)?;
        let emb = text
            .get(T_EMBEDDINGS)
            .ok_or_else(|| Error::msg(format!("{}: no `{T_EMBEDDINGS}`", tentry.file)))?
            .get(meta.instruction_id - tentry.start)?;
        Ok(LatentSample {
            video_mean: get(T_MEAN)?,
            video_logvar: get(T_LOGVAR)?,
            text_embedding: emb,
            actions: get(T_ACTIONS)?,
            actions_raw: get(T_ACTIONS_RAW)?,
            action_mask: mask(T_ACTION_MASK)?,
            frame_mask: mask(T_FRAME_MASK)?,
            meta: meta.clone(),
            instruction: self.index.instructions[meta.instruction_id].clone(),
            scaling_factor: self.index.scaling_factor,
        })
    }
}

/// What [`verify`] checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VerifyReport {
    pub samples: usize,
    pub shards: usize,
    pub text_shards: usize,
    pub bytes: u64,
}

fn expected_shapes(idx: &CacheIndex, n: usize) -> Vec<(&'static str, DType, Vec<usize>)> {
    let s = &idx.shapes;
    let lat: Vec<usize> = std::iter::once(n).chain(s.latent.iter().copied()).collect();
    let act: Vec<usize> = std::iter::once(n)
        .chain(s.actions.iter().copied())
        .collect();
    vec![
        (T_MEAN, DType::F32, lat.clone()),
        (T_LOGVAR, DType::F32, lat),
        (T_ACTIONS, DType::F32, act.clone()),
        (T_ACTIONS_RAW, DType::F32, act),
        (T_ACTION_MASK, DType::U8, vec![n, s.actions[0]]),
        (T_FRAME_MASK, DType::U8, vec![n, s.frames]),
        (T_INSTRUCTION, DType::I64, vec![n]),
        (T_SAMPLE, DType::I64, vec![n]),
    ]
}

/// Checks one recorded file: size, sha256, safetensors header and tensor shapes. Errors name
/// the file.
fn verify_file(
    dir: &Path,
    e: &ShardEntry,
    want: &[(&'static str, DType, Vec<usize>)],
) -> Result<HashMap<String, Tensor>> {
    let p = dir.join(&e.file);
    let bad = |why: String| Error::msg(format!("latent cache shard {}: {why}", p.display()));
    let bytes = std::fs::read(&p).map_err(|err| bad(format!("cannot read: {err}")))?;
    if bytes.len() as u64 != e.bytes {
        return Err(bad(format!(
            "{} bytes, the index records {}",
            bytes.len(),
            e.bytes
        )));
    }
    let got = sha256_hex(&bytes);
    if got != e.sha256 {
        return Err(bad(format!(
            "sha256 {got} does not match the index ({}): the file is corrupt",
            e.sha256
        )));
    }
    let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|err| bad(format!("not a readable safetensors file: {err}")))?;
    for (name, dt, shape) in want {
        let x = t
            .get(*name)
            .ok_or_else(|| bad(format!("tensor `{name}` missing")))?;
        if x.dims() != shape.as_slice() || x.dtype() != *dt {
            return Err(bad(format!(
                "tensor `{name}` is {:?} {:?}, expected {dt:?} {shape:?}",
                x.dtype(),
                x.dims()
            )));
        }
    }
    Ok(t)
}

/// Full integrity check of a cache: every shard recorded and present, sizes and sha256 as
/// recorded, tensor names/dtypes/shapes as the index says, sample indices and instruction ids
/// consistent, and the counts adding up to the number of samples.
pub fn verify(dir: &Path) -> Result<VerifyReport> {
    let idx = CacheIndex::read(dir)?;
    if !idx.is_complete() {
        return Err(Error::msg(format!(
            "{}: incomplete: {}/{} video shards and {}/{} text shards recorded",
            dir.display(),
            idx.shards.len(),
            idx.num_shards(),
            idx.text_shards.len(),
            idx.num_text_shards()
        )));
    }
    let mut bytes = 0;
    let mut total = 0;
    for (k, e) in idx.shards.iter().enumerate() {
        let (start, count) = idx.shard_range(k);
        if e.start != start || e.count != count || e.file != CacheIndex::shard_file(k) {
            return Err(Error::msg(format!(
                "latent cache shard {}: records samples {}+{}, expected {start}+{count}",
                dir.join(&e.file).display(),
                e.start,
                e.count
            )));
        }
        let t = verify_file(dir, e, &expected_shapes(&idx, count))?;
        let si = t[T_SAMPLE].to_vec1::<i64>()?;
        let ii = t[T_INSTRUCTION].to_vec1::<i64>()?;
        for r in 0..count {
            let want = idx.samples[start + r].instruction_id as i64;
            if si[r] != (start + r) as i64 || ii[r] != want {
                return Err(Error::msg(format!(
                    "latent cache shard {}: row {r} is sample {} / instruction {}, the index says \
                     sample {} / instruction {want}",
                    dir.join(&e.file).display(),
                    si[r],
                    ii[r],
                    start + r
                )));
            }
        }
        bytes += e.bytes;
        total += count;
    }
    let mut ntext = 0;
    for (k, e) in idx.text_shards.iter().enumerate() {
        let (start, count) = idx.text_range(k);
        if e.start != start || e.count != count {
            return Err(Error::msg(format!(
                "latent cache shard {}: records instructions {}+{}, expected {start}+{count}",
                dir.join(&e.file).display(),
                e.start,
                e.count
            )));
        }
        let shape: Vec<usize> = std::iter::once(count)
            .chain(idx.shapes.text.iter().copied())
            .collect();
        verify_file(dir, e, &[(T_EMBEDDINGS, DType::F32, shape)])?;
        bytes += e.bytes;
        ntext += count;
    }
    if total != idx.samples.len() || ntext != idx.instructions.len() {
        return Err(Error::msg(format!(
            "{}: shards hold {total} samples and {ntext} instructions, the index lists {} and {}",
            dir.display(),
            idx.samples.len(),
            idx.instructions.len()
        )));
    }
    Ok(VerifyReport {
        samples: total,
        shards: idx.shards.len(),
        text_shards: idx.text_shards.len(),
        bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latent_mask_groups_frames_as_the_causal_vae() {
        let m = [true, true, true, true, true, true, true, false, false];
        assert_eq!(latent_frame_mask(&m), vec![true, true, false]);
        assert_eq!(latent_frame_mask(&[true]), vec![true]);
    }

    #[test]
    fn safetensors_round_trip_and_sha() {
        let a = Tensor::arange(0f32, 6., &Device::Cpu)
            .unwrap()
            .reshape((2, 3))
            .unwrap();
        let b = Tensor::new(&[1u8, 0], &Device::Cpu).unwrap();
        let bytes = safetensors_bytes(&[("a", &a), ("b", &b)]).unwrap();
        let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        assert_eq!(
            t["a"].to_vec2::<f32>().unwrap(),
            a.to_vec2::<f32>().unwrap()
        );
        assert_eq!(t["b"].to_vec1::<u8>().unwrap(), vec![1, 0]);
        assert_eq!(sha256_hex(b"abc").len(), 64);
    }
}
