//! LoRA adapters (Hu et al. 2021) on the DiT's attention and FFN linears, with PEFT's naming,
//! init and forward, so diffusers/PEFT CogVideoX LoRA files map one to one.
//!
//! PEFT `LoraLayer` on an `nn.Linear`: `y = base(x) + lora_B(lora_A(dropout(x))) · alpha / r`
//! (`peft/tuners/lora/layer.py` `Linear.forward`), `lora_A` `[r, in]` initialised
//! `kaiming_uniform_(a=√5)`, `lora_B` `[out, r]` zeros (`reset_lora_parameters`, init True), so a
//! fresh adapter leaves the model unchanged. Parameter names are the wrapped module's name plus
//! `.lora_A.weight` / `.lora_B.weight` (the adapter name dropped, as PEFT's
//! `get_peft_model_state_dict` and diffusers' `save_lora_weights` write them, e.g.
//! `transformer_blocks.0.attn1.to_q.lora_A.weight`).

use super::config::TransformerConfig;
pub use super::config::{LoraConfig, DEFAULT_LORA_TARGETS, LORA_TARGETS};
use crate::{Error, Result};
use candle_core::{Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// Name suffixes of the two adapter matrices (PEFT, adapter name removed).
pub const LORA_A_SUFFIX: &str = "lora_A.weight";
pub const LORA_B_SUFFIX: &str = "lora_B.weight";
/// Prefixes under which diffusers / PEFT LoRA files nest the transformer's keys.
pub const LORA_FILE_PREFIXES: &[&str] = &["transformer.", "base_model.model."];

/// One adapted linear of the model: its module name (our naming), in and out features.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoraModule {
    pub name: String,
    pub in_features: usize,
    pub out_features: usize,
}

impl LoraModule {
    pub fn a_name(&self) -> String {
        format!("{}.{LORA_A_SUFFIX}", self.name)
    }
    pub fn b_name(&self) -> String {
        format!("{}.{LORA_B_SUFFIX}", self.name)
    }
    /// Name of the base weight the adapter updates.
    pub fn weight_name(&self) -> String {
        format!("{}.weight", self.name)
    }
}

/// Every adapted linear for `cfg` (empty without `cfg.lora`), in block order.
pub fn lora_modules(cfg: &TransformerConfig) -> Vec<LoraModule> {
    let Some(l) = &cfg.lora else {
        return vec![];
    };
    let d = cfg.inner_dim();
    let mut out = Vec::new();
    for i in 0..cfg.num_layers {
        let b = format!("transformer_blocks.{i}");
        let mut push = |t: &str, name: String, i: usize, o: usize| {
            if l.targets(t) {
                out.push(LoraModule {
                    name,
                    in_features: i,
                    out_features: o,
                });
            }
        };
        push("to_q", format!("{b}.attn1.to_q"), d, d);
        push("to_k", format!("{b}.attn1.to_k"), d, d);
        push("to_v", format!("{b}.attn1.to_v"), d, d);
        push("to_out", format!("{b}.attn1.to_out.0"), d, d);
        push("ff", format!("{b}.ff.net.0.proj"), d, 4 * d);
        push("ff", format!("{b}.ff.net.2"), 4 * d, d);
    }
    out
}

/// Whether `name` is an adapter matrix (`*.lora_A.weight` / `*.lora_B.weight`).
pub fn is_lora_key(name: &str) -> bool {
    name.ends_with(&format!(".{LORA_A_SUFFIX}")) || name.ends_with(&format!(".{LORA_B_SUFFIX}"))
}

/// PEFT's init of `lora_A`: `kaiming_uniform_(a=√5)` on `[r, in]` = U(−1/√in, 1/√in)
/// (gain √(2/(1+5)), bound gain·√(3/fan_in)).
pub fn lora_a_init(in_features: usize) -> Init {
    let bound = 1.0 / (in_features as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// PEFT's init of `lora_B`: zeros.
pub const LORA_B_INIT: Init = Init::Const(0.0);

/// A linear with an optional LoRA adapter (PEFT `lora.Linear`).
#[derive(Debug, Clone)]
pub struct LoraLinear {
    base: Linear,
    adapter: Option<Adapter>,
}

#[derive(Debug, Clone)]
struct Adapter {
    a: Linear,
    b: Linear,
    scale: f64,
}

impl LoraLinear {
    /// `base` at `vb` (`weight` `[out, in]`, `bias` `[out]` when `bias`), plus `lora_A`/`lora_B`
    /// under the same prefix when `lora` is given (new names get PEFT's init through
    /// `get_with_hints`, for VarBuilder backends that create missing variables).
    pub fn new(
        in_features: usize,
        out_features: usize,
        bias: bool,
        lora: Option<&LoraConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let base = if bias {
            candle_nn::linear(in_features, out_features, vb.clone())?
        } else {
            candle_nn::linear_no_bias(in_features, out_features, vb.clone())?
        };
        let adapter = match lora {
            None => None,
            Some(l) => {
                let a = vb.pp("lora_A").get_with_hints(
                    (l.rank, in_features),
                    "weight",
                    lora_a_init(in_features),
                )?;
                let b = vb.pp("lora_B").get_with_hints(
                    (out_features, l.rank),
                    "weight",
                    LORA_B_INIT,
                )?;
                Some(Adapter {
                    a: Linear::new(a, None),
                    b: Linear::new(b, None),
                    scale: l.scale(),
                })
            }
        };
        Ok(Self { base, adapter })
    }

    /// The base layer.
    pub fn base(&self) -> &Linear {
        &self.base
    }
}

impl Module for LoraLinear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // The bias through the fused op (modulate.rs): its backward sums rows in parallel.
        let y = match self.base.bias() {
            Some(b) => {
                let y = Linear::new(self.base.weight().clone(), None).forward(x)?;
                super::modulate::bias_add(&y, b).map_err(candle_core::Error::wrap)?
            }
            None => self.base.forward(x)?,
        };
        match &self.adapter {
            None => Ok(y),
            // PEFT order: lora_B(lora_A(x)) * scaling, added to the base output.
            Some(ad) => y + (ad.b.forward(&ad.a.forward(x)?)? * ad.scale)?,
        }
    }
}

/// W' = W + (alpha / r)·B·A for every adapted module of `cfg`, computed in f32 and cast back to
/// W's dtype; removes the adapter tensors from `tensors`. Errors name any missing tensor or a
/// shape that disagrees with the config.
pub fn merge_into(
    cfg: &TransformerConfig,
    tensors: &mut std::collections::HashMap<String, Tensor>,
) -> Result<usize> {
    let Some(l) = &cfg.lora else {
        return Err(Error::msg(
            "merge LoRA: the config has no `lora` section (nothing to merge)",
        ));
    };
    let scale = l.scale();
    let mods = lora_modules(cfg);
    for m in &mods {
        let get = |n: &str, want: &[usize]| -> Result<Tensor> {
            let t = tensors
                .get(n)
                .ok_or_else(|| Error::msg(format!("merge LoRA: tensor `{n}` missing")))?;
            if t.dims() != want {
                return Err(Error::msg(format!(
                    "merge LoRA: `{n}` has shape {:?}, expected {want:?}",
                    t.dims()
                )));
            }
            Ok(t.clone())
        };
        let w = get(&m.weight_name(), &[m.out_features, m.in_features])?;
        let a = get(&m.a_name(), &[l.rank, m.in_features])?;
        let b = get(&m.b_name(), &[m.out_features, l.rank])?;
        let f32 = candle_core::DType::F32;
        let delta = b.to_dtype(f32)?.matmul(&a.to_dtype(f32)?)?;
        let merged = (w.to_dtype(f32)? + (delta * scale)?)?.to_dtype(w.dtype())?;
        tensors.insert(m.weight_name(), merged);
        tensors.remove(&m.a_name());
        tensors.remove(&m.b_name());
    }
    Ok(mods.len())
}

/// Keys of a diffusers (`transformer.` prefix) or PEFT (`base_model.model.`) LoRA file in our
/// naming (prefix stripped; other keys unchanged).
pub fn strip_lora_file_prefix(name: &str) -> &str {
    for p in LORA_FILE_PREFIXES {
        if let Some(s) = name.strip_prefix(p) {
            return s;
        }
    }
    name
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn cfg() -> LoraConfig {
        LoraConfig {
            rank: 3,
            alpha: 6.0,
            targets: vec!["to_q".into(), "ff".into()],
            dropout: 0.0,
        }
    }

    #[test]
    fn fresh_adapter_is_identity_and_initialised_like_peft() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let l = LoraLinear::new(16, 8, true, Some(&cfg()), vb.pp("m")).unwrap();
        let data = vm.data().lock().unwrap();
        let a = data["m.lora_A.weight"].as_tensor().clone();
        let b = data["m.lora_B.weight"].as_tensor().clone();
        drop(data);
        assert_eq!(a.dims(), &[3, 16]);
        assert_eq!(b.dims(), &[8, 3]);
        let amax = a
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(amax > 0.0 && amax <= 0.25, "A bound 1/sqrt(16): {amax}");
        let x = Tensor::randn(0f32, 1.0, (2, 5, 16), &Device::Cpu).unwrap();
        let y = l.forward(&x).unwrap();
        let y0 = l.base().forward(&x).unwrap();
        let d = crate::test_util::max_abs_diff(&y, &y0);
        assert_eq!(d, 0.0);
    }

    #[test]
    fn forward_is_base_plus_scaled_ba() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (8, 16), &dev).unwrap();
        let a = Tensor::randn(0f32, 1.0, (3, 16), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, (8, 3), &dev).unwrap();
        let ts: std::collections::HashMap<String, Tensor> = [
            ("m.weight".to_string(), w.clone()),
            ("m.lora_A.weight".to_string(), a.clone()),
            ("m.lora_B.weight".to_string(), b.clone()),
        ]
        .into_iter()
        .collect();
        let vb = VarBuilder::from_tensors(ts, DType::F32, &dev);
        let l = LoraLinear::new(16, 8, false, Some(&cfg()), vb.pp("m")).unwrap();
        let x = Tensor::randn(0f32, 1.0, (4, 16), &dev).unwrap();
        let merged = (w + (b.matmul(&a).unwrap() * 2.0).unwrap()).unwrap();
        let want = x.matmul(&merged.t().unwrap()).unwrap();
        let got = l.forward(&x).unwrap();
        let d = crate::test_util::max_abs_diff(&got, &want);
        assert!(d < 1e-4, "{d}");
    }

    fn tiny() -> TransformerConfig {
        TransformerConfig {
            num_attention_heads: 2,
            attention_head_dim: 8,
            in_channels: 8,
            out_channels: 4,
            time_embed_dim: 8,
            text_embed_dim: 6,
            num_layers: 2,
            sample_width: 4,
            sample_height: 4,
            sample_frames: 5,
            max_text_seq_length: 3,
            use_rotary_positional_embeddings: true,
            num_action_tokens: 2,
            lora: Some(cfg()),
            ..Default::default()
        }
    }

    #[test]
    fn loader_starts_fresh_adapters_but_rejects_a_partial_set() {
        use crate::models::transformer::load::{expected_shapes, validate_and_fill, StateDict};
        let c = tiny();
        let want = expected_shapes(&c);
        let mods = lora_modules(&c);
        // 2 layers x (to_q + 2 FFN linears).
        assert_eq!(mods.len(), 6);
        assert!(want.contains_key("transformer_blocks.1.ff.net.2.lora_B.weight"));
        let base: std::collections::HashMap<String, Tensor> = want
            .iter()
            .filter(|(k, _)| !is_lora_key(k))
            .map(|(k, s)| {
                (
                    k.clone(),
                    Tensor::zeros(s.as_slice(), DType::F32, &Device::Cpu).unwrap(),
                )
            })
            .collect();
        let mut sd = StateDict {
            config: c.clone(),
            tensors: base.clone(),
            source: "mem".into(),
            skipped: vec![],
            source_config: None,
        };
        validate_and_fill(&mut sd, &[], &Device::Cpu).unwrap();
        for m in &mods {
            let b = &sd.tensors[&m.b_name()];
            assert_eq!(
                b.abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
                0.0
            );
            let a = &sd.tensors[&m.a_name()];
            let amax = a
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(amax > 0.0 && amax <= 1.0 / (m.in_features as f32).sqrt());
        }
        let mut partial = base;
        partial.insert(mods[0].a_name(), sd.tensors[&mods[0].a_name()].clone());
        let mut sd = StateDict {
            config: c,
            tensors: partial,
            source: "mem".into(),
            skipped: vec![],
            source_config: None,
        };
        let e = validate_and_fill(&mut sd, &[], &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing") && e.contains("lora_B"), "{e}");
    }

    #[test]
    fn strips_diffusers_and_peft_prefixes() {
        assert_eq!(
            strip_lora_file_prefix("transformer.transformer_blocks.0.attn1.to_q.lora_A.weight"),
            "transformer_blocks.0.attn1.to_q.lora_A.weight"
        );
        assert_eq!(
            strip_lora_file_prefix("base_model.model.transformer_blocks.1.ff.net.2.lora_B.weight"),
            "transformer_blocks.1.ff.net.2.lora_B.weight"
        );
        assert!(is_lora_key("a.to_q.lora_B.weight"));
        assert!(!is_lora_key("a.to_q.weight"));
    }
}
