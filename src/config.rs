//! The videovla run/checkpoint config: a model section (diffusers transformer keys + actions),
//! where the VAE and text encoder come from, and the diffusion settings. Presets live in
//! `configs/` and are embedded in the binary, so `--config tiny` works from any directory.
//! Unknown keys are errors; `--set a.b=v` overrides any existing field.

use crate::diffusion::kinds::{BetaSchedule, CfgMode, PredictionType, SamplerKind};
use crate::models::transformer::TransformerConfig;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Named presets shipped in `configs/` (name, JSON text).
pub const PRESETS: &[(&str, &str)] = &[
    ("videovla-5b", include_str!("../configs/videovla-5b.json")),
    ("tiny", include_str!("../configs/tiny.json")),
];

fn default_vae_scaling() -> f64 {
    0.7
}
fn default_latent_channels() -> usize {
    16
}
fn default_spatial_compression() -> usize {
    8
}
fn default_max_length() -> usize {
    226
}
fn default_text_dim() -> usize {
    4096
}
fn default_train_timesteps() -> usize {
    1000
}
fn default_beta_start() -> f64 {
    0.00085
}
fn default_beta_end() -> f64 {
    0.012
}
fn default_beta_schedule() -> BetaSchedule {
    BetaSchedule::ScaledLinear
}
fn default_prediction_type() -> PredictionType {
    PredictionType::VPrediction
}
fn default_true() -> bool {
    true
}
fn default_one() -> f64 {
    1.0
}
fn default_sampler() -> SamplerKind {
    SamplerKind::DpmPp2mSde
}
fn default_steps() -> usize {
    50
}
fn default_cfg_scale() -> f64 {
    6.0
}
fn default_cfg_mode() -> CfgMode {
    CfgMode::Dynamic
}
fn default_cfg_exp() -> f64 {
    5.0
}

/// The 3D causal VAE used to encode observations and decode imagined frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeSection {
    /// Local `vae/` directory or hub id (e.g. `THUDM/CogVideoX-5b-I2V` + subfolder `vae`).
    #[serde(default)]
    pub source: Option<String>,
    /// Latents are multiplied by this after encoding (0.7 for CogVideoX-5B and VideoVLA).
    #[serde(default = "default_vae_scaling")]
    pub scaling_factor: f64,
    #[serde(default = "default_latent_channels")]
    pub latent_channels: usize,
    #[serde(default = "default_spatial_compression")]
    pub spatial_compression: usize,
}

impl Default for VaeSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

/// The T5 text encoder and its tokenizer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextSection {
    /// Local `text_encoder/` directory or hub id (`google/t5-v1_1-xxl`).
    #[serde(default)]
    pub source: Option<String>,
    /// `spiece.model`, `tokenizer.json` or a directory holding either.
    #[serde(default)]
    pub tokenizer: Option<String>,
    /// Instructions are padded/truncated to this many tokens (226 in CogVideoX and VideoVLA).
    #[serde(default = "default_max_length")]
    pub max_length: usize,
    /// T5 d_model (4096 for T5-v1.1-XXL); must equal `model.text_embed_dim`.
    #[serde(default = "default_text_dim")]
    pub embed_dim: usize,
}

impl Default for TextSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

/// Noise schedule and sampler defaults (`CogVideoXDDIMScheduler` / the released sampler).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionSection {
    #[serde(default = "default_train_timesteps")]
    pub num_train_timesteps: usize,
    #[serde(default = "default_beta_start")]
    pub beta_start: f64,
    #[serde(default = "default_beta_end")]
    pub beta_end: f64,
    /// `scaled_linear` (CogVideoX) or `linear`.
    #[serde(default = "default_beta_schedule")]
    pub beta_schedule: BetaSchedule,
    /// `v_prediction`, the only one supported (diffusers' `epsilon` and `sample` are refused).
    #[serde(default = "default_prediction_type")]
    pub prediction_type: PredictionType,
    #[serde(default = "default_true")]
    pub rescale_betas_zero_snr: bool,
    #[serde(default = "default_one")]
    pub snr_shift_scale: f64,
    /// `ddim` or `dpmpp2m-sde` (the released sampler).
    #[serde(default = "default_sampler")]
    pub sampler: SamplerKind,
    #[serde(default = "default_steps")]
    pub num_inference_steps: usize,
    #[serde(default = "default_cfg_scale")]
    pub cfg_scale: f64,
    /// `dynamic` (released: scale follows the timestep), `constant` or `none`.
    #[serde(default = "default_cfg_mode")]
    pub cfg: CfgMode,
    /// Exponent of the dynamic CFG schedule (5 in the release).
    #[serde(default = "default_cfg_exp")]
    pub cfg_exp: f64,
}

impl Default for DiffusionSection {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

/// A whole videovla config (`config.json` of a videovla checkpoint, or a preset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub name: Option<String>,
    pub model: TransformerConfig,
    #[serde(default)]
    pub vae: VaeSection,
    #[serde(default)]
    pub text: TextSection,
    #[serde(default)]
    pub diffusion: DiffusionSection,
}

impl Config {
    /// Parses a JSON document; `origin` (a path or preset name) goes into errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::Config {
            origin: origin.to_string(),
            message: e.to_string(),
        })
    }

    /// Loads a preset by name (`tiny`, `videovla-5b`) or a JSON file by path, applies
    /// `key.path=value` overrides, and validates.
    pub fn load(name_or_path: &str, overrides: &[String]) -> Result<Self> {
        let (text, origin) = match PRESETS.iter().find(|(n, _)| *n == name_or_path) {
            Some((n, t)) => (t.to_string(), format!("preset `{n}`")),
            None => {
                let p = Path::new(name_or_path);
                if !p.exists() {
                    let names: Vec<_> = PRESETS.iter().map(|(n, _)| *n).collect();
                    return Err(Error::msg(format!(
                        "config `{name_or_path}` is neither a file nor a preset (presets: {})",
                        names.join(", ")
                    )));
                }
                let p = if p.is_dir() {
                    p.join("config.json")
                } else {
                    p.to_path_buf()
                };
                (crate::error::read_to_string(&p)?, p.display().to_string())
            }
        };
        let cfg = Self::from_json_str(&text, &origin)?;
        let cfg = cfg.with_overrides(overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Applies `a.b.c=value` overrides. The path must name an existing field; the value is
    /// parsed as JSON, falling back to a plain string.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Self> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        let mut doc = serde_json::to_value(self).map_err(|e| Error::msg(e.to_string()))?;
        for o in overrides {
            set_path(&mut doc, o)?;
        }
        serde_json::from_value(doc).map_err(|e| Error::Config {
            origin: format!("after --set {}", overrides.join(" ")),
            message: e.to_string(),
        })
    }

    /// Checks every section; the error names the dotted field, the value and the allowed range.
    pub fn validate(&self) -> Result<()> {
        self.model.validate("model.")?;
        let d = &self.diffusion;
        if d.num_train_timesteps < 2 || d.num_train_timesteps > 100_000 {
            return Err(Error::field(
                "diffusion.num_train_timesteps",
                d.num_train_timesteps,
                "2..=100000",
            ));
        }
        if d.num_inference_steps == 0 || d.num_inference_steps > d.num_train_timesteps {
            return Err(Error::field(
                "diffusion.num_inference_steps",
                d.num_inference_steps,
                format!("1..={} (num_train_timesteps)", d.num_train_timesteps),
            ));
        }
        if !(d.beta_start > 0.0 && d.beta_start < d.beta_end && d.beta_end < 1.0) {
            return Err(Error::field(
                "diffusion.beta_start",
                format!("{} (beta_end {})", d.beta_start, d.beta_end),
                "0 < beta_start < beta_end < 1",
            ));
        }
        if d.prediction_type != PredictionType::VPrediction {
            return Err(Error::field(
                "diffusion.prediction_type",
                d.prediction_type,
                format!("\"{}\"", PredictionType::VPrediction),
            ));
        }
        if d.snr_shift_scale.is_nan() || d.snr_shift_scale <= 0.0 {
            return Err(Error::field(
                "diffusion.snr_shift_scale",
                d.snr_shift_scale,
                "a positive number",
            ));
        }
        if !d.cfg_scale.is_finite() || d.cfg_scale < 0.0 {
            return Err(Error::field(
                "diffusion.cfg_scale",
                d.cfg_scale,
                "a finite number >= 0",
            ));
        }
        if self.vae.scaling_factor.is_nan() || self.vae.scaling_factor <= 0.0 {
            return Err(Error::field(
                "vae.scaling_factor",
                self.vae.scaling_factor,
                "a positive number",
            ));
        }
        let expect_in = self.vae.latent_channels;
        if self.model.out_channels != expect_in {
            return Err(Error::field(
                "model.out_channels",
                self.model.out_channels,
                format!("vae.latent_channels ({expect_in})"),
            ));
        }
        if self.text.max_length != self.model.max_text_seq_length {
            return Err(Error::field(
                "text.max_length",
                self.text.max_length,
                format!(
                    "model.max_text_seq_length ({})",
                    self.model.max_text_seq_length
                ),
            ));
        }
        if self.text.embed_dim != self.model.text_embed_dim {
            return Err(Error::field(
                "text.embed_dim",
                self.text.embed_dim,
                format!("model.text_embed_dim ({})", self.model.text_embed_dim),
            ));
        }
        Ok(())
    }

    /// Observation/prediction resolution in pixels (height, width).
    pub fn image_size(&self) -> (usize, usize) {
        let s = self.vae.spatial_compression;
        (self.model.sample_height * s, self.model.sample_width * s)
    }

    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serializes")
    }
}

/// Sets `a.b.c=value` in a JSON document; every path component must already exist.
pub fn set_path(doc: &mut serde_json::Value, assignment: &str) -> Result<()> {
    let (path, raw) = assignment.split_once('=').ok_or_else(|| {
        Error::msg(format!(
            "--set `{assignment}`: expected KEY.PATH=VALUE, e.g. model.num_layers=4"
        ))
    })?;
    let path = path.trim();
    let value: serde_json::Value = serde_json::from_str(raw.trim())
        .unwrap_or_else(|_| serde_json::Value::String(raw.trim().to_string()));
    let mut cur = doc;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let obj = cur.as_object_mut().ok_or_else(|| {
            Error::msg(format!(
                "--set `{path}`: `{}` is not a section",
                parts[..i].join(".")
            ))
        })?;
        if !obj.contains_key(*part) {
            let mut keys: Vec<_> = obj.keys().cloned().collect();
            keys.sort();
            let hint = crate::util::did_you_mean(part, keys.iter().map(String::as_str))
                .map(|k| format!("did you mean `{k}`? "))
                .unwrap_or_default();
            return Err(Error::msg(format!(
                "--set `{path}`: unknown key `{part}` ({hint}known here: {})",
                keys.join(", ")
            )));
        }
        let next = obj.get_mut(*part).expect("checked");
        if i + 1 == parts.len() {
            *next = value;
            return Ok(());
        }
        cur = next;
    }
    Err(Error::msg(format!("--set `{assignment}`: empty key")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::RopeGrid;

    #[test]
    fn presets_parse_and_validate() {
        for (name, _) in PRESETS {
            let c = Config::load(name, &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(c.model.has_actions(), "{name}");
        }
        let c = Config::load("videovla-5b", &[]).unwrap();
        assert_eq!(c.model.num_layers, 42);
        assert_eq!(c.model.inner_dim(), 3072);
        assert_eq!(c.model.num_attention_heads, 48);
        assert_eq!(c.model.in_channels, 32);
        assert_eq!(c.image_size(), (256, 256));
        assert_eq!(c.model.latent_frames(), 13);
        assert_eq!(
            (
                c.model.num_action_tokens,
                c.model.action_dim,
                c.model.num_robot_ids
            ),
            (6, 7, 100)
        );
        assert_eq!(c.model.rope_grid, RopeGrid::Integer);
        assert_eq!(c.model.num_video_tokens(), 3328);
    }

    #[test]
    fn overrides_apply_and_unknown_keys_fail() {
        let c = Config::load(
            "tiny",
            &["model.num_layers=4".into(), "diffusion.sampler=ddim".into()],
        )
        .unwrap();
        assert_eq!(c.model.num_layers, 4);
        assert_eq!(c.diffusion.sampler, SamplerKind::Ddim);
        let e = Config::load("tiny", &["model.num_layerz=4".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("num_layerz") && e.contains("num_layers"), "{e}");
        let e = Config::load("tiny", &["model.num_layers".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("KEY.PATH=VALUE"), "{e}");
        let e = Config::load("tiny", &["model.num_layers=\"four\"".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("num_layers") || e.contains("invalid type"),
            "{e}"
        );
        let e = Config::load("tiny", &["diffusion.cfg=sometimes".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("diffusion.cfg") && e.contains("sometimes"),
            "{e}"
        );
    }

    #[test]
    fn unknown_keys_in_documents_are_errors() {
        let e = Config::from_json_str(r#"{"model": {}, "vea": {}}"#, "test")
            .unwrap_err()
            .to_string();
        assert!(e.contains("vea"), "{e}");
        let e = Config::load("no-such-preset", &[]).unwrap_err().to_string();
        assert!(e.contains("tiny") && e.contains("videovla-5b"), "{e}");
    }

    #[test]
    fn diffusion_names_are_typed_and_unknown_ones_list_the_valid_ones() {
        let c = Config::load(
            "tiny",
            &[
                "diffusion.cfg=none".into(),
                "diffusion.beta_schedule=linear".into(),
            ],
        )
        .unwrap();
        assert_eq!(
            (c.diffusion.cfg, c.diffusion.beta_schedule),
            (CfgMode::None, BetaSchedule::Linear)
        );
        // Written back with the same spellings.
        let j: serde_json::Value = serde_json::from_str(&c.to_json_pretty()).unwrap();
        assert_eq!(j["diffusion"]["cfg"], "none");
        assert_eq!(j["diffusion"]["sampler"], "dpmpp2m-sde");
        assert_eq!(j["diffusion"]["prediction_type"], "v_prediction");
        let e = Config::load("tiny", &["diffusion.sampler=euler".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("euler") && e.contains("`ddim`") && e.contains("`dpmpp2m-sde`"),
            "{e}"
        );
        let e = Config::from_json_str(
            r#"{"model": {}, "diffusion": {"beta_schedule": "cosine"}}"#,
            "test",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("cosine") && e.contains("`scaled_linear`"), "{e}");
        let e = Config::load("tiny", &["diffusion.prediction_type=epsilon".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("diffusion.prediction_type") && e.contains("v_prediction"),
            "{e}"
        );
    }

    #[test]
    fn cross_section_consistency_is_checked() {
        let e = Config::load("tiny", &["text.max_length=100".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("text.max_length") && e.contains("model.max_text_seq_length"),
            "{e}"
        );
    }
}
