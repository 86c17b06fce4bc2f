//! VAE training checkpoints: `RUN_DIR/step-N/` holds `vae/` (a diffusers
//! `AutoencoderKLCogVideoX` directory: `config.json` + `diffusion_pytorch_model.safetensors`
//! with the upstream key names, loadable by every command that takes a VAE),
//! `optimizer.safetensors` and `trainer_state.json`, published crash-safely by
//! [`crate::train::checkpoint::publish`] (temp directory, fsync, rename, then `latest`).

use super::config::VaeTrainConfig;
use crate::models::vae::VaeConfig;
use crate::train::checkpoint::{
    first_non_finite, latest, publish, write_files, FaultHook, SavePoint, OPTIMIZER_FILE,
    STATE_FILE,
};
use crate::train::metrics::Interval;
use crate::train::optim::AdamW;
use crate::util::fs::{write_atomic_with, write_safetensors};
use crate::{Error, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The diffusers VAE directory inside a checkpoint.
pub const VAE_DIR: &str = "vae";
/// diffusers' weights file name.
pub const VAE_WEIGHTS: &str = "diffusion_pytorch_model.safetensors";
/// The diffusers version whose `AutoencoderKLCogVideoX` the model mirrors.
const DIFFUSERS_VERSION: &str = "0.42.1";

/// Everything besides weights and optimiser moments a resume needs to continue bit for bit.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeTrainerState {
    /// Optimiser steps done (applied or skipped).
    pub step: usize,
    /// Training clips drawn so far (clip k comes from a generator seeded by (seed, k)).
    pub samples_drawn: u64,
    pub seed: u64,
    pub consecutive_nonfinite: usize,
    pub skipped_nonfinite: usize,
    pub elapsed_s: f64,
    /// Sums of the train record being accumulated (`video_loss` holds the reconstruction
    /// term, `action_loss` the KL: the shared optimiser step's two loss slots).
    pub interval: Interval,
    /// The recipe the run was started with (after `--set`).
    pub recipe: VaeTrainConfig,
}

/// `config.json` of a trained VAE: the config with diffusers' class and version keys.
pub fn vae_config_json(cfg: &VaeConfig) -> String {
    let mut c = cfg.clone();
    c.class_name = Some("AutoencoderKLCogVideoX".into());
    c.diffusers_version = Some(DIFFUSERS_VERSION.into());
    c.name_or_path = None;
    serde_json::to_string_pretty(&c).expect("VAE config serializes") + "\n"
}

/// Writes `dir/config.json` + `dir/diffusion_pytorch_model.safetensors`.
pub fn write_vae_dir(dir: &Path, cfg: &VaeConfig, weights: &HashMap<String, Tensor>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_safetensors(&dir.join(VAE_WEIGHTS), weights)?;
    write_files(dir, &[("config.json", vae_config_json(cfg))])
}

/// Writes checkpoint `state.step`; refuses weights holding a non-finite value.
pub fn save(
    run_dir: &Path,
    cfg: &VaeConfig,
    weights: &HashMap<String, Tensor>,
    optimizer: &AdamW,
    state: &VaeTrainerState,
    fault: Option<&FaultHook>,
) -> Result<PathBuf> {
    let step = state.step;
    if let Some(name) = first_non_finite(weights)? {
        let kept = latest(run_dir)?.map_or("no checkpoint".into(), |p| p.display().to_string());
        return Err(Error::msg(format!(
            "step {step}: VAE weight `{name}` is not finite, so no checkpoint is written (the \
             latest stays {kept}); lower optimizer.lr"
        )));
    }
    let keep = state.recipe.checkpoint.keep_last;
    publish(run_dir, step, keep, fault, |tmp, fault| {
        write_vae_dir(&tmp.join(VAE_DIR), cfg, weights)?;
        fault(SavePoint::WeightsWritten)?;
        write_atomic_with(&tmp.join(OPTIMIZER_FILE), |p| optimizer.save(p))?;
        let st = serde_json::to_string_pretty(state).map_err(|e| Error::msg(e.to_string()))?;
        write_files(tmp, &[(STATE_FILE, st + "\n")])
    })
}

pub fn read_state(step_dir: &Path) -> Result<VaeTrainerState> {
    crate::error::read_json(&step_dir.join(STATE_FILE))
}
