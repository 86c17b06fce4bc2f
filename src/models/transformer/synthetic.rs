//! Synthetic checkpoints with real shapes, written lazily: a safetensors header followed by a
//! sparse (all-zero) data region, so a 5B-parameter file costs no disk and no write time. Used
//! to test loading at the real size and `inspect` on the released layout.

use super::config::TransformerConfig;
use super::keymap::SAT_PREFIX;
pub use crate::models::synthetic::write_sparse_safetensors;
use std::collections::BTreeMap;

/// Tensor names and shapes of the released SAT state dict for `cfg` (prefixed with
/// [`SAT_PREFIX`]), including the RoPE buffers and SAT's unused position table, as
/// `SATVideoDiffusionEngine_withact.state_dict()` holds them.
pub fn sat_shapes(cfg: &TransformerConfig) -> BTreeMap<String, Vec<usize>> {
    let d = cfg.inner_dim();
    let te = cfg.time_embed_dim;
    let p = cfg.patch_size;
    let hd = cfg.attention_head_dim;
    let mut m = BTreeMap::new();
    let mut put = |k: &str, s: Vec<usize>| {
        m.insert(format!("{SAT_PREFIX}{k}"), s);
    };
    let lin = |put: &mut dyn FnMut(&str, Vec<usize>), k: &str, i: usize, o: usize| {
        put(&format!("{k}.weight"), vec![o, i]);
        put(&format!("{k}.bias"), vec![o]);
    };
    lin(&mut put, "time_embed.0", d, te);
    lin(&mut put, "time_embed.2", te, te);
    let n = cfg.num_video_tokens();
    put("mixins.pos_embed.freqs_sin", vec![n, hd]);
    put("mixins.pos_embed.freqs_cos", vec![n, hd]);
    if cfg.use_learned_positional_embeddings {
        put(
            "mixins.pos_embed.pos_embedding",
            vec![1, cfg.max_text_seq_length + n, d],
        );
    }
    put(
        "mixins.patch_embed.proj.weight",
        vec![d, cfg.in_channels, p, p],
    );
    put("mixins.patch_embed.proj.bias", vec![d]);
    lin(
        &mut put,
        "mixins.patch_embed.text_proj",
        cfg.text_embed_dim,
        d,
    );
    for i in 0..cfg.num_layers {
        lin(
            &mut put,
            &format!("mixins.adaln_layer.adaLN_modulations.{i}.1"),
            te,
            12 * d,
        );
        for l in ["query_layernorm_list", "key_layernorm_list"] {
            put(&format!("mixins.adaln_layer.{l}.{i}.weight"), vec![hd]);
            put(&format!("mixins.adaln_layer.{l}.{i}.bias"), vec![hd]);
        }
        let b = format!("transformer.layers.{i}");
        for nrm in ["input_layernorm", "post_attention_layernorm"] {
            put(&format!("{b}.{nrm}.weight"), vec![d]);
            put(&format!("{b}.{nrm}.bias"), vec![d]);
        }
        lin(
            &mut put,
            &format!("{b}.attention.query_key_value"),
            d,
            3 * d,
        );
        lin(&mut put, &format!("{b}.attention.dense"), d, d);
        lin(&mut put, &format!("{b}.mlp.dense_h_to_4h"), d, 4 * d);
        lin(&mut put, &format!("{b}.mlp.dense_4h_to_h"), 4 * d, d);
    }
    put("mixins.final_layer.norm_final.weight", vec![d]);
    put("mixins.final_layer.norm_final.bias", vec![d]);
    lin(
        &mut put,
        "mixins.final_layer.linear",
        d,
        p * p * cfg.out_channels,
    );
    lin(&mut put, "mixins.final_layer.adaLN_modulation.1", te, 2 * d);
    put("transformer.position_embeddings.weight", vec![64, d]);
    put("transformer.final_layernorm.weight", vec![d]);
    put("transformer.final_layernorm.bias", vec![d]);
    if cfg.has_actions() {
        put(
            "mixins.pos_embed.action_pos_embedding",
            vec![1, cfg.num_action_tokens, d],
        );
        put(
            "mixins.pos_embed.action_robotid_embedding.weight",
            vec![cfg.num_robot_ids, d],
        );
        lin(
            &mut put,
            "mixins.patch_embed.action_proj",
            cfg.action_dim,
            d,
        );
        put("mixins.final_layer.action_norm_final.weight", vec![d]);
        put("mixins.final_layer.action_norm_final.bias", vec![d]);
        lin(
            &mut put,
            "mixins.final_layer.action_linear",
            d,
            cfg.action_dim,
        );
        lin(
            &mut put,
            "mixins.final_layer.action_adaLN_modulation.1",
            te,
            2 * d,
        );
    }
    m
}

#[cfg(test)]
mod tests {
    use super::super::keymap::{map_sat_key, SatKey};
    use super::super::load::expected_shapes;
    use super::*;

    /// The SAT layout, pushed through the key map, gives exactly the shapes the model reads.
    #[test]
    fn sat_layout_maps_onto_expected_shapes() {
        let cfg = crate::config::Config::load("tiny", &[]).unwrap().model;
        let want = expected_shapes(&cfg);
        let mut got = BTreeMap::new();
        for (k, s) in sat_shapes(&cfg) {
            match map_sat_key(&k).unwrap_or_else(|| panic!("unmapped {k}")) {
                SatKey::Rename(n) => {
                    got.insert(n, s);
                }
                SatKey::SplitQkv { layer, suffix } => {
                    let mut s = s.clone();
                    s[0] /= 3;
                    for q in ["to_q", "to_k", "to_v"] {
                        got.insert(
                            format!("transformer_blocks.{layer}.attn1.{q}.{suffix}"),
                            s.clone(),
                        );
                    }
                }
                SatKey::SplitAdaLn { layer, suffix } => {
                    let mut s = s.clone();
                    s[0] /= 2;
                    for n in ["norm1", "norm2"] {
                        got.insert(
                            format!("transformer_blocks.{layer}.{n}.linear.{suffix}"),
                            s.clone(),
                        );
                    }
                }
                SatKey::Drop => {}
            }
        }
        assert_eq!(got, want);
    }
}
