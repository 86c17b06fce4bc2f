//! The VAE training recipe (`configs/demo-vae.json`): the `AutoencoderKLCogVideoX` config
//! trained from scratch or the `init` VAE fine-tuned (whole, or its decoder), the clips of the
//! registered datasets it reads, the loss (L1 / L2 reconstruction + `kl_weight` · KL), and the
//! optimiser, schedule, checkpoint and validation sections shared with `videovla train`.
//! Unknown keys are errors; `--set a.b=v` overrides any field.

use crate::data::augment::AugmentConfig;
use crate::data::window::WindowSpec;
use crate::models::vae::VaeConfig;
use crate::train::config::{
    recipe_source, validate_loop, with_overrides, CheckpointSection, DataSection, DatasetEntry,
    HoldoutSection, OptimizerSection, Posterior, ScheduleSection, WindowSection,
};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// VAE recipes shipped in `configs/` (name, JSON text), so `--config demo-vae` works anywhere.
pub const VAE_RECIPES: &[(&str, &str)] =
    &[("demo-vae", include_str!("../../../configs/demo-vae.json"))];

/// Which parameters train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TrainPart {
    /// Encoder, decoder and the optional quant convs.
    #[default]
    Full,
    /// `decoder.*` and `post_quant_conv.*` only; the encoder (so the latent space a DiT was
    /// trained on) stays fixed. Needs `init`.
    Decoder,
}

/// The reconstruction term (`F.l1_loss` / `F.mse_loss`, mean over every element).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReconLoss {
    #[default]
    L1,
    L2,
}

fn default_frames() -> usize {
    9
}
fn default_size() -> usize {
    64
}
fn default_stride() -> usize {
    1
}
fn default_episode_cache() -> usize {
    64
}

/// Where the training clips come from: `frames` consecutive frames (4k+1, every
/// `frame_stride`-th step) of the registered datasets' episodes, resized to `height` x `width`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeDataSection {
    /// Default data directory (a TFDS data dir, or a LeRobot root).
    pub root: String,
    /// Extra dataset configs (JSON, the shape of `src/data/registry.json`).
    #[serde(default)]
    pub registry: Option<String>,
    pub datasets: Vec<DatasetEntry>,
    #[serde(default)]
    pub holdout: HoldoutSection,
    #[serde(default = "default_frames")]
    pub frames: usize,
    #[serde(default = "default_stride")]
    pub frame_stride: usize,
    #[serde(default = "default_size")]
    pub height: usize,
    #[serde(default = "default_size")]
    pub width: usize,
    /// Decoded episodes kept in memory.
    #[serde(default = "default_episode_cache")]
    pub episode_cache: usize,
    /// OpenVLA-style augmentation of training clips (off unless `augment.enabled`).
    #[serde(default)]
    pub augment: AugmentConfig,
}

impl VaeDataSection {
    /// The DiT trainer's data section with this one's fields (the rest unused by clips), so
    /// both trainers open, split and draw their datasets through `train::datasets`.
    pub fn as_data_section(&self) -> DataSection {
        DataSection {
            root: self.root.clone(),
            registry: self.registry.clone(),
            datasets: self.datasets.clone(),
            window: WindowSection {
                frame_stride: self.frame_stride,
                ..WindowSection::default()
            },
            holdout: self.holdout.clone(),
            norm_stats: None,
            robot_id: 0,
            episode_cache: self.episode_cache,
            vae_posterior: Posterior::Sample,
            memo_latents: 0,
            text_cache: None,
            augment: self.augment.clone(),
            latent_cache: None,
            prefetch: 0,
        }
    }

    pub fn window_spec(&self) -> Result<WindowSpec> {
        let spec = WindowSpec {
            num_frames: self.frames,
            frame_stride: self.frame_stride,
            height: self.height,
            width: self.width,
            ..WindowSpec::default()
        };
        spec.validate().map_err(|e| match e {
            Error::ConfigField {
                field,
                value,
                expected,
            } => Error::ConfigField {
                // The recipe calls WindowSpec's `num_frames` `frames`.
                field: format!("data.{}", field.replace("num_frames", "frames")),
                value,
                expected,
            },
            e => e,
        })?;
        Ok(spec)
    }
}

fn default_val_every() -> usize {
    200
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeValidationSection {
    /// Reconstruction PSNR of the held-out clips every this many steps (0 = only at the end).
    #[serde(default = "default_val_every")]
    pub every: usize,
    /// Held-out clips scored (whole consecutive clips of each held-out episode, taken in
    /// order; 0 = all of them).
    #[serde(default)]
    pub max_clips: usize,
}

impl Default for VaeValidationSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

fn default_kl_weight() -> f64 {
    1e-6
}
fn one() -> usize {
    1
}
fn default_log_every() -> usize {
    10
}
fn default_nan_limit() -> usize {
    10
}
fn default_lr() -> f64 {
    1e-4
}
fn default_optimizer() -> OptimizerSection {
    OptimizerSection {
        lr: default_lr(),
        ..OptimizerSection::default()
    }
}

/// A whole VAE training recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeTrainConfig {
    #[serde(default)]
    pub name: Option<String>,
    /// The architecture trained from scratch (a diffusers `vae/config.json`); must be absent
    /// when `init` is given (the init directory's config is used).
    #[serde(default)]
    pub vae: Option<VaeConfig>,
    /// A diffusers `vae/` directory to fine-tune.
    #[serde(default)]
    pub init: Option<String>,
    #[serde(default)]
    pub train: TrainPart,
    #[serde(default)]
    pub loss: ReconLoss,
    /// Weight of the posterior's KL to N(0, I) (diffusers `DiagonalGaussianDistribution.kl`,
    /// averaged over the batch).
    #[serde(default = "default_kl_weight")]
    pub kl_weight: f64,
    pub data: VaeDataSection,
    #[serde(default = "default_optimizer")]
    pub optimizer: OptimizerSection,
    #[serde(default)]
    pub schedule: ScheduleSection,
    #[serde(default = "one")]
    pub batch_size: usize,
    #[serde(default = "one")]
    pub grad_accum: usize,
    /// Global-norm clipping (`clip_grad_norm_`); null = off.
    #[serde(default)]
    pub clip_grad_norm: Option<f64>,
    pub max_steps: usize,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub checkpoint: CheckpointSection,
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    #[serde(default)]
    pub validation: VaeValidationSection,
    #[serde(default = "default_nan_limit")]
    pub max_consecutive_nonfinite: usize,
}

impl VaeTrainConfig {
    /// A built-in recipe name (`demo-vae`) or a JSON file, with `--set` overrides.
    pub fn load(name_or_path: &str, overrides: &[String]) -> Result<Self> {
        let (text, origin) = recipe_source(name_or_path, VAE_RECIPES, "VAE recipe")?;
        Self::from_json_str(&text, &origin, overrides)
    }

    /// Parses a recipe, then applies `overrides` (`a.b=json`) to it.
    pub fn from_json_str(text: &str, origin: &str, overrides: &[String]) -> Result<Self> {
        let doc: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::Config {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        let cfg: Self = with_overrides(doc, origin, overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("recipe serializes")
    }

    pub fn effective_batch(&self) -> usize {
        self.batch_size * self.grad_accum
    }

    /// The architecture: `vae`, or the `init` directory's `config.json`.
    pub fn vae_config(&self) -> Result<VaeConfig> {
        match (&self.vae, &self.init) {
            (Some(c), None) => Ok(c.clone()),
            (None, Some(dir)) => VaeConfig::from_path(Path::new(dir)),
            _ => unreachable!("validate() demands exactly one of vae / init"),
        }
    }

    pub fn validate(&self) -> Result<()> {
        match (&self.vae, &self.init) {
            (Some(c), None) => c.validate()?,
            (None, Some(_)) => {}
            (Some(_), Some(_)) => {
                return Err(Error::field(
                    "vae / init",
                    "both set",
                    "`vae` (a config trained from scratch) or `init` (a VAE directory to \
                     fine-tune, whose config.json is used), not both",
                ))
            }
            (None, None) => {
                return Err(Error::field(
                    "vae / init",
                    "neither set",
                    "`vae` (a config trained from scratch) or `init` (a VAE directory)",
                ))
            }
        }
        if self.train == TrainPart::Decoder && self.init.is_none() {
            return Err(Error::field(
                "train",
                "decoder",
                "`full` when training from scratch (decoder-only training keeps the `init` \
                 VAE's encoder)",
            ));
        }
        if !(self.kl_weight.is_finite() && self.kl_weight >= 0.0) {
            return Err(Error::field(
                "kl_weight",
                self.kl_weight,
                "a finite number >= 0",
            ));
        }
        let d = &self.data;
        if d.datasets.is_empty() {
            return Err(Error::field("data.datasets", "[]", "at least one dataset"));
        }
        for (i, e) in d.datasets.iter().enumerate() {
            if !(e.weight.is_finite() && e.weight > 0.0) {
                return Err(Error::field(
                    format!("data.datasets[{i}].weight"),
                    e.weight,
                    "a finite number > 0",
                ));
            }
        }
        if !(0.0..1.0).contains(&d.holdout.fraction) {
            return Err(Error::field(
                "data.holdout.fraction",
                d.holdout.fraction,
                "0 <= fraction < 1",
            ));
        }
        d.window_spec()?;
        if !((d.frames - 1) / crate::data::window::VAE_TIME_STRIDE).is_multiple_of(2) {
            return Err(Error::field(
                "data.frames",
                d.frames,
                "8k+1 (9, 17, 25, ...): the decoder gives a clip its frame count back only for \
                 an odd number of latent frames (upstream `_decode` batches 2 latent frames and \
                 doubles an even chunk whole in time)",
            ));
        }
        if let Some(c) = &self.vae {
            let s = c.spatial_factor();
            if !d.height.is_multiple_of(s) || !d.width.is_multiple_of(s) {
                return Err(Error::field(
                    "data.height / data.width",
                    format!("{} / {}", d.height, d.width),
                    format!("multiples of the VAE's spatial factor {s}"),
                ));
            }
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
        d.augment.validate().map_err(|e| match e {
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
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_recipe_parses_and_overrides_apply() {
        let r = VaeTrainConfig::load("demo-vae", &[]).unwrap();
        let c = r.vae_config().unwrap();
        assert_eq!((c.spatial_factor(), c.temporal_factor()), (8, 4));
        let r = VaeTrainConfig::load("demo-vae", &["loss=\"l2\"".into(), "max_steps=3".into()])
            .unwrap();
        assert_eq!((r.loss, r.max_steps), (ReconLoss::L2, 3));
    }

    #[test]
    fn bad_recipes_are_refused() {
        let e = VaeTrainConfig::load("demo-vae", &["losss=\"l2\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("losss"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["loss=\"l3\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("l3") && e.contains("l1"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["train=\"decoder\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("train") && e.contains("init"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["init=\"some/vae\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("not both"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["data.frames=8".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("data.frames") && e.contains("4k+1"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["data.height=60".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("spatial factor 8"), "{e}");
        let e = VaeTrainConfig::load("demo-vae", &["data.frames=5".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("8k+1"), "{e}");
    }
}
