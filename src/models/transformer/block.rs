//! `CogVideoXBlock`: adaLN-zero, joint attention (`CogVideoXAttnProcessor2_0`) and the
//! feed-forward, over `[text | video | action]`, plus the causal-ablation attention mask.

use super::config::TransformerConfig;
use super::lora::LoraLinear;
use super::modulate::gate_add;
use super::norm::{LayerNorm32, LayerNormZero};
use super::rope::RopeTables;
use crate::Result;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;

/// eps of the per-head QK LayerNorms (diffusers `Attention(eps=1e-6)`, SAT `AdaLNMixin`).
pub const QK_NORM_EPS: f64 = 1e-6;
/// Score-matrix budget per attention chunk (f32 elements), keeps memory bounded at 5B sizes.
const ATTN_CHUNK_ELEMS: usize = 1 << 26;

/// Token counts of one forward: text, video, action.
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    pub text: usize,
    pub video: usize,
    pub action: usize,
}

impl Layout {
    fn total(&self) -> usize {
        self.text + self.video + self.action
    }
}

/// The causal ablation (`attention: causal`): text and video queries cannot see the action keys.
/// Held as the `[S, K]` additive block over the action key columns (0 or -inf per query row),
/// built once per forward; the fused kernel uses the key limit instead.
#[derive(Debug, Clone)]
pub struct CausalMask {
    action_cols: Tensor,
    limit: usize,
}

impl CausalMask {
    pub fn new(lay: Layout, device: &Device) -> Result<Self> {
        let (limit, k) = (lay.text + lay.video, lay.action);
        let m: Vec<f32> = (0..lay.total())
            .flat_map(|row| {
                let v = if row < limit { f32::NEG_INFINITY } else { 0.0 };
                std::iter::repeat_n(v, k)
            })
            .collect();
        Ok(Self {
            action_cols: Tensor::from_vec(m, (lay.total(), k), device)?,
            limit,
        })
    }

    /// Additive mask rows `[start, start + len)`, `[len, S]` f32.
    fn rows(&self, start: usize, len: usize) -> Result<Tensor> {
        let cols = self.action_cols.narrow(0, start, len)?;
        let open = Tensor::zeros((len, self.limit), DType::F32, cols.device())?;
        Ok(Tensor::cat(&[&open, &cols], 1)?)
    }
}

/// Softmax over the last dim in f32.
fn softmax_f32(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        Ok(candle_nn::ops::softmax(x, D::Minus1)?)
    } else {
        Ok(candle_nn::ops::softmax_last_dim(x)?)
    }
}

/// `attn1` of `CogVideoXBlock`: `Attention(qk_norm="layer_norm", eps=1e-6)`.
#[derive(Debug, Clone)]
struct Attention {
    to_q: LoraLinear,
    to_k: LoraLinear,
    to_v: LoraLinear,
    to_out: LoraLinear,
    norm_q: LayerNorm32,
    norm_k: LayerNorm32,
    heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        // LoRA (when configured for this target) under the same prefix: PEFT naming.
        let lora = |t: &str| cfg.lora.as_ref().filter(|l| l.targets(t));
        let lin = |name: &str| -> Result<LoraLinear> {
            LoraLinear::new(d, d, cfg.attention_bias, lora(name), vb.pp(name))
        };
        let hd = cfg.attention_head_dim;
        Ok(Self {
            to_q: lin("to_q")?,
            to_k: lin("to_k")?,
            to_v: lin("to_v")?,
            to_out: LoraLinear::new(d, d, true, lora("to_out"), vb.pp("to_out").pp("0"))?,
            norm_q: LayerNorm32::new(hd, QK_NORM_EPS, true, vb.pp("norm_q"))?,
            norm_k: LayerNorm32::new(hd, QK_NORM_EPS, true, vb.pp("norm_k"))?,
            heads: cfg.num_attention_heads,
            head_dim: hd,
        })
    }

    /// `CogVideoXAttnProcessor2_0` on `x = [text | video | action]`; RoPE on the video slice only.
    fn forward(
        &self,
        x: &Tensor,
        lay: Layout,
        rope: Option<&RopeTables>,
        mask: Option<&CausalMask>,
    ) -> Result<Tensor> {
        let (b, s, d) = x.dims3()?;
        let dtype = x.dtype();
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.reshape((b, s, self.heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let (q, k, v) = (
            self.to_q.forward(x)?,
            self.to_k.forward(x)?,
            self.to_v.forward(x)?,
        );
        // On CPU: fused QK-norm/RoPE + flash attention (attention.rs), training and inference
        // alike; the causal mask hides the action keys from the first text + video rows.
        let fused_rope = rope.map(|r| (r, lay.text, lay.video));
        let limit = mask.map(|m| m.limit);
        let (nq, nk) = (self.norm_q.params(), self.norm_k.params());
        if let Some(o) =
            super::attention::fused_attention(&q, &k, &v, self.heads, nq, nk, fused_rope, limit)?
        {
            return Ok(self.to_out.forward(&o)?);
        }
        let (q, k, v) = (split(q)?, split(k)?, split(v)?);
        // QK LayerNorm then RoPE, both in f32 (diffusers applies RoPE on `.float()`).
        let mut q = self.norm_q.forward_f32(&q)?;
        let mut k = self.norm_k.forward_f32(&k)?;
        if let Some(rope) = rope {
            let rot = |t: &Tensor| -> Result<Tensor> {
                let parts = [
                    t.narrow(2, 0, lay.text)?,
                    rope.apply(&t.narrow(2, lay.text, lay.video)?.contiguous()?)?,
                    t.narrow(2, lay.text + lay.video, lay.action)?,
                ];
                Ok(Tensor::cat(&parts, 2)?)
            };
            q = rot(&q)?;
            k = rot(&k)?;
        }
        let q = q.to_dtype(dtype)?;
        let k = k.to_dtype(dtype)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let kt = k.transpose(2, 3)?.contiguous()?;
        let chunk = (ATTN_CHUNK_ELEMS / (b * self.heads * s).max(1)).clamp(1, s);
        let mut outs = Vec::with_capacity(s.div_ceil(chunk));
        let mut start = 0;
        while start < s {
            let len = chunk.min(s - start);
            let qc = q.narrow(2, start, len)?.contiguous()?;
            let mut scores = (qc.matmul(&kt)?.to_dtype(DType::F32)? * scale)?;
            if let Some(m) = mask {
                scores = scores.broadcast_add(&m.rows(start, len)?)?;
            }
            let p = softmax_f32(&scores)?.to_dtype(dtype)?;
            outs.push(p.matmul(&v)?);
            start += len;
        }
        let o = Tensor::cat(&outs, 2)?.transpose(1, 2)?.reshape((b, s, d))?;
        Ok(self.to_out.forward(&o)?)
    }
}

/// `FeedForward(activation_fn="gelu-approximate")`: Linear(D -> 4D) -> tanh GELU -> Linear.
#[derive(Debug, Clone)]
struct FeedForward {
    proj_in: LoraLinear,
    proj_out: LoraLinear,
}

impl FeedForward {
    fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        let lora = cfg.lora.as_ref().filter(|l| l.targets("ff"));
        Ok(Self {
            proj_in: LoraLinear::new(d, 4 * d, true, lora, vb.pp("net").pp("0").pp("proj"))?,
            proj_out: LoraLinear::new(4 * d, d, true, lora, vb.pp("net").pp("2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = super::activation::gelu_tanh(&self.proj_in.forward(x)?)?;
        Ok(self.proj_out.forward(&h)?)
    }
}

/// `CogVideoXBlock`; the "hidden" stream holds video and action tokens (SAT: `img`), so the action
/// tokens share the video modulation.
#[derive(Debug, Clone)]
pub struct Block {
    norm1: LayerNormZero,
    attn1: Attention,
    norm2: LayerNormZero,
    ff: FeedForward,
}

/// What every block of one forward shares besides the two streams.
pub struct BlockContext<'a> {
    pub temb: &'a Tensor,
    /// The action tokens' own time embedding (asynchronous noising).
    pub action_temb: Option<&'a Tensor>,
    pub layout: Layout,
    pub rope: Option<&'a RopeTables>,
    pub mask: Option<&'a CausalMask>,
}

impl Block {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: LayerNormZero::new(cfg, vb.pp("norm1"))?,
            attn1: Attention::new(cfg, vb.pp("attn1"))?,
            norm2: LayerNormZero::new(cfg, vb.pp("norm2"))?,
            ff: FeedForward::new(cfg, vb.pp("ff"))?,
        })
    }

    /// (hidden `[B, N + K, D]`, encoder `[B, L, D]`) -> the same after attention and FFN.
    pub fn forward(&self, h: &Tensor, e: &Tensor, ctx: &BlockContext) -> Result<(Tensor, Tensor)> {
        let lay = ctx.layout;
        let l = lay.text;
        let action = ctx.action_temb.map(|t| (t, lay.video));
        let (hn, en) = self.norm1.forward(h, e, ctx.temb, action)?;
        let a = self.attn1.forward(
            &Tensor::cat(&[&en.normed, &hn.normed], 1)?,
            lay,
            ctx.rope,
            ctx.mask,
        )?;
        let n = a.dim(1)? - l;
        let h = gate_add(h, &a.narrow(1, l, n)?, &hn.gate)?;
        let e = gate_add(e, &a.narrow(1, 0, l)?, &en.gate)?;
        let (hn, en) = self.norm2.forward(&h, &e, ctx.temb, action)?;
        let f = self
            .ff
            .forward(&Tensor::cat(&[&en.normed, &hn.normed], 1)?)?;
        let h = gate_add(&h, &f.narrow(1, l, n)?, &hn.gate)?;
        let e = gate_add(&e, &f.narrow(1, 0, l)?, &en.gate)?;
        Ok((h, e))
    }
}
