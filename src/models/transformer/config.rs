//! `transformer/config.json` of a diffusers `CogVideoXTransformer3DModel`, plus the VideoVLA
//! action fields. The same struct reads the real diffusers file (its keys are all listed, so an
//! unknown key is an error rather than silently ignored) and our presets in `configs/`.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// How 3D RoPE positions are laid out over the latent grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RopeGrid {
    /// diffusers pipelines: positions are a crop of the base (sample_height x sample_width) grid
    /// (`get_resize_crop_region_for_grid`), fractional for other sizes.
    #[default]
    Diffusers,
    /// Released VideoVLA (SAT): plain integer positions 0..T, 0..H, 0..W.
    Integer,
}

/// Paper ablation: whether text/video queries may attend to action keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AttentionMode {
    /// Released model: every token attends to every token.
    #[default]
    Bidirectional,
    /// Text and video queries cannot see action keys.
    Causal,
}

/// Paper ablation: which streams are denoised and supervised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Released model: video and action losses.
    #[default]
    Joint,
    /// Future video tokens are present but their loss is dropped.
    NoVideoLoss,
    /// Future video tokens are dropped entirely (only the observation frame remains).
    ActionOnly,
}

fn default_heads() -> usize {
    30
}
fn default_head_dim() -> usize {
    64
}
fn default_channels() -> usize {
    16
}
fn default_true() -> bool {
    true
}
fn default_time_embed_dim() -> usize {
    512
}
fn default_text_embed_dim() -> usize {
    4096
}
fn default_num_layers() -> usize {
    30
}
fn default_sample_width() -> usize {
    90
}
fn default_sample_height() -> usize {
    60
}
fn default_sample_frames() -> usize {
    49
}
fn default_patch_size() -> usize {
    2
}
fn default_temporal_compression_ratio() -> usize {
    4
}
fn default_max_text_seq_length() -> usize {
    226
}
fn default_activation_fn() -> String {
    "gelu-approximate".into()
}
fn default_timestep_activation_fn() -> String {
    "silu".into()
}
fn default_norm_eps() -> f64 {
    1e-5
}
fn default_spatial_interpolation_scale() -> f64 {
    1.875
}
fn default_one() -> f64 {
    1.0
}
fn default_action_dim() -> usize {
    7
}
fn default_num_robot_ids() -> usize {
    100
}

/// Largest number of action tokens we accept (the paper uses 6).
pub const MAX_ACTION_TOKENS: usize = 256;

/// diffusers `CogVideoXTransformer3DModel.__init__` arguments (defaults as upstream) plus the
/// VideoVLA action modality (absent from diffusers files: `num_action_tokens` 0 = plain CogVideoX).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    #[serde(
        rename = "_class_name",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub class_name: Option<String>,
    #[serde(
        rename = "_diffusers_version",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub diffusers_version: Option<String>,
    #[serde(
        rename = "_name_or_path",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub name_or_path: Option<String>,

    #[serde(default = "default_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "default_head_dim")]
    pub attention_head_dim: usize,
    /// 16 for text-to-video, 32 for image-to-video ([noisy latent | image latent]).
    #[serde(default = "default_channels")]
    pub in_channels: usize,
    #[serde(default = "default_channels")]
    pub out_channels: usize,
    #[serde(default = "default_true")]
    pub flip_sin_to_cos: bool,
    #[serde(default)]
    pub freq_shift: i64,
    #[serde(default = "default_time_embed_dim")]
    pub time_embed_dim: usize,
    #[serde(default)]
    pub ofs_embed_dim: Option<usize>,
    #[serde(default = "default_text_embed_dim")]
    pub text_embed_dim: usize,
    #[serde(default = "default_num_layers")]
    pub num_layers: usize,
    #[serde(default)]
    pub dropout: f64,
    #[serde(default = "default_true")]
    pub attention_bias: bool,
    /// Latent width (pixels / 8).
    #[serde(default = "default_sample_width")]
    pub sample_width: usize,
    /// Latent height (pixels / 8).
    #[serde(default = "default_sample_height")]
    pub sample_height: usize,
    /// Pixel frames (4k+1); latent frames = (sample_frames - 1) / temporal_compression_ratio + 1.
    #[serde(default = "default_sample_frames")]
    pub sample_frames: usize,
    #[serde(default = "default_patch_size")]
    pub patch_size: usize,
    #[serde(default)]
    pub patch_size_t: Option<usize>,
    #[serde(default = "default_temporal_compression_ratio")]
    pub temporal_compression_ratio: usize,
    #[serde(default = "default_max_text_seq_length")]
    pub max_text_seq_length: usize,
    #[serde(default = "default_activation_fn")]
    pub activation_fn: String,
    #[serde(default = "default_timestep_activation_fn")]
    pub timestep_activation_fn: String,
    #[serde(default = "default_true")]
    pub norm_elementwise_affine: bool,
    #[serde(default = "default_norm_eps")]
    pub norm_eps: f64,
    #[serde(default = "default_spatial_interpolation_scale")]
    pub spatial_interpolation_scale: f64,
    #[serde(default = "default_one")]
    pub temporal_interpolation_scale: f64,
    #[serde(default)]
    pub use_rotary_positional_embeddings: bool,
    #[serde(default)]
    pub use_learned_positional_embeddings: bool,
    #[serde(default = "default_true")]
    pub patch_bias: bool,

    // ---- VideoVLA action modality (not in diffusers files) ----
    /// Action tokens appended after the video tokens (paper: 6); 0 = plain CogVideoX.
    #[serde(default)]
    pub num_action_tokens: usize,
    /// Dimension of one action (paper: 7 = xyz, rpy, gripper).
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    /// Rows of `action_robotid_embedding`.
    #[serde(default = "default_num_robot_ids")]
    pub num_robot_ids: usize,
    #[serde(default)]
    pub rope_grid: RopeGrid,
    #[serde(default)]
    pub attention: AttentionMode,
    #[serde(default)]
    pub objective: Objective,
    /// eps of the output-head LayerNorms (`norm_out.norm`, `action_norm_out.norm`). None = `norm_eps`
    /// (diffusers); the released SAT `FinalLayerMixin_withact` uses 1e-6.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_norm_eps: Option<f64>,
    /// LoRA adapters on the attention / FFN linears (`lora_A`/`lora_B` per adapted module, PEFT
    /// naming). None = the plain model (keys and numerics unchanged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lora: Option<LoraConfig>,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("every field has a default")
    }
}

impl TransformerConfig {
    /// Hidden size D = heads x head_dim (3072 for 5B).
    pub fn inner_dim(&self) -> usize {
        self.num_attention_heads * self.attention_head_dim
    }

    /// Latent frames for `sample_frames` pixel frames (13 for 49).
    pub fn latent_frames(&self) -> usize {
        (self.sample_frames - 1) / self.temporal_compression_ratio + 1
    }

    /// Video tokens for the configured latent grid.
    pub fn num_video_tokens(&self) -> usize {
        self.latent_frames()
            * (self.sample_height / self.patch_size)
            * (self.sample_width / self.patch_size)
    }

    /// eps of the output-head LayerNorms.
    pub fn final_norm_eps(&self) -> f64 {
        self.final_norm_eps.unwrap_or(self.norm_eps)
    }

    /// Whether the action modality is present.
    pub fn has_actions(&self) -> bool {
        self.num_action_tokens > 0
    }

    /// Checks every field; errors name the field, the bad value and what is allowed.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let f = |name: &str| format!("{prefix}{name}");
        let range = |name: &str, v: usize, lo: usize, hi: usize| -> Result<()> {
            if v < lo || v > hi {
                return Err(Error::field(
                    f(name),
                    v,
                    format!("allowed range {lo}..={hi}"),
                ));
            }
            Ok(())
        };
        range("num_attention_heads", self.num_attention_heads, 1, 1024)?;
        range("attention_head_dim", self.attention_head_dim, 2, 1024)?;
        range("num_layers", self.num_layers, 1, 1024)?;
        range("out_channels", self.out_channels, 1, 4096)?;
        range("time_embed_dim", self.time_embed_dim, 1, 1 << 16)?;
        range("text_embed_dim", self.text_embed_dim, 1, 1 << 16)?;
        range("patch_size", self.patch_size, 1, 64)?;
        range(
            "temporal_compression_ratio",
            self.temporal_compression_ratio,
            1,
            64,
        )?;
        range("max_text_seq_length", self.max_text_seq_length, 1, 1 << 16)?;
        if self.in_channels != self.out_channels && self.in_channels != 2 * self.out_channels {
            return Err(Error::field(
                f("in_channels"),
                self.in_channels,
                format!(
                    "must equal out_channels ({0}, text-to-video) or 2 x out_channels ({1}, image-to-video)",
                    self.out_channels,
                    2 * self.out_channels
                ),
            ));
        }
        for (name, v) in [
            ("sample_height", self.sample_height),
            ("sample_width", self.sample_width),
        ] {
            if v == 0 || !v.is_multiple_of(self.patch_size) {
                return Err(Error::field(
                    f(name),
                    v,
                    format!("a positive multiple of patch_size ({})", self.patch_size),
                ));
            }
        }
        if self.sample_frames == 0
            || !(self.sample_frames - 1).is_multiple_of(self.temporal_compression_ratio)
        {
            let k = self.temporal_compression_ratio;
            let lo = (self.sample_frames.saturating_sub(1) / k) * k + 1;
            return Err(Error::field(
                f("sample_frames"),
                self.sample_frames,
                format!("{k}k+1 pixel frames (nearest valid: {lo} or {})", lo + k),
            ));
        }
        if let Some(pt) = self.patch_size_t {
            return Err(Error::field(
                f("patch_size_t"),
                pt,
                "null (temporal patching of CogVideoX 1.5 is not supported)",
            ));
        }
        if let Some(o) = self.ofs_embed_dim {
            return Err(Error::field(
                f("ofs_embed_dim"),
                o,
                "null (the ofs embedding of CogVideoX 1.5 is not supported)",
            ));
        }
        if self.activation_fn != "gelu-approximate" {
            return Err(Error::field(
                f("activation_fn"),
                &self.activation_fn,
                "\"gelu-approximate\"",
            ));
        }
        if self.timestep_activation_fn != "silu" {
            return Err(Error::field(
                f("timestep_activation_fn"),
                &self.timestep_activation_fn,
                "\"silu\"",
            ));
        }
        if !(self.norm_eps > 0.0 && self.norm_eps < 1.0) {
            return Err(Error::field(
                f("norm_eps"),
                self.norm_eps,
                "a value in (0, 1)",
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(Error::field(
                f("dropout"),
                self.dropout,
                "a value in [0, 1)",
            ));
        }
        if self.use_rotary_positional_embeddings && !self.attention_head_dim.is_multiple_of(8) {
            return Err(Error::field(
                f("attention_head_dim"),
                self.attention_head_dim,
                "a multiple of 8 with 3D RoPE (split t/h/w = 2/8, 3/8, 3/8 of the head dim)",
            ));
        }
        range(
            "num_action_tokens",
            self.num_action_tokens,
            0,
            MAX_ACTION_TOKENS,
        )?;
        if self.has_actions() {
            range("action_dim", self.action_dim, 1, 1024)?;
            range("num_robot_ids", self.num_robot_ids, 1, 1 << 20)?;
        } else if self.objective != Objective::Joint {
            return Err(Error::field(
                f("objective"),
                format!("{:?}", self.objective),
                "\"joint\" when num_action_tokens is 0 (ablations need action tokens)",
            ));
        }
        if let Some(l) = &self.lora {
            l.validate(&f("lora."))?;
        }
        Ok(())
    }
}

// ---- LoRA adapters (`model.lora`; the layers are in lora.rs) ----

/// Target names a [`LoraConfig`] accepts: the attention projections and the FFN (`ff` = both
/// `ff.net.0.proj` and `ff.net.2`).
pub const LORA_TARGETS: &[&str] = &["to_q", "to_k", "to_v", "to_out", "ff"];
/// Default targets: diffusers' CogVideoX LoRA script (`target_modules=["to_k", "to_q", "to_v",
/// "to_out.0"]`).
pub const DEFAULT_LORA_TARGETS: &[&str] = &["to_q", "to_k", "to_v", "to_out"];

fn default_targets() -> Vec<String> {
    DEFAULT_LORA_TARGETS.iter().map(|s| s.to_string()).collect()
}

/// `model.lora`: rank, alpha and target modules of the adapters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    /// r: inner dimension of the adapters.
    pub rank: usize,
    /// Scale numerator: the update is (alpha / r)·B·A (PEFT `lora_alpha`).
    pub alpha: f64,
    /// Subset of [`LORA_TARGETS`].
    #[serde(default = "default_targets")]
    pub targets: Vec<String>,
    /// PEFT `lora_dropout`. Only 0 is accepted: dropout on the adapter input is not implemented
    /// (diffusers' CogVideoX LoRA recipe uses none).
    #[serde(default)]
    pub dropout: f64,
}

impl LoraConfig {
    /// alpha / r (PEFT `scaling`, `use_rslora` off).
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }

    /// Whether target `t` (one of [`LORA_TARGETS`]) is adapted.
    pub fn targets(&self, t: &str) -> bool {
        self.targets.iter().any(|x| x == t)
    }

    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.rank == 0 || self.rank > 65536 {
            return Err(Error::field(
                format!("{prefix}rank"),
                self.rank,
                "allowed range 1..=65536",
            ));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(Error::field(
                format!("{prefix}alpha"),
                self.alpha,
                "a positive number",
            ));
        }
        if self.targets.is_empty() {
            return Err(Error::field(
                format!("{prefix}targets"),
                "[]",
                format!("a non-empty subset of {LORA_TARGETS:?}"),
            ));
        }
        for t in &self.targets {
            if !LORA_TARGETS.contains(&t.as_str()) {
                return Err(Error::field(
                    format!("{prefix}targets"),
                    t,
                    format!("one of {LORA_TARGETS:?}"),
                ));
            }
        }
        if self.dropout != 0.0 {
            return Err(Error::field(
                format!("{prefix}dropout"),
                self.dropout,
                "0 (LoRA dropout is not implemented)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diffusers_defaults_match_upstream() {
        let c = TransformerConfig::default();
        assert_eq!(
            (c.num_attention_heads, c.num_layers, c.in_channels),
            (30, 30, 16)
        );
        assert_eq!(
            (c.sample_height, c.sample_width, c.sample_frames),
            (60, 90, 49)
        );
        assert_eq!(c.latent_frames(), 13);
        assert!(!c.has_actions());
        c.validate("").unwrap();
    }

    #[test]
    fn reads_real_5b_config_and_rejects_unknown_keys() {
        let real = r#"{"_class_name": "CogVideoXTransformer3DModel", "_diffusers_version": "0.31.0",
            "activation_fn": "gelu-approximate", "attention_bias": true, "attention_head_dim": 64,
            "dropout": 0.0, "flip_sin_to_cos": true, "freq_shift": 0, "in_channels": 16,
            "max_text_seq_length": 226, "norm_elementwise_affine": true, "norm_eps": 1e-05,
            "num_attention_heads": 48, "num_layers": 42, "out_channels": 16, "patch_size": 2,
            "sample_frames": 49, "sample_height": 60, "sample_width": 90,
            "spatial_interpolation_scale": 1.875, "temporal_compression_ratio": 4,
            "temporal_interpolation_scale": 1.0, "text_embed_dim": 4096, "time_embed_dim": 512,
            "timestep_activation_fn": "silu", "use_rotary_positional_embeddings": true}"#;
        let c: TransformerConfig = serde_json::from_str(real).unwrap();
        assert_eq!(c.inner_dim(), 3072);
        assert_eq!(c.num_video_tokens(), 13 * 30 * 45);
        c.validate("").unwrap();
        let err = serde_json::from_str::<TransformerConfig>(r#"{"num_layerz": 4}"#).unwrap_err();
        assert!(err.to_string().contains("num_layerz"), "{err}");
    }

    #[test]
    fn validation_names_field_value_and_range() {
        let c = TransformerConfig {
            sample_frames: 50,
            ..Default::default()
        };
        let e = c.validate("model.").unwrap_err().to_string();
        assert!(
            e.contains("model.sample_frames") && e.contains("50") && e.contains("49 or 53"),
            "{e}"
        );
        let c = TransformerConfig {
            in_channels: 20,
            ..Default::default()
        };
        let e = c.validate("model.").unwrap_err().to_string();
        assert!(
            e.contains("model.in_channels") && e.contains("20") && e.contains("32"),
            "{e}"
        );
        let c = TransformerConfig {
            num_layers: 0,
            ..Default::default()
        };
        let e = c.validate("").unwrap_err().to_string();
        assert!(e.contains("num_layers") && e.contains("1..=1024"), "{e}");
    }

    fn lora_cfg() -> LoraConfig {
        LoraConfig {
            rank: 3,
            alpha: 6.0,
            targets: vec!["to_q".into(), "ff".into()],
            dropout: 0.0,
        }
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = lora_cfg();
        c.targets.push("to_x".into());
        let e = c.validate("model.lora.").unwrap_err().to_string();
        assert!(
            e.contains("model.lora.targets") && e.contains("to_x"),
            "{e}"
        );
        let mut c = lora_cfg();
        c.dropout = 0.1;
        assert!(c.validate("").unwrap_err().to_string().contains("dropout"));
        let mut c = lora_cfg();
        c.rank = 0;
        assert!(c.validate("").unwrap_err().to_string().contains("rank"));
        let c: LoraConfig = serde_json::from_str(r#"{"rank": 4, "alpha": 4}"#).unwrap();
        assert_eq!(c.targets, default_targets());
        assert!(serde_json::from_str::<LoraConfig>(r#"{"rank": 4, "alpha": 4, "r": 1}"#).is_err());
    }
}
