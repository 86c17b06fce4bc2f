//! Option groups shared by `predict`, `imagine` (and later `serve`): where the checkpoint and
//! its components are, and how to sample.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::diffusion::{CfgMode, SamplerKind, SamplerOverrides};
use videovla::pipeline::{Bundle, BundleOverrides, HubOptions};

/// Checkpoint and component locations.
#[derive(Args, Debug, Clone)]
pub struct CheckpointOpts {
    /// A videovla checkpoint directory (config.json + model.safetensors + norm_stats.json), a hub
    /// id of one (`org/name[@revision]`), or a released SAT checkpoint
    /// (`pretrain_ckpt_light.pt` or a SAT directory).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Config preset or file to use instead of the checkpoint's (needed for SAT checkpoints
    /// that are not the 5B release; default there: videovla-5b).
    #[arg(long)]
    pub config: Option<String>,
    #[command(flatten)]
    pub overrides: super::SetOpts,
    /// T5 encoder: local `text_encoder/` directory or hub id `org/name[@rev][:subfolder]`
    /// (overrides the config).
    #[arg(long)]
    pub text_encoder: Option<String>,
    /// Tokenizer: `spiece.model`, `tokenizer.json`, a directory holding either, or a hub id.
    #[arg(long)]
    pub tokenizer: Option<String>,
    /// VAE: local `vae/` directory or hub id (overrides the config).
    #[arg(long)]
    pub vae: Option<String>,
    /// Directory of cached instruction embeddings (created if missing).
    #[arg(long)]
    pub text_cache: Option<PathBuf>,
    /// Resolve hub ids from the local Hugging Face cache only, never download (also
    /// `HF_HUB_OFFLINE=1`).
    #[arg(long)]
    pub offline: bool,
}

impl CheckpointOpts {
    pub fn open(&self) -> Result<Bundle> {
        let o = BundleOverrides {
            config: self.config.clone(),
            set: self.overrides.set.clone(),
            text_encoder: self.text_encoder.clone(),
            tokenizer: self.tokenizer.clone(),
            vae: self.vae.clone(),
        };
        let mut hub = HubOptions::from_env();
        hub.offline |= self.offline;
        Bundle::open_with(&self.checkpoint, &o, &hub)
            .with_context(|| format!("opening checkpoint {}", self.checkpoint.display()))
    }
}

/// Sampler choice and guidance (defaults come from the config's `diffusion` section); shared by
/// `predict`/`imagine`/`serve` (through [`SampleOpts`]) and `schedule`.
#[derive(Args, Debug, Clone)]
pub struct SamplerOpts {
    /// Sampler: ddim (diffusers CogVideoXDDIMScheduler) or dpmpp2m-sde (the released one).
    #[arg(long)]
    pub sampler: Option<SamplerKind>,
    /// Denoising steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Classifier-free guidance scale.
    #[arg(long)]
    pub cfg_scale: Option<f64>,
    /// Guidance schedule: dynamic (released), constant, or none (one model call per step).
    #[arg(long)]
    pub cfg: Option<CfgMode>,
    /// DDIM eta (0 = deterministic, as diffusers).
    #[arg(long)]
    pub eta: Option<f64>,
}

impl SamplerOpts {
    pub fn overrides(&self) -> Result<SamplerOverrides> {
        if self.steps == Some(0) {
            bail!("--steps must be at least 1");
        }
        // A NaN/inf guidance scale turns every action into NaN; refuse it before any work.
        if let Some(s) = self.cfg_scale.filter(|s| !(s.is_finite() && *s >= 0.0)) {
            bail!("--cfg-scale must be a finite number >= 0, found {s}");
        }
        if let Some(e) = self.eta.filter(|e| !e.is_finite()) {
            bail!("--eta must be a finite number in 0..=1, found {e}");
        }
        Ok(SamplerOverrides {
            sampler: self.sampler,
            steps: self.steps,
            cfg_scale: self.cfg_scale,
            cfg: self.cfg,
            eta: self.eta,
        })
    }
}

/// Sampling options: the sampler plus seed, robot id and horizon.
#[derive(Args, Debug, Clone)]
pub struct SampleOpts {
    #[command(flatten)]
    pub sampler: SamplerOpts,
    /// Seed for every random draw (observation posterior sample and sampler noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Robot id for the robot embedding (the released script passes 7).
    #[arg(long, default_value_t = videovla::pipeline::RELEASED_ROBOT_ID)]
    pub robot_id: u32,
    /// Latent frames to imagine, including the observation frame (13 = 49 video frames, the
    /// release; 4 or 7 for the paper's shorter-horizon ablations).
    #[arg(long)]
    pub future_latents: Option<usize>,
    /// Chunks to draw per request (1..=64, batched): more than 1 keeps the chunk closest to the
    /// others and reports a confidence from their agreement (spread of actions and imagined latents).
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
}

impl SampleOpts {
    pub fn overrides(&self) -> Result<SamplerOverrides> {
        self.sampler.overrides()
    }
}
