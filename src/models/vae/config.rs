//! `vae/config.json` of diffusers `AutoencoderKLCogVideoX` (every key `save_pretrained` writes).

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The only block types `AutoencoderKLCogVideoX` accepts (upstream raises on anything else).
pub const DOWN_BLOCK_TYPE: &str = "CogVideoXDownBlock3D";
pub const UP_BLOCK_TYPE: &str = "CogVideoXUpBlock3D";

fn default_in_channels() -> usize {
    3
}
fn default_down_block_types() -> Vec<String> {
    vec![DOWN_BLOCK_TYPE.to_string(); 4]
}
fn default_up_block_types() -> Vec<String> {
    vec![UP_BLOCK_TYPE.to_string(); 4]
}
fn default_block_out_channels() -> Vec<usize> {
    vec![128, 256, 256, 512]
}
fn default_latent_channels() -> usize {
    16
}
fn default_layers_per_block() -> usize {
    3
}
fn default_act_fn() -> String {
    "silu".into()
}
fn default_norm_eps() -> f64 {
    1e-6
}
fn default_norm_num_groups() -> usize {
    32
}
fn default_temporal_compression_ratio() -> f64 {
    4.0
}
fn default_sample_height() -> usize {
    480
}
fn default_sample_width() -> usize {
    720
}
fn default_scaling_factor() -> f64 {
    1.152_584_26
}
fn default_true() -> bool {
    true
}

/// Mirrors the `__init__` signature of `AutoencoderKLCogVideoX` (diffusers 0.42.1), defaults
/// included; unknown keys are an error so a different model class is not silently misread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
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
    #[serde(default = "default_in_channels")]
    pub in_channels: usize,
    #[serde(default = "default_in_channels")]
    pub out_channels: usize,
    #[serde(default = "default_down_block_types")]
    pub down_block_types: Vec<String>,
    #[serde(default = "default_up_block_types")]
    pub up_block_types: Vec<String>,
    #[serde(default = "default_block_out_channels")]
    pub block_out_channels: Vec<usize>,
    #[serde(default = "default_latent_channels")]
    pub latent_channels: usize,
    #[serde(default = "default_layers_per_block")]
    pub layers_per_block: usize,
    #[serde(default = "default_act_fn")]
    pub act_fn: String,
    #[serde(default = "default_norm_eps")]
    pub norm_eps: f64,
    #[serde(default = "default_norm_num_groups")]
    pub norm_num_groups: usize,
    /// A float upstream (`int(np.log2(ratio))` temporal compression levels).
    #[serde(default = "default_temporal_compression_ratio")]
    pub temporal_compression_ratio: f64,
    /// Only used for the tiling defaults (tile = half of it).
    #[serde(default = "default_sample_height")]
    pub sample_height: usize,
    #[serde(default = "default_sample_width")]
    pub sample_width: usize,
    /// Applied by callers (`z_model = z_vae * scaling_factor`), never inside the VAE.
    #[serde(default = "default_scaling_factor")]
    pub scaling_factor: f64,
    #[serde(default)]
    pub shift_factor: Option<f64>,
    #[serde(default)]
    pub latents_mean: Option<Vec<f64>>,
    #[serde(default)]
    pub latents_std: Option<Vec<f64>>,
    /// Pipeline hint (run the VAE in f32); not used by the VAE itself.
    #[serde(default = "default_true")]
    pub force_upcast: bool,
    #[serde(default)]
    pub use_quant_conv: bool,
    #[serde(default)]
    pub use_post_quant_conv: bool,
    /// CogVideoX 1.5 only; a pipeline concern, not used by the VAE.
    #[serde(default)]
    pub invert_scale_latents: bool,
}

impl Default for VaeConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

impl VaeConfig {
    /// Reads `dir/config.json` (or a JSON file) and validates it.
    pub fn from_path(path: &Path) -> Result<Self> {
        let file = if path.is_dir() {
            path.join("config.json")
        } else {
            path.to_path_buf()
        };
        let text = crate::error::read_to_string(&file)?;
        let cfg: Self = serde_json::from_str(&text).map_err(|e| Error::Config {
            origin: file.display().to_string(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Number of temporal ×2 compression stages (`int(np.log2(temporal_compression_ratio))`).
    pub fn temporal_compress_level(&self) -> usize {
        self.temporal_compression_ratio.log2().floor().max(0.0) as usize
    }

    /// Pixel frames per latent frame after the first (4 for CogVideoX).
    pub fn temporal_factor(&self) -> usize {
        1 << self
            .temporal_compress_level()
            .min(self.block_out_channels.len().saturating_sub(1))
    }

    /// Pixels per latent pixel (2^(blocks-1) = 8 for CogVideoX).
    pub fn spatial_factor(&self) -> usize {
        1 << self.block_out_channels.len().saturating_sub(1)
    }

    /// Checks what the port supports; each error names the field, value and what is allowed.
    pub fn validate(&self) -> Result<()> {
        if let Some(c) = &self.class_name {
            if c != "AutoencoderKLCogVideoX" {
                return Err(Error::field("_class_name", c, "AutoencoderKLCogVideoX"));
            }
        }
        let n = self.block_out_channels.len();
        if n == 0 {
            return Err(Error::field(
                "block_out_channels",
                "[]",
                "at least one block",
            ));
        }
        if self.down_block_types.len() != n || self.up_block_types.len() != n {
            return Err(Error::field(
                "down_block_types/up_block_types",
                format!(
                    "{}/{} entries",
                    self.down_block_types.len(),
                    self.up_block_types.len()
                ),
                format!("one per block_out_channels entry ({n})"),
            ));
        }
        if let Some(t) = self.down_block_types.iter().find(|t| *t != DOWN_BLOCK_TYPE) {
            return Err(Error::field("down_block_types", t, DOWN_BLOCK_TYPE));
        }
        if let Some(t) = self.up_block_types.iter().find(|t| *t != UP_BLOCK_TYPE) {
            return Err(Error::field("up_block_types", t, UP_BLOCK_TYPE));
        }
        if !matches!(self.act_fn.as_str(), "silu" | "swish") {
            return Err(Error::field("act_fn", &self.act_fn, "silu (or swish)"));
        }
        let g = self.norm_num_groups;
        if g == 0 {
            return Err(Error::field("norm_num_groups", g, "> 0"));
        }
        for &c in self.block_out_channels.iter() {
            if c == 0 || c % g != 0 {
                return Err(Error::field(
                    "block_out_channels",
                    format!("{:?}", self.block_out_channels),
                    format!("positive multiples of norm_num_groups ({g})"),
                ));
            }
        }
        if self.layers_per_block == 0 {
            return Err(Error::field("layers_per_block", 0, ">= 1"));
        }
        if self.temporal_compression_ratio.is_nan() || self.temporal_compression_ratio < 1.0 {
            return Err(Error::field(
                "temporal_compression_ratio",
                self.temporal_compression_ratio,
                ">= 1",
            ));
        }
        if self.in_channels == 0 || self.out_channels == 0 || self.latent_channels == 0 {
            return Err(Error::field(
                "in_channels/out_channels/latent_channels",
                format!(
                    "{}/{}/{}",
                    self.in_channels, self.out_channels, self.latent_channels
                ),
                "all > 0",
            ));
        }
        // Upstream sizes quant_conv/post_quant_conv by `out_channels`, so they only run when it
        // equals `latent_channels`; anything else would fail inside upstream's forward.
        if (self.use_quant_conv || self.use_post_quant_conv)
            && self.out_channels != self.latent_channels
        {
            return Err(Error::field(
                "use_quant_conv/use_post_quant_conv",
                true,
                format!(
                    "only usable when out_channels ({}) == latent_channels ({}): upstream builds \
                     these convs with out_channels",
                    self.out_channels, self.latent_channels
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_5b_layout() {
        let c = VaeConfig::default();
        assert_eq!(c.block_out_channels, vec![128, 256, 256, 512]);
        assert_eq!(c.temporal_factor(), 4);
        assert_eq!(c.spatial_factor(), 8);
        c.validate().unwrap();
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let e = serde_json::from_str::<VaeConfig>(r#"{"mid_block_attention": true}"#);
        assert!(e.is_err());
        let c: VaeConfig = serde_json::from_str(r#"{"act_fn": "gelu"}"#).unwrap();
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("act_fn") && err.contains("gelu"), "{err}");
        let c: VaeConfig = serde_json::from_str(r#"{"norm_num_groups": 7}"#).unwrap();
        assert!(c.validate().is_err());
    }

    #[test]
    fn reads_the_tiny_fixture_config() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models/vae-tiny");
        let c = VaeConfig::from_path(&p).unwrap();
        assert_eq!(c.block_out_channels, vec![8, 16, 16, 32]);
        assert_eq!(c.latent_channels, 4);
        assert_eq!(c.scaling_factor, 0.7);
    }
}
