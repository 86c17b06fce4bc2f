//! `videovla preprocess`: encodes training windows once with the frozen VAE and T5 into a
//! [`latent_cache`](super::latent_cache) directory.
//!
//! Order (the released sampler's memory plan): every window start is planned first (one pass
//! over the episodes: dataset, episode, start step, instruction), the unique instructions are
//! encoded by T5 (loaded once, dropped), then the VAE is loaded and encodes each window
//! (`[1, 3, T, H, W]` in [-1, 1], frames from [`make_windows`]) into the posterior mean and
//! log-variance. Windows are enumerated in a fixed order (datasets as listed, episodes
//! ascending, start steps `0, s, 2s, ...`), so sample `i` is the same on every run; shard `k`
//! holds samples `[k·shard_size, (k+1)·shard_size)`.
//!
//! The cache stores un-augmented windows: image augmentation ([`super::augment`]) happens on
//! pixels, so a cached run trains without it (the released code does not augment either).
//!
//! Config (JSON, unknown keys rejected; paths relative to the current directory):
//!
//! ```json
//! {
//!   "datasets": [{"name": "fractal20220817_data", "path": "data/", "max_episodes": 100}],
//!   "bundle": "assets/tiny-videovla",
//!   "output": "cache/",
//!   "window": {"num_frames": 9, "frame_stride": 1, "action_chunk": 6, "height": 64, "width": 64},
//!   "start_stride": 1,
//!   "shard_size": 64
//! }
//! ```
//!
//! `window` defaults to the bundle's model (`sample_frames`, image size, `num_action_tokens`);
//! `norm_stats` defaults to the bundle's `norm_stats.json` and must hold every dataset.

use super::latent_cache::{
    component_fingerprint, file_fingerprint, safetensors_bytes, sha256_hex, CacheIndex,
    ComponentId, SampleMeta, SampleShapes, ShardEntry, ShardKind, FORMAT, FORMAT_VERSION,
    T_ACTIONS, T_ACTIONS_RAW, T_ACTION_MASK, T_EMBEDDINGS, T_FRAME_MASK, T_INSTRUCTION, T_LOGVAR,
    T_MEAN, T_SAMPLE,
};
use super::open::open_dataset;
use super::registry::Registry;
use super::rlds::ReadOptions;
use super::source::{Frames, OpenedDataset};
use super::stats::{read_norm_stats, NormStats};
use super::transforms::{instruction, ACTION_DIM};
use super::window::{action_chunk, make_windows, WindowSpec, VAE_TIME_STRIDE};
use crate::bundle::{Bundle, BundleOverrides};
use crate::models::t5::{T5Encoder, T5Tokenizer};
use crate::models::vae::{AutoencoderKLCogVideoX, VaeConfig, VaeParts};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One dataset to encode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessDataset {
    /// Registry name or alias.
    pub name: String,
    /// Data directory (as `videovla stats --data`).
    pub path: PathBuf,
    /// Only the first N episodes.
    #[serde(default)]
    pub max_episodes: Option<usize>,
}

fn default_shard_size() -> usize {
    64
}
fn default_one() -> usize {
    1
}
fn default_text_batch() -> usize {
    8
}

/// The `--config` file of `videovla preprocess`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessConfig {
    pub datasets: Vec<PreprocessDataset>,
    /// Extra dataset configs (same shape as the built-in registry).
    #[serde(default)]
    pub registry: Option<PathBuf>,
    /// Model bundle whose VAE, T5 and tokenizer encode the windows (e.g. assets/tiny-videovla).
    pub bundle: PathBuf,
    /// Window spec (frames, stride, actions, resolution); default: the bundle's model.
    #[serde(default)]
    pub window: Option<WindowSpec>,
    /// Steps between consecutive window starts within an episode.
    #[serde(default = "default_one")]
    pub start_stride: usize,
    /// `norm_stats.json` (default: the bundle's).
    #[serde(default)]
    pub norm_stats: Option<PathBuf>,
    /// Cache directory.
    pub output: PathBuf,
    /// Samples per video shard.
    #[serde(default = "default_shard_size")]
    pub shard_size: usize,
    /// Instructions per text shard.
    #[serde(default = "default_shard_size")]
    pub text_shard_size: usize,
    /// Instructions per T5 forward.
    #[serde(default = "default_text_batch")]
    pub text_batch_size: usize,
}

impl PreprocessConfig {
    pub fn load(path: &Path) -> Result<Self> {
        crate::error::read_json(path)
    }

    pub fn validate(&self) -> Result<()> {
        if self.datasets.is_empty() {
            return Err(Error::field("datasets", "[]", "at least one dataset"));
        }
        for (k, v) in [
            ("shard_size", self.shard_size),
            ("text_shard_size", self.text_shard_size),
            ("start_stride", self.start_stride),
            ("text_batch_size", self.text_batch_size),
        ] {
            if v == 0 {
                return Err(Error::field(k, 0, ">= 1"));
            }
        }
        Ok(())
    }
}

/// How [`run`] executes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub device: Device,
    /// Compute dtype of T5 and the VAE (the cache is always f32; CPU bf16 VAE falls back to f32).
    pub dtype: DType,
    pub progress: bool,
    /// Start over when the output holds a cache of another config (else that is an error).
    pub overwrite: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            dtype: DType::F32,
            progress: false,
            overwrite: false,
        }
    }
}

/// What [`run`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunReport {
    pub samples: usize,
    pub instructions: usize,
    pub shards_written: usize,
    pub shards_skipped: usize,
    pub text_shards_written: usize,
    pub text_shards_skipped: usize,
}

/// The windows a config covers, in cache order.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub samples: Vec<SampleMeta>,
    /// Unique instructions in order of first use.
    pub instructions: Vec<String>,
}

/// Everything opened for a run.
pub struct Prepared {
    pub config: PreprocessConfig,
    pub bundle: Bundle,
    pub spec: WindowSpec,
    pub datasets: Vec<OpenedDataset>,
    pub stats: NormStats,
    pub vae_config: VaeConfig,
}

/// Opens the bundle, datasets and norm stats named by `cfg`.
pub fn prepare(cfg: &PreprocessConfig) -> Result<Prepared> {
    cfg.validate()?;
    let bundle = Bundle::open(&cfg.bundle, &BundleOverrides::default())?;
    let m = &bundle.config.model;
    let (h, w) = bundle.config.image_size();
    let spec = cfg.window.clone().unwrap_or(WindowSpec {
        num_frames: m.sample_frames,
        action_chunk: m.num_action_tokens,
        height: h,
        width: w,
        ..WindowSpec::default()
    });
    spec.validate()?;
    let registry = Registry::load(cfg.registry.as_deref())?;
    let stats_path = cfg
        .norm_stats
        .clone()
        .or(bundle.norm_stats.clone())
        .ok_or_else(|| {
            Error::msg(format!(
            "no norm stats: {} has no norm_stats.json and the config sets no `norm_stats` (write \
             one with `videovla stats`)",
            cfg.bundle.display()
        ))
        })?;
    let all = read_norm_stats(&stats_path)?;
    let mut datasets = Vec::new();
    let mut stats = NormStats::new();
    for d in &cfg.datasets {
        let ds = open_dataset(&d.path, &d.name, &registry, ReadOptions::default())?;
        let st = all.get(&ds.name).ok_or_else(|| {
            Error::msg(format!(
                "{}: no entry for dataset `{}` (has: {}); run `videovla stats --dataset {}`",
                stats_path.display(),
                ds.name,
                all.keys().cloned().collect::<Vec<_>>().join(", "),
                ds.name
            ))
        })?;
        if st.action_order != spec.action_order {
            return Err(Error::msg(format!(
                "{}: `{}` statistics are in {:?} order, the window asks for {:?}",
                stats_path.display(),
                ds.name,
                st.action_order,
                spec.action_order
            )));
        }
        stats.insert(ds.name.clone(), st.clone());
        datasets.push(ds);
    }
    let vae_config = VaeConfig::from_path(&bundle.vae)?;
    Ok(Prepared {
        config: cfg.clone(),
        bundle,
        spec,
        datasets,
        stats,
        vae_config,
    })
}

impl Prepared {
    fn episodes(&self, d: usize) -> usize {
        let n = self.datasets[d].num_episodes();
        self.config.datasets[d].max_episodes.map_or(n, |m| m.min(n))
    }

    /// Enumerates every window (one pass over the episodes).
    pub fn plan(&self) -> Result<Plan> {
        let mut samples = Vec::new();
        let mut instructions: Vec<String> = Vec::new();
        let mut ids: BTreeMap<String, usize> = BTreeMap::new();
        for (d, ds) in self.datasets.iter().enumerate() {
            for ep in 0..self.episodes(d) {
                // The plan needs actions and instructions only: no camera is read.
                let (raw, std) = ds.episode_with(ep, Frames::None)?;
                for t in (0..std.actions.len()).step_by(self.config.start_stride) {
                    let text = instruction(&raw, &ds.config.instruction_key, std.source_steps[t])?;
                    let id = *ids.entry(text.clone()).or_insert_with(|| {
                        instructions.push(text);
                        instructions.len() - 1
                    });
                    samples.push(SampleMeta {
                        dataset: ds.name.clone(),
                        episode: ep,
                        step: t,
                        instruction_id: id,
                    });
                }
            }
        }
        Ok(Plan {
            samples,
            instructions,
        })
    }

    /// `[C, F, h, w]` of one window's latents.
    pub fn latent_shape(&self) -> Vec<usize> {
        let s = self.vae_config.spatial_factor();
        vec![
            self.vae_config.latent_channels,
            (self.spec.num_frames - 1) / VAE_TIME_STRIDE + 1,
            self.spec.height / s,
            self.spec.width / s,
        ]
    }
}

fn short_hash(v: &impl Serialize) -> String {
    let bytes = serde_json::to_vec(v).expect("serialisable");
    sha256_hex(&bytes)[..16].to_string()
}

/// Encodes windows `[i]` (frames `[F, 3, H, W]` in [-1, 1]) with the VAE: `(mean, logvar)`,
/// each `[C, F', h, w]` f32.
pub fn encode_window(vae: &AutoencoderKLCogVideoX, frames: &Tensor) -> Result<(Tensor, Tensor)> {
    let x = frames
        .permute((1, 0, 2, 3))?
        .unsqueeze(0)?
        .to_device(vae.device())?
        .to_dtype(vae.dtype())?;
    let post = vae.encode(&x)?;
    let f = |t: &Tensor| -> Result<Tensor> {
        Ok(t.squeeze(0)?
            .to_dtype(DType::F32)?
            .to_device(&Device::Cpu)?)
    };
    Ok((f(&post.mean)?, f(&post.logvar)?))
}

/// Runs (or resumes) preprocessing; `verify` the result with [`super::latent_cache::verify`].
pub fn run(cfg: &PreprocessConfig, opts: &RunOptions) -> Result<RunReport> {
    let p = prepare(cfg)?;
    let out = &cfg.output;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let bundle = &p.bundle;
    let text_cfg = &bundle.config.text;
    let t5_cfg = crate::models::t5::T5Config::from_path(&bundle.text_encoder)?;
    let vae_id = ComponentId {
        path: bundle.vae.display().to_string(),
        fingerprint: component_fingerprint(&bundle.vae)?,
    };
    let t5_id = ComponentId {
        path: bundle.text_encoder.display().to_string(),
        fingerprint: component_fingerprint(&bundle.text_encoder)?,
    };
    let tok_id = ComponentId {
        path: bundle.tokenizer.display().to_string(),
        fingerprint: file_fingerprint(&bundle.tokenizer)?,
    };
    let norm_stats_hash = short_hash(&p.stats);
    let scaling_factor = bundle.config.vae.scaling_factor;
    // Everything that determines the content (not the output dir, not where the bundle is).
    let identity = serde_json::json!({
        "version": FORMAT_VERSION,
        "datasets": cfg.datasets,
        "window": p.spec,
        "start_stride": cfg.start_stride,
        "shard_size": cfg.shard_size,
        "text_shard_size": cfg.text_shard_size,
        "vae": vae_id.fingerprint,
        "text_encoder": t5_id.fingerprint,
        "tokenizer": tok_id.fingerprint,
        "max_length": text_cfg.max_length,
        "scaling_factor": scaling_factor,
        "norm_stats": norm_stats_hash,
        "dtype": format!("{:?}", opts.dtype),
    });
    let config_hash = short_hash(&identity);
    let plan = p.plan()?;
    if plan.samples.is_empty() {
        return Err(Error::msg("preprocess: the datasets hold no windows"));
    }
    let fresh = CacheIndex {
        format: FORMAT.to_string(),
        version: FORMAT_VERSION,
        config_hash: config_hash.clone(),
        config: serde_json::to_value(cfg).map_err(|e| Error::msg(e.to_string()))?,
        vae: vae_id,
        text_encoder: t5_id,
        tokenizer: tok_id,
        scaling_factor,
        norm_stats_hash,
        norm_stats: serde_json::to_value(&p.stats).map_err(|e| Error::msg(e.to_string()))?,
        shapes: SampleShapes {
            latent: p.latent_shape(),
            text: vec![text_cfg.max_length, t5_cfg.d_model],
            actions: vec![p.spec.action_chunk, ACTION_DIM],
            frames: p.spec.num_frames,
        },
        shard_size: cfg.shard_size,
        text_shard_size: cfg.text_shard_size,
        instructions: plan.instructions.clone(),
        samples: plan.samples.clone(),
        shards: Vec::new(),
        text_shards: Vec::new(),
    };
    let mut idx = match CacheIndex::read(out) {
        Ok(old) if old.config_hash == config_hash && old.samples == fresh.samples => {
            let mut idx = old;
            idx.config = fresh.config.clone();
            idx
        }
        Ok(old) if !opts.overwrite => {
            return Err(Error::msg(format!(
                "{}: holds a latent cache of another config or data (hash {} vs {config_hash}); \
                 use another output directory or --overwrite",
                out.display(),
                old.config_hash
            )))
        }
        _ => fresh,
    };
    // Keep only recorded shards whose file is there with the recorded size; the rest (missing,
    // truncated, or never recorded because the run stopped mid-shard) are redone.
    let keep = |list: &mut Vec<ShardEntry>, what: &str| {
        list.retain(|e| {
            let ok = std::fs::metadata(out.join(&e.file)).is_ok_and(|m| m.len() == e.bytes);
            if !ok {
                tracing::warn!("{what} {}: missing or wrong size, redoing it", e.file);
            }
            ok
        });
    };
    keep(&mut idx.shards, "shard");
    keep(&mut idx.text_shards, "text shard");
    remove_temp_files(out)?;
    idx.write(out)?;

    let mut report = RunReport {
        samples: idx.samples.len(),
        instructions: idx.instructions.len(),
        shards_written: 0,
        shards_skipped: idx.shards.len(),
        text_shards_written: 0,
        text_shards_skipped: idx.text_shards.len(),
    };

    // T5 first (loaded only if some text shard is missing), dropped before the VAE loads.
    let text_todo: Vec<usize> = (0..idx.num_text_shards())
        .filter(|k| {
            !idx.text_shards
                .iter()
                .any(|e| e.start == k * idx.text_shard_size)
        })
        .collect();
    if !text_todo.is_empty() {
        let tokenizer = T5Tokenizer::from_path(&bundle.tokenizer)?;
        let t5 = T5Encoder::load(&bundle.text_encoder, opts.dtype, &opts.device)?;
        for &k in &text_todo {
            let (start, count) = idx.text_range(k);
            let texts = &idx.instructions[start..start + count];
            let mut rows = Vec::with_capacity(count);
            for chunk in texts.chunks(cfg.text_batch_size) {
                let tok = tokenizer.encode_batch(chunk, text_cfg.max_length)?;
                let emb = t5.forward(&tok.to_tensor(&opts.device)?)?;
                rows.push(emb.to_dtype(DType::F32)?.to_device(&Device::Cpu)?);
            }
            let emb = Tensor::cat(&rows, 0)?;
            let file = CacheIndex::text_file(k);
            let entry = write_shard(out, &file, start, count, &[(T_EMBEDDINGS, &emb)])?;
            idx.record(out, ShardKind::Text, entry)?;
            report.text_shards_written += 1;
        }
        drop(t5);
    }

    let todo: Vec<usize> = (0..idx.num_shards())
        .filter(|k| !idx.shards.iter().any(|e| e.start == k * idx.shard_size))
        .collect();
    if !todo.is_empty() {
        let vae_dtype = if opts.dtype == DType::BF16 && opts.device.is_cpu() {
            DType::F32
        } else {
            opts.dtype
        };
        let vae = AutoencoderKLCogVideoX::load_parts(
            &bundle.vae,
            vae_dtype,
            &opts.device,
            VaeParts::Encoder,
        )?;
        let bar = if opts.progress {
            let b = indicatif::ProgressBar::new(idx.samples.len() as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} windows  {per_sec}  eta {eta}",
                )
                .expect("valid template"),
            );
            b.set_position((idx.shards.iter().map(|e| e.count).sum::<usize>()) as u64);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        for &k in &todo {
            let (start, count) = idx.shard_range(k);
            let tensors = encode_shard(&p, &vae, &idx.samples[start..start + count], start)?;
            let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
            let entry = write_shard(out, &CacheIndex::shard_file(k), start, count, &named)?;
            idx.record(out, ShardKind::Video, entry)?;
            report.shards_written += 1;
            bar.inc(count as u64);
        }
        bar.finish_and_clear();
    }
    // Fold the journal into the index: a finished cache is index.json + its shard files.
    idx.write(out)?;
    tracing::info!(
        "{}: {} windows in {} shards ({} written), {} instructions",
        out.display(),
        report.samples,
        idx.num_shards(),
        report.shards_written,
        report.instructions
    );
    Ok(report)
}

/// Leftovers of an interrupted write (`.NAME.tmp-PID`).
fn remove_temp_files(dir: &Path) -> Result<()> {
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let p = e.map_err(|e| Error::io(dir, e))?.path();
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        if name.is_some_and(|n| n.starts_with('.') && n.contains(".tmp-")) {
            std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    Ok(())
}

fn write_shard(
    dir: &Path,
    file: &str,
    start: usize,
    count: usize,
    tensors: &[(&str, &Tensor)],
) -> Result<ShardEntry> {
    let bytes = safetensors_bytes(tensors)?;
    crate::util::fs::write_atomic(&dir.join(file), &bytes)?;
    Ok(ShardEntry {
        file: file.to_string(),
        start,
        count,
        bytes: bytes.len() as u64,
        sha256: sha256_hex(&bytes),
    })
}

/// Encodes the samples of one shard; each episode is read once.
fn encode_shard(
    p: &Prepared,
    vae: &AutoencoderKLCogVideoX,
    samples: &[SampleMeta],
    first: usize,
) -> Result<Vec<(&'static str, Tensor)>> {
    let n = samples.len();
    let (k, f) = (p.spec.action_chunk, p.spec.num_frames);
    let mut means = Vec::with_capacity(n);
    let mut logvars = Vec::with_capacity(n);
    let mut acts: Vec<f32> = Vec::with_capacity(n * k * ACTION_DIM);
    let mut raws: Vec<f32> = Vec::with_capacity(n * k * ACTION_DIM);
    let mut amask = Vec::with_capacity(n * k);
    let mut fmask = Vec::with_capacity(n * f);
    let mut i = 0;
    while i < n {
        // A run of samples of the same episode.
        let s0 = &samples[i];
        let mut j = i;
        while j < n && samples[j].dataset == s0.dataset && samples[j].episode == s0.episode {
            j += 1;
        }
        let ds = p
            .datasets
            .iter()
            .find(|d| d.name == s0.dataset)
            .ok_or_else(|| Error::msg(format!("dataset `{}` not opened", s0.dataset)))?;
        let (raw, std) = ds.episode(s0.episode)?;
        let starts: Vec<usize> = samples[i..j].iter().map(|s| s.step).collect();
        let st = p.stats.get(&ds.name).map(|s| &s.action);
        let windows = make_windows(
            &ds.name,
            s0.episode,
            &raw,
            &std,
            &ds.config.image_key,
            &ds.config.instruction_key,
            &p.spec,
            st,
            &starts,
            &|_| true,
        )?;
        for w in &windows {
            let (m, l) = encode_window(vae, &w.frames_tensor(&p.spec, &Device::Cpu)?)?;
            means.push(m);
            logvars.push(l);
            acts.extend(w.actions.iter().flatten());
            let (raw_a, _) = action_chunk(&std, w.step, &p.spec, None);
            raws.extend(raw_a.iter().flatten());
            amask.extend(w.action_mask.iter().map(|&b| u8::from(b)));
            fmask.extend(w.frame_mask.iter().map(|&b| u8::from(b)));
        }
        i = j;
    }
    let cpu = Device::Cpu;
    let ids: Vec<i64> = samples.iter().map(|s| s.instruction_id as i64).collect();
    let idxs: Vec<i64> = (first..first + n).map(|x| x as i64).collect();
    Ok(vec![
        (T_MEAN, Tensor::stack(&means, 0)?),
        (T_LOGVAR, Tensor::stack(&logvars, 0)?),
        (T_ACTIONS, Tensor::from_vec(acts, (n, k, ACTION_DIM), &cpu)?),
        (
            T_ACTIONS_RAW,
            Tensor::from_vec(raws, (n, k, ACTION_DIM), &cpu)?,
        ),
        (T_ACTION_MASK, Tensor::from_vec(amask, (n, k), &cpu)?),
        (T_FRAME_MASK, Tensor::from_vec(fmask, (n, f), &cpu)?),
        (T_INSTRUCTION, Tensor::from_vec(ids, n, &cpu)?),
        (T_SAMPLE, Tensor::from_vec(idxs, n, &cpu)?),
    ])
}
