//! What a run is built from: the frozen components' directories (recipe sources resolved
//! once, written absolute into every checkpoint's `config.json`), the compute dtype, the loss
//! switches and the DiT's initial weights.

use super::config::{InitFrom, Precision, SyncArg, TrainConfig};
use super::params::fresh_tensor;
use crate::bundle::{resolve_source, Component};
use crate::config::Config;
use crate::diffusion::{TimestepSync, TrainingObjective};
use crate::models::transformer::{
    expected_shapes, load::read_state_dict, load::validate_and_fill, LoadOptions, Objective,
};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct Components {
    pub vae: PathBuf,
    pub text_encoder: PathBuf,
    pub tokenizer: PathBuf,
    /// The videovla config written into checkpoints (absolute component sources).
    pub config: Config,
}

/// Resolves a recipe path: relative to the current directory; hub ids are left alone.
fn abs_source(s: &str, c: Component) -> Result<String> {
    let p = resolve_source(s, Path::new("."), c)?;
    Ok(std::fs::canonicalize(&p)
        .unwrap_or(p)
        .to_string_lossy()
        .into_owned())
}

pub fn components(cfg: &Config) -> Result<Components> {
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

/// The compute dtype of `precision` on `dev`.
pub fn compute_dtype(r: &TrainConfig, dev: &Device) -> Result<DType> {
    match r.precision {
        Precision::F32 => Ok(DType::F32),
        Precision::Bf16 if dev.is_cpu() => Err(Error::field(
            "precision",
            "bf16",
            "\"f32\" on CPU (candle's CPU backend has no bf16 convolutions and slow bf16 \
             matmuls; bf16 compute with f32 master weights needs --device cuda)",
        )),
        Precision::Bf16 => Ok(DType::BF16),
    }
}

/// The released objective with the recipe's loss switches.
pub fn objective(r: &TrainConfig) -> Result<TrainingObjective> {
    let mut o = TrainingObjective::from_config(&r.config.diffusion)?;
    o.video_loss_weight = match r.config.model.objective {
        Objective::Joint => r.objective.video_loss_weight,
        // no_video_loss: future video tokens present, their loss dropped; action_only: no
        // future video at all.
        Objective::NoVideoLoss | Objective::ActionOnly => 0.0,
    };
    o.action_loss_weight = r.objective.action_loss_weight;
    o.sync = match r.objective.timestep_sync {
        SyncArg::Sync => TimestepSync::Sync,
        SyncArg::Async => TimestepSync::Async,
    };
    o.text_dropout = r.objective.text_dropout;
    o.image_dropout = r.objective.image_dropout;
    Ok(o)
}

/// Initial DiT state dict (f32) per `init`, or the weights of a resumed checkpoint; names
/// missing from the checkpoint but allowed are freshly initialised from the seed. LoRA
/// parameters are left to their `get_with_hints` init.
pub fn initial_state(r: &TrainConfig, resume: Option<&Path>) -> Result<HashMap<String, Tensor>> {
    let cpu = Device::Cpu;
    let model = &r.config.model;
    let want = expected_shapes(model);
    let from = if resume.is_some() {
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
    let path = match resume {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from(r.init.path.as_deref().unwrap_or_default()),
    };
    let opts = LoadOptions {
        config: Some(model.clone()),
        sat_config: None,
        allow_missing: r.init.allow_missing.clone(),
    };
    let mut sd = read_state_dict(&path, &opts, &cpu)?;
    let allowed = if resume.is_some() {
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
