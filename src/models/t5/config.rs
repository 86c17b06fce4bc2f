//! `config.json` of a transformers T5 checkpoint (`T5Config`), encoder fields only.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

fn default_num_buckets() -> usize {
    32
}
fn default_max_distance() -> usize {
    128
}
fn default_eps() -> f64 {
    1e-6
}
fn default_ff_proj() -> String {
    // transformers `T5Config.__init__` default.
    "relu".into()
}
fn default_eos() -> u32 {
    1
}

/// Keys transformers / `PretrainedConfig` write that do not change the encoder's math (decoder
/// sizes, dropout, init scale, generation and bookkeeping fields).
const IGNORED_KEYS: &[&str] = &[
    "_name_or_path",
    "architectures",
    "bos_token_id",
    "classifier_dropout",
    "decoder_start_token_id",
    "dropout_rate",
    "dtype",
    "initializer_factor",
    "is_encoder_decoder",
    "model_type",
    "n_positions",
    "num_decoder_layers",
    "output_past",
    "scale_decoder_outputs",
    "task_specific_params",
    "tie_word_embeddings",
    "torch_dtype",
    "transformers_version",
    "use_cache",
    "gradient_checkpointing",
];

/// The encoder's hyper-parameters, as transformers `T5Config` names them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    pub d_kv: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    #[serde(default = "default_num_buckets")]
    pub relative_attention_num_buckets: usize,
    #[serde(default = "default_max_distance")]
    pub relative_attention_max_distance: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_epsilon: f64,
    /// `relu` (T5 v1.0), `gated-gelu` (v1.1), `gated-silu`, `gelu`, `silu`, ...
    #[serde(default = "default_ff_proj")]
    pub feed_forward_proj: String,
    /// Derived by transformers from `feed_forward_proj`; checked when present.
    #[serde(default)]
    pub dense_act_fn: Option<String>,
    #[serde(default)]
    pub is_gated_act: Option<bool>,
    #[serde(default)]
    pub pad_token_id: u32,
    #[serde(default = "default_eos")]
    pub eos_token_id: u32,
    #[serde(default)]
    pub is_decoder: bool,
    /// Everything else; known-irrelevant keys are accepted, others are logged.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// The FFN activation (transformers `ACT2FN[dense_act_fn]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    /// `gelu`: exact erf GELU.
    Gelu,
    /// `gelu_new` / `gelu_pytorch_tanh`: the tanh approximation (T5 v1.1).
    GeluTanh,
    Silu,
}

impl T5Config {
    /// The T5-v1.1-XXL encoder of CogVideoX (`text_encoder/config.json`).
    pub fn v1_1_xxl() -> Self {
        Self {
            vocab_size: 32128,
            d_model: 4096,
            d_kv: 64,
            d_ff: 10240,
            num_layers: 24,
            num_heads: 64,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: "gated-gelu".into(),
            dense_act_fn: None,
            is_gated_act: None,
            pad_token_id: 0,
            eos_token_id: 1,
            is_decoder: false,
            extra: BTreeMap::new(),
        }
    }

    /// Reads `config.json` from a checkpoint directory (or the file itself) and validates it.
    pub fn from_path(path: &Path) -> Result<Self> {
        let file = if path.is_dir() {
            path.join("config.json")
        } else {
            path.to_path_buf()
        };
        if !file.is_file() {
            return Err(Error::checkpoint(
                path,
                "no config.json: expected a transformers T5 encoder directory (config.json + safetensors)",
            ));
        }
        let text = crate::error::read_to_string(&file)?;
        Self::from_json(&text).map_err(|e| match e {
            Error::Msg(m) => Error::Config {
                origin: file.display().to_string(),
                message: m,
            },
            e => e,
        })
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Self = serde_json::from_str(text).map_err(|e| Error::msg(e.to_string()))?;
        cfg.validate()?;
        for k in cfg.extra.keys() {
            if !IGNORED_KEYS.contains(&k.as_str()) {
                tracing::debug!("T5 config: ignoring key `{k}` (not used by the encoder)");
            }
        }
        Ok(cfg)
    }

    /// (gated, activation), mirroring `T5Config.__init__`: `gated-gelu` means `gelu_new`.
    pub fn activation(&self) -> Result<(bool, Activation)> {
        let proj = self.feed_forward_proj.as_str();
        let (gated, name) = match proj.split_once('-') {
            Some(("gated", act)) => (true, act),
            None => (false, proj),
            Some(_) => {
                return Err(Error::field(
                    "feed_forward_proj",
                    proj,
                    "expected `{ACT}` or `gated-{ACT}`",
                ))
            }
        };
        let name = if proj == "gated-gelu" {
            "gelu_new"
        } else {
            name
        };
        let act = match name {
            "relu" => Activation::Relu,
            "gelu" => Activation::Gelu,
            "gelu_new" | "gelu_pytorch_tanh" => Activation::GeluTanh,
            "silu" | "swish" => Activation::Silu,
            other => {
                return Err(Error::field(
                    "feed_forward_proj",
                    proj,
                    format!("activation `{other}` not supported (relu, gelu, gelu_new, silu)"),
                ))
            }
        };
        Ok((gated, act))
    }

    pub fn inner_dim(&self) -> usize {
        self.num_heads * self.d_kv
    }

    fn validate(&self) -> Result<()> {
        let (gated, _) = self.activation()?;
        if let Some(g) = self.is_gated_act {
            if g != gated {
                return Err(Error::field(
                    "is_gated_act",
                    g,
                    format!(
                        "inconsistent with feed_forward_proj `{}`",
                        self.feed_forward_proj
                    ),
                ));
            }
        }
        if self.is_decoder {
            return Err(Error::field(
                "is_decoder",
                true,
                "expected an encoder config (T5EncoderModel)",
            ));
        }
        for (name, v) in [
            ("vocab_size", self.vocab_size),
            ("d_model", self.d_model),
            ("d_kv", self.d_kv),
            ("d_ff", self.d_ff),
            ("num_layers", self.num_layers),
            ("num_heads", self.num_heads),
        ] {
            if v == 0 {
                return Err(Error::field(name, v, "must be > 0"));
            }
        }
        if self.relative_attention_num_buckets < 4 {
            return Err(Error::field(
                "relative_attention_num_buckets",
                self.relative_attention_num_buckets,
                "must be >= 4 (bidirectional buckets are split in halves, then quarters)",
            ));
        }
        if self.relative_attention_max_distance * 4 <= self.relative_attention_num_buckets {
            return Err(Error::field(
                "relative_attention_max_distance",
                self.relative_attention_max_distance,
                "must exceed num_buckets / 4 (the exact-bucket range)",
            ));
        }
        if self.layer_norm_epsilon.is_nan() || self.layer_norm_epsilon <= 0.0 {
            return Err(Error::field(
                "layer_norm_epsilon",
                self.layer_norm_epsilon,
                "must be > 0",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_transformers_config_and_derives_activation() {
        let c = T5Config::from_json(
            r#"{"vocab_size": 32128, "d_model": 4096, "d_kv": 64, "d_ff": 10240, "num_layers": 24,
                "num_heads": 64, "feed_forward_proj": "gated-gelu", "dense_act_fn": "gelu_new",
                "is_gated_act": true, "architectures": ["T5EncoderModel"], "output_past": true}"#,
        )
        .unwrap();
        assert_eq!(c.activation().unwrap(), (true, Activation::GeluTanh));
        assert_eq!(c.relative_attention_max_distance, 128);
        assert_eq!(c.inner_dim(), 4096);
        let v10 = T5Config {
            feed_forward_proj: "relu".into(),
            ..T5Config::v1_1_xxl()
        };
        assert_eq!(v10.activation().unwrap(), (false, Activation::Relu));
    }

    #[test]
    fn rejects_bad_configs() {
        let base = r#""vocab_size": 8, "d_model": 4, "d_kv": 2, "d_ff": 8, "num_layers": 1, "num_heads": 2"#;
        for bad in [
            format!(r#"{{{base}, "feed_forward_proj": "gated-foo"}}"#),
            format!(r#"{{{base}, "feed_forward_proj": "gated-gelu", "is_gated_act": false}}"#),
            format!(r#"{{{base}, "is_decoder": true}}"#),
            r#"{"d_model": 4}"#.to_string(),
            format!(r#"{{{base}, "relative_attention_num_buckets": 2}}"#),
        ] {
            assert!(T5Config::from_json(&bad).is_err(), "accepted {bad}");
        }
    }
}
