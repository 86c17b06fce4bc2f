//! The T5 encoder stack (transformers `T5EncoderModel`, `modeling_t5.py`), written for the v1.1
//! checkpoints CogVideoX uses and checked against transformers 5.23.
//!
//! Why not candle-transformers' `t5::T5EncoderModel`: it computes the same math in f32 (our unit
//! test compares the two), but it softmaxes and applies GELU in the compute dtype (bf16 rounding
//! at every step), takes `&mut self` for a decoder KV cache, and does not reproduce
//! transformers' fp16 rules (`wo` kept in fp32, inf clamping). This port keeps those details and
//! the checkpoint key layout in one place.

use super::config::{Activation, T5Config};
use crate::{checkpoint, Error, Result};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{linear_no_bias, Linear, VarBuilder};
use std::path::Path;
use std::sync::Mutex;

/// transformers clamps fp16 hidden states to `finfo(fp16).max` (minus this when an inf appeared).
const F16_CLAMP_MARGIN: f64 = 1000.0;
/// `torch.finfo(torch.float16).max`.
const F16_MAX: f64 = 65504.0;

/// `T5Attention._relative_position_bucket` with `bidirectional=True` (the encoder), in the same
/// float32 arithmetic as transformers so that the log/truncate boundaries agree exactly.
/// `rel` is `memory_position - query_position`.
pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> u32 {
    let half = (num_buckets / 2) as i64;
    let base = if rel > 0 { half } else { 0 };
    let n = rel.abs();
    let max_exact = half / 2;
    if n < max_exact {
        return (base + n) as u32;
    }
    // torch: (log(n.float() / max_exact) / math.log(max_distance / max_exact) * (half - max_exact)).long()
    let denom = (max_distance as f64 / max_exact as f64).ln() as f32;
    let scaled = (n as f32 / max_exact as f32).ln() / denom * (half - max_exact) as f32;
    let large = (max_exact + scaled as i64).min(half - 1);
    (base + large) as u32
}

/// `[q_len, k_len]` bucket ids for a self-attention of length `len`.
pub fn bucket_table(len: usize, num_buckets: usize, max_distance: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(len * len);
    for q in 0..len as i64 {
        for k in 0..len as i64 {
            out.push(relative_position_bucket(k - q, num_buckets, max_distance));
        }
    }
    out
}

/// Adds two residual-stream tensors the way PyTorch promotes dtypes (bf16 + f32 -> f32).
fn add_promote(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.dtype() == b.dtype() {
        return Ok((a + b)?);
    }
    Ok((a.to_dtype(DType::F32)? + b.to_dtype(DType::F32)?)?)
}

fn is_half(dt: DType) -> bool {
    matches!(dt, DType::F16 | DType::BF16)
}

/// transformers `T5Block`: clamp fp16 hidden states so that inf never propagates.
fn clamp_f16(h: Tensor) -> Result<Tensor> {
    if h.dtype() != DType::F16 {
        return Ok(h);
    }
    let max = F16_MAX;
    let any_inf = h
        .to_dtype(DType::F32)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?
        .is_infinite();
    let c = if any_inf { max - F16_CLAMP_MARGIN } else { max };
    Ok(h.clamp(-c, c)?)
}

/// `T5LayerNorm`: RMS norm without mean or bias, variance in f32.
#[derive(Debug, Clone)]
struct T5LayerNorm {
    weight: Tensor,
    eps: f64,
}

impl T5LayerNorm {
    fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            eps,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x32 = x.to_dtype(DType::F32)?;
        let var = x32.sqr()?.mean_keepdim(D::Minus1)?;
        let y = x32.broadcast_mul(&(var + self.eps)?.sqrt()?.recip()?)?;
        // transformers casts to the weight dtype only for half weights, then scales.
        let y = if is_half(self.weight.dtype()) {
            y.to_dtype(self.weight.dtype())?
        } else {
            y
        };
        Ok(y.broadcast_mul(&self.weight.to_dtype(y.dtype())?)?)
    }
}

/// `T5Attention` (encoder self-attention): no biases, no 1/sqrt(d) scaling.
#[derive(Debug, Clone)]
struct T5Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
    d_kv: usize,
}

impl T5Attention {
    fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let inner = cfg.inner_dim();
        Ok(Self {
            q: linear_no_bias(cfg.d_model, inner, vb.pp("q"))?,
            k: linear_no_bias(cfg.d_model, inner, vb.pp("k"))?,
            v: linear_no_bias(cfg.d_model, inner, vb.pp("v"))?,
            o: linear_no_bias(inner, cfg.d_model, vb.pp("o"))?,
            heads: cfg.num_heads,
            d_kv: cfg.d_kv,
        })
    }

    /// `x`: `[B, L, D]` in the weight dtype; `bias`: `[1, H, L, L]`.
    fn forward(&self, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.reshape((b, l, self.heads, self.d_kv))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split(self.q.forward(x)?)?;
        let k = split(self.k.forward(x)?)?;
        let v = split(self.v.forward(x)?)?;
        let scores = q.matmul(&k.t()?)?.broadcast_add(bias)?;
        // Softmax in f32 (sdpa accumulates in f32 for half inputs too).
        let attn =
            candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?.to_dtype(v.dtype())?;
        let out = attn
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((b, l, self.heads * self.d_kv))?;
        Ok(self.o.forward(&out)?)
    }
}

/// `T5DenseActDense` / `T5DenseGatedActDense` (`DenseReluDense`).
#[derive(Debug, Clone)]
struct T5Ffn {
    wi: Linear,
    /// `wi_1` of the gated variant (the linear branch).
    wi_1: Option<Linear>,
    wo: Linear,
    wo_dtype: DType,
    act: Activation,
}

impl T5Ffn {
    fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let (gated, act) = cfg.activation()?;
        let (wi, wi_1) = if gated {
            (
                linear_no_bias(cfg.d_model, cfg.d_ff, vb.pp("wi_0"))?,
                Some(linear_no_bias(cfg.d_model, cfg.d_ff, vb.pp("wi_1"))?),
            )
        } else {
            (linear_no_bias(cfg.d_model, cfg.d_ff, vb.pp("wi"))?, None)
        };
        // transformers `_keep_in_fp32_modules = ["wo"]` applies to fp16 loads only (5.23:
        // `modeling_utils` upcasts for `dtype == torch.float16`; bf16 keeps `wo` in bf16).
        let wo_dtype = if vb.dtype() == DType::F16 {
            DType::F32
        } else {
            vb.dtype()
        };
        let wo = linear_no_bias(cfg.d_ff, cfg.d_model, vb.pp("wo").set_dtype(wo_dtype))?;
        Ok(Self {
            wi,
            wi_1,
            wo,
            wo_dtype,
            act,
        })
    }

    fn activate(&self, x: &Tensor) -> Result<Tensor> {
        // Activations in f32, rounded once (PyTorch's half kernels compute in f32 too).
        let x32 = x.to_dtype(DType::F32)?;
        let y = match self.act {
            Activation::Relu => x32.relu()?,
            Activation::Gelu => x32.gelu_erf()?,
            Activation::GeluTanh => x32.gelu()?,
            Activation::Silu => x32.silu()?,
        };
        Ok(y.to_dtype(x.dtype())?)
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.activate(&self.wi.forward(x)?)?;
        if let Some(wi_1) = &self.wi_1 {
            h = (h * wi_1.forward(x)?)?;
        }
        Ok(self.wo.forward(&h.to_dtype(self.wo_dtype)?)?)
    }
}

#[derive(Debug, Clone)]
struct T5Block {
    attn_norm: T5LayerNorm,
    attn: T5Attention,
    ff_norm: T5LayerNorm,
    ff: T5Ffn,
}

impl T5Block {
    /// `vb` at `encoder.block.{i}`.
    fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.layer_norm_epsilon;
        let l0 = vb.pp("layer").pp("0");
        let l1 = vb.pp("layer").pp("1");
        Ok(Self {
            attn_norm: T5LayerNorm::new(cfg.d_model, eps, l0.pp("layer_norm"))?,
            attn: T5Attention::new(cfg, l0.pp("SelfAttention"))?,
            ff_norm: T5LayerNorm::new(cfg.d_model, eps, l1.pp("layer_norm"))?,
            ff: T5Ffn::new(cfg, l1.pp("DenseReluDense"))?,
        })
    }

    /// `T5Block.forward` for an encoder: pre-norm attention and FFN with residuals.
    fn forward(&self, h: &Tensor, bias: &Tensor, dtype: DType) -> Result<Tensor> {
        let x = self.attn_norm.forward(h)?.to_dtype(dtype)?;
        let h = clamp_f16(add_promote(h, &self.attn.forward(&x, bias)?)?)?;
        let x = self.ff_norm.forward(&h)?.to_dtype(dtype)?;
        clamp_f16(add_promote(&h, &self.ff.forward(&x)?)?)
    }
}

/// Where the input embedding lives: transformers 5 writes only `shared.weight` (tied), older
/// saves and some conversions only `encoder.embed_tokens.weight`.
pub const EMBED_KEYS: &[&str] = &["shared.weight", "encoder.embed_tokens.weight"];

/// transformers `T5EncoderModel`: `input_ids [B, L]` -> `last_hidden_state [B, L, d_model]`.
///
/// No attention mask, as CogVideoX calls it. Holds all weights; drop it to free them (encode,
/// then drop before the diffusion transformer is loaded).
#[derive(Debug)]
pub struct T5Encoder {
    cfg: T5Config,
    embed: Tensor,
    rel_bias: Tensor,
    blocks: Vec<T5Block>,
    final_norm: T5LayerNorm,
    dtype: DType,
    device: Device,
    /// Bucket ids of the last sequence length seen (built once per length).
    buckets: Mutex<Option<(usize, Tensor)>>,
}

impl T5Encoder {
    /// Loads `config.json` + (sharded) safetensors from a `text_encoder/` directory.
    pub fn load(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let cfg = T5Config::from_path(dir)?;
        let files = checkpoint::weight_files(dir)?;
        let vb = checkpoint::var_builder(&files, dtype, device)?;
        Self::new(&cfg, vb).map_err(|e| match e {
            Error::Candle(e) => Error::checkpoint(dir, format!("T5 encoder weights: {e}")),
            e => e,
        })
    }

    /// Builds the encoder from a `VarBuilder` rooted at the checkpoint's top level.
    pub fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let key = EMBED_KEYS
            .iter()
            .copied()
            .find(|k| vb.contains_tensor(k))
            .unwrap_or(EMBED_KEYS[0]);
        let (prefix, name) = key.rsplit_once('.').expect("dotted key");
        let embed = vb
            .pp(prefix)
            .get((cfg.vocab_size, cfg.d_model), name)
            .map_err(|e| {
                Error::msg(format!(
                    "input embedding: expected one of {EMBED_KEYS:?} [{}, {}]: {e}",
                    cfg.vocab_size, cfg.d_model
                ))
            })?;
        let enc = vb.pp("encoder");
        let rel_bias = enc
            .pp("block.0.layer.0.SelfAttention.relative_attention_bias")
            .get(
                (cfg.relative_attention_num_buckets, cfg.num_heads),
                "weight",
            )?;
        let blocks = (0..cfg.num_layers)
            .map(|i| T5Block::new(cfg, enc.pp("block").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let final_norm = T5LayerNorm::new(
            cfg.d_model,
            cfg.layer_norm_epsilon,
            enc.pp("final_layer_norm"),
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            embed,
            rel_bias,
            blocks,
            final_norm,
            dtype: vb.dtype(),
            device: vb.device().clone(),
            buckets: Mutex::new(None),
        })
    }

    pub fn config(&self) -> &T5Config {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `[1, H, L, L]` position bias (`T5Attention.compute_bias`), shared by all blocks.
    fn position_bias(&self, len: usize) -> Result<Tensor> {
        let mut cache = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let ids = match cache.as_ref() {
            Some((l, t)) if *l == len => t.clone(),
            _ => {
                let table = bucket_table(
                    len,
                    self.cfg.relative_attention_num_buckets,
                    self.cfg.relative_attention_max_distance,
                );
                let t = Tensor::from_vec(table, len * len, &self.device)?;
                *cache = Some((len, t.clone()));
                t
            }
        };
        let bias = self.rel_bias.index_select(&ids, 0)?; // [L*L, H]
        Ok(bias
            .reshape((len, len, self.cfg.num_heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?
            .contiguous()?)
    }

    /// Checks shape, integer dtype and id range; returns `u32` ids on the model's device.
    fn check_ids(&self, ids: &Tensor) -> Result<Tensor> {
        let dims = ids.dims();
        if dims.len() != 2 || dims[0] == 0 || dims[1] == 0 {
            return Err(Error::msg(format!(
                "input_ids: expected a non-empty [batch, seq_len] tensor, found shape {dims:?}"
            )));
        }
        if !matches!(
            ids.dtype(),
            DType::I64 | DType::U32 | DType::U8 | DType::I32 | DType::I16
        ) {
            return Err(Error::msg(format!(
                "input_ids: expected an integer tensor (int64), found {:?}",
                ids.dtype()
            )));
        }
        let wide = ids.to_dtype(DType::I64)?;
        let lo = wide.min_all()?.to_scalar::<i64>()?;
        let hi = wide.max_all()?.to_scalar::<i64>()?;
        if lo < 0 || hi >= self.cfg.vocab_size as i64 {
            return Err(Error::msg(format!(
                "input_ids: values must lie in [0, {}) (vocab_size), found range [{lo}, {hi}]",
                self.cfg.vocab_size
            )));
        }
        Ok(wide.to_dtype(DType::U32)?.to_device(&self.device)?)
    }

    /// `last_hidden_state [B, L, d_model]` in the model dtype (no mask, eval mode).
    pub fn forward(&self, input_ids: &Tensor) -> Result<Tensor> {
        let ids = self.check_ids(input_ids)?;
        let (b, l) = ids.dims2()?;
        let mut h =
            self.embed
                .index_select(&ids.flatten_all()?, 0)?
                .reshape((b, l, self.cfg.d_model))?;
        let bias = self.position_bias(l)?;
        for block in &self.blocks {
            h = block.forward(&h, &bias, self.dtype)?;
        }
        self.final_norm
            .forward(&h)?
            .to_dtype(self.dtype)
            .map_err(Error::from)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn tiny() -> T5Config {
        T5Config::from_json(
            r#"{"vocab_size": 40, "d_model": 16, "d_kv": 4, "d_ff": 24, "num_layers": 2,
                "num_heads": 3, "feed_forward_proj": "gated-gelu",
                "relative_attention_num_buckets": 8, "relative_attention_max_distance": 12}"#,
        )
        .unwrap()
    }

    #[test]
    fn buckets_are_symmetric_split_and_capped() {
        // bidirectional: rel <= 0 -> [0, 16), rel > 0 -> [16, 32); exact below 8.
        assert_eq!(relative_position_bucket(0, 32, 128), 0);
        assert_eq!(relative_position_bucket(-7, 32, 128), 7);
        assert_eq!(relative_position_bucket(7, 32, 128), 23);
        assert_eq!(relative_position_bucket(-10_000, 32, 128), 15);
        assert_eq!(relative_position_bucket(10_000, 32, 128), 31);
        let t = bucket_table(5, 32, 128);
        assert_eq!(&t[..5], &[0, 17, 18, 19, 20]);
    }

    #[test]
    fn trains_from_a_varmap_and_rejects_bad_ids() {
        let cfg = tiny();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let enc = T5Encoder::new(&cfg, vb).unwrap();
        let ids = Tensor::new(&[[1i64, 5, 7, 0], [3, 2, 1, 0]], &Device::Cpu).unwrap();
        let y = enc.forward(&ids).unwrap();
        assert_eq!(y.dims(), &[2, 4, 16]);
        let bad = Tensor::new(&[[1i64, 40]], &Device::Cpu).unwrap();
        let e = enc.forward(&bad).unwrap_err().to_string();
        assert!(e.contains("[0, 40)"), "{e}");
        let float = Tensor::new(&[[1f32]], &Device::Cpu).unwrap();
        assert!(enc.forward(&float).is_err());
        let rank1 = Tensor::new(&[1i64, 2], &Device::Cpu).unwrap();
        assert!(enc.forward(&rank1).is_err());
    }
}
