//! The training recipe (`configs/demo.json`, `oxe-pretrain.json`, `finetune.json`): what to
//! train (a videovla [`Config`] preset or inline), where its weights start from, the data
//! mixture and window spec, optimiser, schedule, batch, checkpointing, validation and the
//! objective switches of the paper's ablations.
//!
//! The architectural ablations live where the model reads them (`config.model.objective`,
//! `config.model.attention`, `config.model.sample_frames` = number of future latents); the
//! recipe only adds what the loss needs (`objective.*`). Unknown keys are errors; `--set a.b=v`
//! overrides any field (presets named by `config` are expanded first, so
//! `--set config.model.attention=causal` works on a recipe that says `"config": "tiny"`).

use crate::config::Config;
use crate::data::augment::AugmentConfig;
use crate::data::transforms::ActionOrder;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Recipes shipped in `configs/` (name, JSON text), so `--config demo` works anywhere.
pub const RECIPES: &[(&str, &str)] = &[
    ("demo", include_str!("../../configs/demo.json")),
    (
        "oxe-pretrain",
        include_str!("../../configs/oxe-pretrain.json"),
    ),
    ("finetune", include_str!("../../configs/finetune.json")),
];

/// Where the DiT weights start from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InitFrom {
    /// Seeded fresh init (weights N(0, 0.02), biases 0, norm scales 1).
    #[default]
    Scratch,
    /// A diffusers `CogVideoXTransformer3DModel` (e.g. CogVideoX-5b-I2V `transformer/`):
    /// the backbone, with the `allow_missing` (action) parameters freshly initialised.
    Diffusers,
    /// A videovla checkpoint (a bundle directory, `model.safetensors`, or a run's `step-N/`).
    Videovla,
    /// The released SAT checkpoint (`pretrain_ckpt_light.pt` or a SAT directory).
    Sat,
}

fn default_allow_missing() -> Vec<String> {
    vec!["action".into()]
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitSection {
    #[serde(default)]
    pub from: InitFrom,
    /// Checkpoint path (required unless `from` is `scratch`).
    #[serde(default)]
    pub path: Option<String>,
    /// Name prefixes that may be missing from the checkpoint (initialised fresh).
    #[serde(default = "default_allow_missing")]
    pub allow_missing: Vec<String>,
}

impl Default for InitSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn one() -> f64 {
    1.0
}

/// One dataset of the mixture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    /// Registry name or alias (`fractal20220817_data`, `bridge_orig`, yours).
    pub name: String,
    /// Mixture weight (> 0; normalised over the datasets).
    #[serde(default = "one")]
    pub weight: f64,
    /// Data directory for this dataset (default: `data.root`).
    #[serde(default)]
    pub path: Option<String>,
    /// Dataset whose statistics normalise this one (default: its own; e.g. a `_val` split
    /// uses the train split's).
    #[serde(default)]
    pub stats: Option<String>,
}

fn default_stride() -> usize {
    1
}
fn default_chunk() -> usize {
    6
}

/// The training window; frame count and size come from the model config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowSection {
    /// Steps between consecutive frames.
    #[serde(default = "default_stride")]
    pub frame_stride: usize,
    /// Actions per window; must equal `config.model.num_action_tokens`.
    #[serde(default = "default_chunk")]
    pub action_chunk: usize,
    #[serde(default)]
    pub action_order: ActionOrder,
}

impl Default for WindowSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn default_holdout_fraction() -> f64 {
    0.1
}

/// Held-out episodes for validation: a seeded fraction per dataset, or explicit indices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HoldoutSection {
    #[serde(default = "default_holdout_fraction")]
    pub fraction: f64,
    /// `{dataset: [episode, ...]}`; when given for a dataset it replaces the fraction.
    #[serde(default)]
    pub episodes: std::collections::BTreeMap<String, Vec<usize>>,
    /// Whole datasets used only for validation (e.g. a dataset's `val` split); when given,
    /// `fraction` applies only to datasets without such a split (set it to 0 to train on all).
    #[serde(default)]
    pub datasets: Vec<DatasetEntry>,
}

impl Default for HoldoutSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn default_robot_id() -> u32 {
    crate::bundle::RELEASED_ROBOT_ID
}
fn default_episode_cache() -> usize {
    64
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Default data directory (a TFDS data dir holding `<name>/<version>/`, or a LeRobot root).
    pub root: String,
    /// Extra dataset configs (JSON, the shape of `src/data/registry.json`).
    #[serde(default)]
    pub registry: Option<String>,
    pub datasets: Vec<DatasetEntry>,
    #[serde(default)]
    pub window: WindowSection,
    #[serde(default)]
    pub holdout: HoldoutSection,
    /// `norm_stats.json` to use: read when the file exists, else computed once over the
    /// training episodes and written there; unset: computed at start (a resumed run reads its
    /// checkpoint's).
    #[serde(default)]
    pub norm_stats: Option<String>,
    /// Robot id fed to the action head for every sample.
    #[serde(default = "default_robot_id")]
    pub robot_id: u32,
    /// Decoded episodes kept in memory (small datasets fit entirely).
    #[serde(default = "default_episode_cache")]
    pub episode_cache: usize,
    /// Latents from the frozen VAE: `sample` (released: mean + std·ε) or `mode` (the mean; for
    /// random test VAEs whose posterior std swamps the mean — `predict` always samples).
    #[serde(default)]
    pub vae_posterior: Posterior,
    /// Windows whose frozen-VAE posterior moments are kept in memory (0 = encode every time;
    /// the posterior sample is drawn fresh either way).
    #[serde(default)]
    pub memo_latents: usize,
    /// T5 embedding cache directory (one file per instruction, encoded the first time a batch
    /// needs it; default `RUN_DIR/text-cache`).
    #[serde(default)]
    pub text_cache: Option<String>,
    /// OpenVLA-style image augmentation of on-the-fly training windows (random resized crop,
    /// colour jitter; off unless `augment.enabled`). Validation windows are never augmented.
    #[serde(default)]
    pub augment: AugmentConfig,
    /// A `videovla preprocess` cache directory: training windows (their VAE posterior, T5
    /// embedding and actions) come from it instead of being encoded on the fly; its VAE, T5,
    /// window and norm stats must match the recipe. Validation stays on the fly.
    #[serde(default)]
    pub latent_cache: Option<PathBuf>,
    /// Training micro-batches built ahead of the step on a background thread (windows, text
    /// embeddings and VAE moments), so the data overlaps the DiT's compute; 0 = built when the
    /// step needs them. The values are the same either way.
    #[serde(default = "default_prefetch")]
    pub prefetch: usize,
}

fn default_prefetch() -> usize {
    1
}

/// Which latent of the VAE posterior the trainer uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Posterior {
    #[default]
    Sample,
    Mode,
}

fn default_lr() -> f64 {
    1e-5
}
fn default_betas() -> [f64; 2] {
    [0.9, 0.999]
}
fn default_eps() -> f64 {
    1e-8
}
fn default_wd() -> f64 {
    1e-4
}

/// AdamW with decoupled weight decay (`torch.optim.AdamW`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerSection {
    #[serde(default = "default_lr")]
    pub lr: f64,
    #[serde(default = "default_betas")]
    pub betas: [f64; 2],
    #[serde(default = "default_eps")]
    pub eps: f64,
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
}

impl Default for OptimizerSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScheduleKind {
    Constant,
    #[default]
    Cosine,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleSection {
    #[serde(default)]
    pub kind: ScheduleKind,
    /// Linear warmup from 0 over this many optimiser steps.
    #[serde(default)]
    pub warmup_steps: usize,
    /// Cosine floor as a fraction of `optimizer.lr`.
    #[serde(default)]
    pub min_lr_ratio: f64,
}

impl Default for ScheduleSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// f32 weights and compute.
    #[default]
    F32,
    /// bf16 compute with f32 master weights (no loss scaling; CUDA only).
    Bf16,
}

fn default_every() -> usize {
    500
}
fn default_keep() -> usize {
    3
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointSection {
    /// Write `RUN_DIR/step-N/` every this many optimiser steps (and at the end).
    #[serde(default = "default_every")]
    pub every: usize,
    /// Keep this many newest checkpoints (0 = all).
    #[serde(default = "default_keep")]
    pub keep_last: usize,
}

impl Default for CheckpointSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn default_val_batches() -> usize {
    4
}
fn default_open_loop() -> usize {
    16
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationSection {
    /// Validate every this many optimiser steps (0 = only at the end).
    #[serde(default = "default_every")]
    pub every: usize,
    /// Held-out batches for the validation loss (fixed windows and noise).
    #[serde(default = "default_val_batches")]
    pub batches: usize,
    /// Held-out windows sampled open loop for the action MSE (0 = skip).
    #[serde(default = "default_open_loop")]
    pub open_loop_windows: usize,
    /// Action chunks sampled per open-loop window (independent noise); the MSE is reported for
    /// the first sample alone and for the mean of all of them (an estimate of the policy's mean).
    #[serde(default = "default_open_loop_samples")]
    pub open_loop_samples: usize,
}

fn default_open_loop_samples() -> usize {
    1
}

impl Default for ValidationSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SyncArg {
    #[default]
    Sync,
    Async,
}

fn default_text_dropout() -> f64 {
    crate::diffusion::loss::TEXT_DROPOUT
}
fn default_image_dropout() -> f64 {
    crate::diffusion::loss::IMAGE_DROPOUT
}
fn default_true() -> bool {
    true
}

/// Loss-side switches (the model-side ones are in `config.model`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectiveSection {
    #[serde(default = "one")]
    pub video_loss_weight: f64,
    #[serde(default = "one")]
    pub action_loss_weight: f64,
    /// `sync` (released: one t for video and actions) or `async` (independent t).
    #[serde(default)]
    pub timestep_sync: SyncArg,
    #[serde(default = "default_text_dropout")]
    pub text_dropout: f64,
    #[serde(default = "default_image_dropout")]
    pub image_dropout: f64,
    /// Pixel noise on the observation frame (`add_noise_to_first_frame`).
    #[serde(default = "default_true")]
    pub augment_observation: bool,
}

impl Default for ObjectiveSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn default_nan_limit() -> usize {
    10
}

/// Which parameters train: glob patterns (`*` any run of characters) over DiT names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainableSection {
    #[serde(default = "default_trainable")]
    pub patterns: Vec<String>,
}

fn default_trainable() -> Vec<String> {
    vec!["*".into()]
}

impl Default for TrainableSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

/// A whole training recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    #[serde(default)]
    pub name: Option<String>,
    /// The videovla config trained (model / vae / text / diffusion); a preset name is expanded.
    pub config: Config,
    #[serde(default)]
    pub init: InitSection,
    pub data: DataSection,
    #[serde(default)]
    pub optimizer: OptimizerSection,
    #[serde(default)]
    pub schedule: ScheduleSection,
    #[serde(default = "one_usize")]
    pub batch_size: usize,
    /// Micro-batches summed per optimiser step (effective batch = batch_size x grad_accum).
    #[serde(default = "one_usize")]
    pub grad_accum: usize,
    /// Global-norm clipping (`clip_grad_norm_`); null = off.
    #[serde(default)]
    pub clip_grad_norm: Option<f64>,
    pub max_steps: usize,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub precision: Precision,
    /// Activation checkpointing per transformer block (diffusers `enable_gradient_checkpointing`):
    /// the backward recomputes each block instead of keeping its activations. Same gradients.
    #[serde(default)]
    pub gradient_checkpointing: bool,
    #[serde(default)]
    pub trainable: TrainableSection,
    #[serde(default)]
    pub checkpoint: CheckpointSection,
    /// Log a metrics line every this many optimiser steps.
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    #[serde(default)]
    pub validation: ValidationSection,
    #[serde(default)]
    pub objective: ObjectiveSection,
    /// Abort after this many consecutive non-finite steps (each is skipped and counted).
    #[serde(default = "default_nan_limit")]
    pub max_consecutive_nonfinite: usize,
}

fn one_usize() -> usize {
    1
}
fn default_log_every() -> usize {
    10
}

/// The checks every training recipe (DiT and VAE) shares: AdamW settings, the LR schedule,
/// counts that must be >= 1, and the clipping threshold.
pub(crate) fn validate_loop(
    o: &OptimizerSection,
    schedule: &ScheduleSection,
    counts: &[(&str, usize)],
    clip_grad_norm: Option<f64>,
) -> Result<()> {
    if !(o.lr.is_finite() && o.lr > 0.0) {
        return Err(Error::field("optimizer.lr", o.lr, "a finite number > 0"));
    }
    if !o.betas.iter().all(|b| (0.0..1.0).contains(b)) {
        return Err(Error::field(
            "optimizer.betas",
            format!("{:?}", o.betas),
            "each in [0, 1)",
        ));
    }
    if o.eps.is_nan() || o.eps <= 0.0 || o.weight_decay.is_nan() || o.weight_decay < 0.0 {
        return Err(Error::field(
            "optimizer.eps / weight_decay",
            format!("{} / {}", o.eps, o.weight_decay),
            "eps > 0, weight_decay >= 0",
        ));
    }
    if !(0.0..=1.0).contains(&schedule.min_lr_ratio) {
        return Err(Error::field(
            "schedule.min_lr_ratio",
            schedule.min_lr_ratio,
            "0..=1",
        ));
    }
    for &(k, v) in counts {
        if v == 0 {
            return Err(Error::field(k, 0, ">= 1"));
        }
    }
    if let Some(c) = clip_grad_norm {
        if !(c.is_finite() && c > 0.0) {
            return Err(Error::field(
                "clip_grad_norm",
                c,
                "a finite number > 0 or null",
            ));
        }
    }
    Ok(())
}

/// The text of the built-in recipe `name_or_path` (from `builtin`), or of that file, and where
/// it came from; `kind` names the recipe family in the error.
pub(crate) fn recipe_source(
    name_or_path: &str,
    builtin: &[(&str, &str)],
    kind: &str,
) -> Result<(String, String)> {
    if let Some((n, t)) = builtin.iter().find(|(n, _)| *n == name_or_path) {
        return Ok((t.to_string(), format!("recipe `{n}`")));
    }
    let p = Path::new(name_or_path);
    if !p.is_file() {
        let names: Vec<_> = builtin.iter().map(|(n, _)| *n).collect();
        return Err(Error::msg(format!(
            "{kind} `{name_or_path}` is neither a file nor a built-in recipe ({})",
            names.join(", ")
        )));
    }
    Ok((crate::error::read_to_string(p)?, p.display().to_string()))
}

/// A parsed recipe document with `overrides` (`a.b=json`) applied, as `T`. With overrides the
/// document first round-trips through `T`, so fields left to their defaults can be set too.
pub(crate) fn with_overrides<T: Serialize + serde::de::DeserializeOwned>(
    mut doc: serde_json::Value,
    origin: &str,
    overrides: &[String],
) -> Result<T> {
    let bad = |m: String| Error::Config {
        origin: origin.to_string(),
        message: m,
    };
    if !overrides.is_empty() {
        let full: T = serde_json::from_value(doc).map_err(|e| bad(e.to_string()))?;
        doc = serde_json::to_value(&full).map_err(|e| bad(e.to_string()))?;
    }
    for o in overrides {
        crate::config::set_path(&mut doc, o)?;
    }
    serde_json::from_value(doc).map_err(|e| Error::Config {
        origin: if overrides.is_empty() {
            origin.to_string()
        } else {
            format!("{origin} after --set {}", overrides.join(" "))
        },
        message: e.to_string(),
    })
}

impl TrainConfig {
    /// A recipe name (`demo`, `oxe-pretrain`, `finetune`) or JSON file, with `--set` overrides.
    pub fn load(name_or_path: &str, overrides: &[String]) -> Result<Self> {
        let (text, origin) = recipe_source(name_or_path, RECIPES, "recipe")?;
        Self::from_json_str(&text, &origin, overrides)
    }

    /// Parses a recipe; `config` given as a string (preset name or file) is expanded to the
    /// full videovla config before `overrides` apply.
    pub fn from_json_str(text: &str, origin: &str, overrides: &[String]) -> Result<Self> {
        let bad = |m: String| Error::Config {
            origin: origin.to_string(),
            message: m,
        };
        let mut doc: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        if let Some(serde_json::Value::String(name)) = doc.get("config") {
            let c = Config::load(name, &[])?;
            doc["config"] = serde_json::to_value(&c).map_err(|e| bad(e.to_string()))?;
        }
        let cfg: Self = with_overrides(doc, origin, overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("recipe serializes")
    }

    /// Effective batch per optimiser step.
    pub fn effective_batch(&self) -> usize {
        self.batch_size * self.grad_accum
    }

    pub fn validate(&self) -> Result<()> {
        self.config.validate()?;
        let m = &self.config.model;
        if !m.has_actions() {
            return Err(Error::field(
                "config.model.num_action_tokens",
                0,
                ">= 1 (VideoVLA trains an action head)",
            ));
        }
        if self.data.window.action_chunk != m.num_action_tokens {
            return Err(Error::field(
                "data.window.action_chunk",
                self.data.window.action_chunk,
                format!("config.model.num_action_tokens ({})", m.num_action_tokens),
            ));
        }
        if m.action_dim != crate::data::transforms::ACTION_DIM {
            return Err(Error::field(
                "config.model.action_dim",
                m.action_dim,
                format!(
                    "{} (the standardised OXE action)",
                    crate::data::transforms::ACTION_DIM
                ),
            ));
        }
        if self.data.window.frame_stride == 0 {
            return Err(Error::field("data.window.frame_stride", 0, ">= 1"));
        }
        if self.data.datasets.is_empty() {
            return Err(Error::field("data.datasets", "[]", "at least one dataset"));
        }
        for (i, d) in self.data.datasets.iter().enumerate() {
            if !(d.weight.is_finite() && d.weight > 0.0) {
                return Err(Error::field(
                    format!("data.datasets[{i}].weight"),
                    d.weight,
                    "a finite number > 0",
                ));
            }
        }
        if !(0.0..1.0).contains(&self.data.holdout.fraction) {
            return Err(Error::field(
                "data.holdout.fraction",
                self.data.holdout.fraction,
                "0 <= fraction < 1",
            ));
        }
        if m.num_robot_ids > 0 && self.data.robot_id as usize >= m.num_robot_ids {
            return Err(Error::field(
                "data.robot_id",
                self.data.robot_id,
                format!("0..{} (config.model.num_robot_ids)", m.num_robot_ids),
            ));
        }
        validate_loop(
            &self.optimizer,
            &self.schedule,
            &[
                ("batch_size", self.batch_size),
                ("grad_accum", self.grad_accum),
                ("max_steps", self.max_steps),
                ("log_every", self.log_every),
                ("checkpoint.every", self.checkpoint.every),
                ("max_consecutive_nonfinite", self.max_consecutive_nonfinite),
            ],
            self.clip_grad_norm,
        )?;
        self.data.augment.validate().map_err(|e| match e {
            Error::ConfigField {
                field,
                value,
                expected,
            } => Error::ConfigField {
                field: format!("data.{field}"),
                value,
                expected,
            },
            e => e,
        })?;
        // A memo keyed by window would freeze each window's first augmented view.
        if self.data.augment.enabled && self.data.memo_latents > 0 {
            return Err(Error::field(
                "data.memo_latents",
                self.data.memo_latents,
                "0 while data.augment.enabled is true (augmented frames encode anew every draw)",
            ));
        }
        if self.init.from != InitFrom::Scratch && self.init.path.is_none() {
            return Err(Error::field(
                "init.path",
                "null",
                format!("a checkpoint path (init.from = {:?})", self.init.from),
            ));
        }
        for (k, v) in [
            ("objective.text_dropout", self.objective.text_dropout),
            ("objective.image_dropout", self.objective.image_dropout),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::field(k, v, "0..=1"));
            }
        }
        if self.trainable.patterns.is_empty() {
            return Err(Error::field(
                "trainable.patterns",
                "[]",
                "at least one pattern (\"*\" = every DiT parameter)",
            ));
        }
        Ok(())
    }
}

/// `*`-glob match (any run of characters, including dots).
pub fn glob_match(pattern: &str, name: &str) -> bool {
    fn rec(p: &[u8], n: &[u8]) -> bool {
        match p.split_first() {
            None => n.is_empty(),
            Some((b'*', rest)) => (0..=n.len()).any(|i| rec(rest, &n[i..])),
            Some((c, rest)) => n.first() == Some(c) && rec(rest, &n[1..]),
        }
    }
    rec(pattern.as_bytes(), name.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recipes_parse_and_validate() {
        for (name, _) in RECIPES {
            let r = TrainConfig::load(name, &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(r.max_steps > 0, "{name}");
        }
        let r = TrainConfig::load("oxe-pretrain", &[]).unwrap();
        assert_eq!(r.effective_batch(), 256);
        assert_eq!(r.optimizer.lr, 1e-5);
        assert_eq!(r.optimizer.weight_decay, 1e-4);
        assert_eq!(r.max_steps, 100_000);
        assert_eq!(r.config.model.num_layers, 42);
        assert_eq!(
            TrainConfig::load("finetune", &[]).unwrap().max_steps,
            15_000
        );
    }

    #[test]
    fn overrides_reach_the_expanded_preset() {
        let r = TrainConfig::load(
            "demo",
            &[
                "config.model.attention=causal".into(),
                "config.model.objective=action_only".into(),
                "optimizer.lr=0.001".into(),
            ],
        )
        .unwrap();
        assert_eq!(
            r.config.model.attention,
            crate::models::transformer::AttentionMode::Causal
        );
        assert_eq!(r.optimizer.lr, 1e-3);
        let e = TrainConfig::load("demo", &["optimizer.lrr=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("lrr") && e.contains("lr"), "{e}");
        // Async noising trains: the DiT takes a separate action timestep.
        let r = TrainConfig::load("demo", &["objective.timestep_sync=async".into()]).unwrap();
        assert_eq!(r.objective.timestep_sync, SyncArg::Async);
        let e = TrainConfig::load("demo", &["data.window.action_chunk=4".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("num_action_tokens"), "{e}");
        // The demo memoises latents, which augmentation would freeze.
        let e = TrainConfig::load("demo", &["data.augment.enabled=true".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("data.memo_latents") && e.contains("augment"),
            "{e}"
        );
        TrainConfig::load(
            "demo",
            &[
                "data.augment.enabled=true".into(),
                "data.memo_latents=0".into(),
            ],
        )
        .unwrap();
    }

    #[test]
    fn unknown_keys_are_errors() {
        let e = TrainConfig::from_json_str(
            r#"{"config": "tiny", "data": {"root": ".", "datasets": [{"name": "x"}]}, "max_steps": 1, "_comment": "no"}"#,
            "test",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("_comment"), "{e}");
    }

    #[test]
    fn globs() {
        assert!(glob_match("*", "a.b"));
        assert!(glob_match("action*", "action_proj.weight"));
        assert!(glob_match(
            "*lora_A*",
            "transformer_blocks.0.attn1.to_q.lora_A.weight"
        ));
        assert!(!glob_match("action*", "patch_embed.proj.weight"));
        assert!(glob_match(
            "transformer_blocks.*.attn1.*",
            "transformer_blocks.1.attn1.to_k.bias"
        ));
    }
}
