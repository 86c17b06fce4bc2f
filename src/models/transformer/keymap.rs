//! The one place where checkpoint key names are translated: released VideoVLA SAT
//! (`DiffusionTransformer_withact` under `model.diffusion_model.`) -> ours (diffusers
//! `CogVideoXTransformer3DModel` names + `action_*`). Mirrors diffusers
//! `scripts/convert_cogvideox_to_diffusers.py` (substring renames, `query_key_value` split in
//! thirds, 12-way adaLN chunks regrouped into `norm1`/`norm2`), extended to the action keys.

use crate::{Error, Result};
use candle_core::Tensor;
use std::collections::HashMap;

/// Prefix of the DiT inside a SAT engine state dict (`model` -> `OpenAIWrapper.diffusion_model`).
pub const SAT_PREFIX: &str = "model.diffusion_model.";

/// What to do with one SAT key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SatKey {
    /// Same tensor under our name.
    Rename(String),
    /// `query_key_value.{weight,bias}` of layer i: rows [q | k | v] -> `to_q/to_k/to_v`.
    SplitQkv { layer: usize, suffix: String },
    /// `adaLN_modulations.{i}.1.{weight,bias}`: 12 chunks -> norm1 (0-2, 6-8), norm2 (3-5, 9-11).
    SplitAdaLn { layer: usize, suffix: String },
    /// Stored but not a parameter we use: RoPE buffers (recomputed in f32) and SAT's unused
    /// `transformer.position_embeddings`.
    Drop,
}

/// SAT mixin names with a one-to-one counterpart (after the prefix).
const SAT_RENAMES: &[(&str, &str)] = &[
    ("time_embed.0.", "time_embedding.linear_1."),
    ("time_embed.2.", "time_embedding.linear_2."),
    (
        "mixins.pos_embed.pos_embedding",
        "patch_embed.pos_embedding",
    ),
    (
        "mixins.pos_embed.action_pos_embedding",
        "action_pos_embedding",
    ),
    (
        "mixins.pos_embed.action_robotid_embedding.",
        "action_robotid_embedding.",
    ),
    ("mixins.patch_embed.proj.", "patch_embed.proj."),
    ("mixins.patch_embed.text_proj.", "patch_embed.text_proj."),
    ("mixins.patch_embed.action_proj.", "action_proj."),
    ("mixins.final_layer.norm_final.", "norm_out.norm."),
    ("mixins.final_layer.linear.", "proj_out."),
    ("mixins.final_layer.adaLN_modulation.1.", "norm_out.linear."),
    (
        "mixins.final_layer.action_norm_final.",
        "action_norm_out.norm.",
    ),
    ("mixins.final_layer.action_linear.", "action_proj_out."),
    (
        "mixins.final_layer.action_adaLN_modulation.1.",
        "action_norm_out.linear.",
    ),
    ("transformer.final_layernorm.", "norm_final."),
];

/// Per-layer SAT names (after `transformer.layers.{i}.`) -> ours (after `transformer_blocks.{i}.`).
const SAT_LAYER_RENAMES: &[(&str, &str)] = &[
    ("input_layernorm.", "norm1.norm."),
    ("post_attention_layernorm.", "norm2.norm."),
    ("attention.dense.", "attn1.to_out.0."),
    ("mlp.dense_h_to_4h.", "ff.net.0.proj."),
    ("mlp.dense_4h_to_h.", "ff.net.2."),
];

fn split_index(rest: &str) -> Option<(usize, &str)> {
    let (i, tail) = rest.split_once('.')?;
    Some((i.parse().ok()?, tail))
}

/// Maps one SAT key (with or without [`SAT_PREFIX`]); None = not a known DiT key.
pub fn map_sat_key(name: &str) -> Option<SatKey> {
    let k = name.strip_prefix(SAT_PREFIX).unwrap_or(name);
    if k.ends_with("freqs_cos")
        || k.ends_with("freqs_sin")
        || k == "transformer.position_embeddings.weight"
    {
        return Some(SatKey::Drop);
    }
    for (from, to) in SAT_RENAMES {
        if let Some(tail) = k.strip_prefix(from) {
            if from.ends_with('.') || tail.is_empty() {
                return Some(SatKey::Rename(format!("{to}{tail}")));
            }
        }
    }
    if let Some(rest) = k.strip_prefix("transformer.layers.") {
        let (i, tail) = split_index(rest)?;
        if let Some(suffix) = tail.strip_prefix("attention.query_key_value.") {
            return Some(SatKey::SplitQkv {
                layer: i,
                suffix: suffix.to_string(),
            });
        }
        for (from, to) in SAT_LAYER_RENAMES {
            if let Some(t) = tail.strip_prefix(from) {
                return Some(SatKey::Rename(format!("transformer_blocks.{i}.{to}{t}")));
            }
        }
        return None;
    }
    if let Some(rest) = k.strip_prefix("mixins.adaln_layer.") {
        let (list, rest) = rest.split_once('.')?;
        let (i, tail) = split_index(rest)?;
        return match list {
            "adaLN_modulations" => Some(SatKey::SplitAdaLn {
                layer: i,
                suffix: tail.strip_prefix("1.")?.to_string(),
            }),
            "query_layernorm_list" => Some(SatKey::Rename(format!(
                "transformer_blocks.{i}.attn1.norm_q.{tail}"
            ))),
            "key_layernorm_list" => Some(SatKey::Rename(format!(
                "transformer_blocks.{i}.attn1.norm_k.{tail}"
            ))),
            _ => None,
        };
    }
    None
}

/// Result of [`sat_to_videovla`].
#[derive(Debug, Default)]
pub struct MappedSat {
    /// Our names -> tensors.
    pub tensors: HashMap<String, Tensor>,
    /// SAT keys under the DiT prefix (or unprefixed) that match no rule.
    pub unknown: Vec<String>,
    /// Keys outside the DiT (e.g. `conditioner.*`, `first_stage_model.*`), not loaded.
    pub outside: Vec<String>,
    /// Known keys deliberately not loaded (RoPE buffers, unused SAT position table).
    pub dropped: Vec<String>,
}

fn chunks(t: &Tensor, n: usize, name: &str) -> Result<Vec<Tensor>> {
    let rows = t.dim(0)?;
    if !rows.is_multiple_of(n) {
        return Err(Error::msg(format!(
            "`{name}`: {rows} rows cannot be split into {n} equal chunks (shape {:?})",
            t.dims()
        )));
    }
    (0..n)
        .map(|i| Ok(t.narrow(0, i * rows / n, rows / n)?.contiguous()?))
        .collect()
}

/// Translates a SAT state dict to our names. A state dict counts as "prefixed" when any key
/// starts with [`SAT_PREFIX`]; then only those keys are DiT keys.
pub fn sat_to_videovla(tensors: Vec<(String, Tensor)>) -> Result<MappedSat> {
    let prefixed = tensors.iter().any(|(n, _)| n.starts_with(SAT_PREFIX));
    let mut out = MappedSat::default();
    for (name, t) in tensors {
        if prefixed && !name.starts_with(SAT_PREFIX) {
            out.outside.push(name);
            continue;
        }
        match map_sat_key(&name) {
            None => out.unknown.push(name),
            Some(SatKey::Drop) => out.dropped.push(name),
            Some(SatKey::Rename(n)) => {
                out.tensors.insert(n, t);
            }
            Some(SatKey::SplitQkv { layer, suffix }) => {
                let c = chunks(&t, 3, &name)?;
                for (proj, c) in ["to_q", "to_k", "to_v"].iter().zip(c) {
                    out.tensors.insert(
                        format!("transformer_blocks.{layer}.attn1.{proj}.{suffix}"),
                        c,
                    );
                }
            }
            Some(SatKey::SplitAdaLn { layer, suffix }) => {
                // SAT order: shift/scale/gate msa, shift/scale/gate mlp, then the text_* six.
                let c = chunks(&t, 12, &name)?;
                let n1 = Tensor::cat(&[&c[0], &c[1], &c[2], &c[6], &c[7], &c[8]], 0)?;
                let n2 = Tensor::cat(&[&c[3], &c[4], &c[5], &c[9], &c[10], &c[11]], 0)?;
                out.tensors.insert(
                    format!("transformer_blocks.{layer}.norm1.linear.{suffix}"),
                    n1,
                );
                out.tensors.insert(
                    format!("transformer_blocks.{layer}.norm2.linear.{suffix}"),
                    n2,
                );
            }
        }
    }
    out.unknown.sort();
    out.outside.sort();
    out.dropped.sort();
    Ok(out)
}

/// Whether a list of names is a SAT DiT state dict (rather than diffusers/ours).
pub fn looks_like_sat(names: &[&str]) -> bool {
    names.iter().any(|n| {
        let k = n.strip_prefix(SAT_PREFIX).unwrap_or(n);
        k.starts_with("transformer.layers.") || k.starts_with("mixins.")
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn maps_every_released_stem() {
        let r = |s: &str| map_sat_key(s).unwrap();
        let p = |s: &str| format!("{SAT_PREFIX}{s}");
        assert_eq!(
            r(&p("time_embed.0.weight")),
            SatKey::Rename("time_embedding.linear_1.weight".into())
        );
        assert_eq!(
            r(&p("mixins.pos_embed.pos_embedding")),
            SatKey::Rename("patch_embed.pos_embedding".into())
        );
        assert_eq!(
            r(&p("mixins.pos_embed.action_robotid_embedding.weight")),
            SatKey::Rename("action_robotid_embedding.weight".into())
        );
        assert_eq!(
            r(&p("mixins.final_layer.action_adaLN_modulation.1.bias")),
            SatKey::Rename("action_norm_out.linear.bias".into())
        );
        assert_eq!(
            r(&p("mixins.final_layer.adaLN_modulation.1.weight")),
            SatKey::Rename("norm_out.linear.weight".into())
        );
        assert_eq!(
            r(&p("transformer.layers.41.mlp.dense_4h_to_h.weight")),
            SatKey::Rename("transformer_blocks.41.ff.net.2.weight".into())
        );
        assert_eq!(
            r(&p("transformer.layers.3.attention.dense.bias")),
            SatKey::Rename("transformer_blocks.3.attn1.to_out.0.bias".into())
        );
        assert_eq!(
            r(&p("mixins.adaln_layer.key_layernorm_list.7.weight")),
            SatKey::Rename("transformer_blocks.7.attn1.norm_k.weight".into())
        );
        assert_eq!(
            r(&p("transformer.layers.2.attention.query_key_value.weight")),
            SatKey::SplitQkv {
                layer: 2,
                suffix: "weight".into()
            }
        );
        assert_eq!(
            r(&p("mixins.adaln_layer.adaLN_modulations.5.1.bias")),
            SatKey::SplitAdaLn {
                layer: 5,
                suffix: "bias".into()
            }
        );
        assert_eq!(r(&p("mixins.pos_embed.freqs_cos")), SatKey::Drop);
        assert_eq!(r("transformer.position_embeddings.weight"), SatKey::Drop);
        assert_eq!(map_sat_key(&p("mixins.pos_embed.pos_embeddingX")), None);
        assert_eq!(map_sat_key(&p("transformer.layers.0.attention.foo")), None);
    }

    #[test]
    fn splits_qkv_and_regroups_adaln() {
        let dev = Device::Cpu;
        let qkv = Tensor::arange(0f32, 6.0, &dev)
            .unwrap()
            .reshape((6, 1))
            .unwrap();
        let ada = Tensor::arange(0f32, 12.0, &dev).unwrap();
        let m = sat_to_videovla(vec![
            (
                format!("{SAT_PREFIX}transformer.layers.0.attention.query_key_value.weight"),
                qkv,
            ),
            (
                format!("{SAT_PREFIX}mixins.adaln_layer.adaLN_modulations.0.1.bias"),
                ada,
            ),
            (
                "first_stage_model.encoder.x".into(),
                Tensor::zeros(1, candle_core::DType::F32, &dev).unwrap(),
            ),
        ])
        .unwrap();
        let v = |n: &str| {
            m.tensors[n]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(v("transformer_blocks.0.attn1.to_k.weight"), vec![2.0, 3.0]);
        assert_eq!(
            v("transformer_blocks.0.norm1.linear.bias"),
            vec![0.0, 1.0, 2.0, 6.0, 7.0, 8.0]
        );
        assert_eq!(
            v("transformer_blocks.0.norm2.linear.bias"),
            vec![3.0, 4.0, 5.0, 9.0, 10.0, 11.0]
        );
        assert_eq!(m.outside, vec!["first_stage_model.encoder.x".to_string()]);
    }
}
