//! The network: diffusers `CogVideoXTransformer3DModel.forward` plus the VideoVLA action tokens of
//! the released `DiffusionTransformer_withact` (token layout `[text | video | action]`).

use super::config::{AttentionMode, Objective, TransformerConfig};
use super::lora::LoraLinear;
use super::rope::RopeTables;
use super::sincos::sincos_pos_embed_3d;
use crate::{Error, Result};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Embedding, Linear, VarBuilder};

/// eps of the per-head QK LayerNorms (diffusers `Attention(eps=1e-6)`, SAT `AdaLNMixin`).
pub const QK_NORM_EPS: f64 = 1e-6;
/// Score-matrix budget per attention chunk (f32 elements), keeps memory bounded at 5B sizes.
const ATTN_CHUNK_ELEMS: usize = 1 << 26;

/// LayerNorm computed in f32 (fused kernel at inference, differentiable ops when training).
#[derive(Debug, Clone)]
pub struct LayerNorm32 {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm32 {
    pub fn new(dim: usize, eps: f64, affine: bool, vb: VarBuilder) -> Result<Self> {
        let (weight, bias) = if affine {
            (vb.get(dim, "weight")?, vb.get(dim, "bias")?)
        } else {
            (
                Tensor::ones(dim, vb.dtype(), vb.device())?,
                Tensor::zeros(dim, vb.dtype(), vb.device())?,
            )
        };
        Ok(Self {
            weight: weight.to_dtype(DType::F32)?,
            bias: bias.to_dtype(DType::F32)?,
            eps,
        })
    }

    /// Returns f32.
    pub fn forward_f32(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.to_dtype(DType::F32)?;
        let y = if x.track_op() || self.weight.track_op() {
            candle_nn::ops::layer_norm_slow(&x, &self.weight, &self.bias, self.eps as f32)?
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)?
        };
        Ok(y)
    }

    /// Returns `dtype`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_f32(x)?.to_dtype(x.dtype())?)
    }

    /// (weight, bias, eps), for the fused kernels of `attention.rs`.
    pub(crate) fn params(&self) -> (&Tensor, &Tensor, f64) {
        (&self.weight, &self.bias, self.eps)
    }
}

fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::silu(x)?)
}

/// `x * (1 + scale) + shift` with `[B, D]` modulation broadcast over tokens.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let scale = (scale.unsqueeze(1)? + 1.0)?;
    Ok(x.broadcast_mul(&scale)?
        .broadcast_add(&shift.unsqueeze(1)?)?)
}

/// Softmax over the last dim in f32.
fn softmax_f32(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        Ok(candle_nn::ops::softmax(x, D::Minus1)?)
    } else {
        Ok(candle_nn::ops::softmax_last_dim(x)?)
    }
}

/// diffusers `get_timestep_embedding(t, dim, flip_sin_to_cos, downscale_freq_shift)` in f32:
/// `[cos | sin]` when flipped (also SAT `timestep_embedding`).
pub fn timestep_embedding(t: &Tensor, dim: usize, flip: bool, shift: f64) -> Result<Tensor> {
    let half = dim / 2;
    let dev = t.device();
    // f32 arithmetic in upstream order: (-ln(10000) * i) / (half - shift), then exp.
    let neg_log = -(10000f64.ln()) as f32;
    let exponent: Vec<f32> = (0..half)
        .map(|i| neg_log * i as f32 / (half as f64 - shift) as f32)
        .collect();
    let freqs = Tensor::from_vec(exponent, (1, half), dev)?.exp()?;
    let t = t.to_dtype(DType::F32)?.reshape(((), 1))?;
    let arg = t.broadcast_mul(&freqs)?;
    let (s, c) = (arg.sin()?, arg.cos()?);
    let emb = if flip {
        Tensor::cat(&[&c, &s], 1)?
    } else {
        Tensor::cat(&[&s, &c], 1)?
    };
    if dim % 2 == 1 {
        Ok(emb.pad_with_zeros(1, 0, 1)?)
    } else {
        Ok(emb)
    }
}

const NO_ACTION_TOKENS_FOR_TIMESTEP: &str =
    "transformer input `action_timestep` given but the model has no action tokens";

/// `CogVideoXLayerNormZero`: SiLU -> Linear(time -> 6D) chunks
/// `[shift, scale, gate, enc_shift, enc_scale, enc_gate]`; one LayerNorm shared by both streams.
#[derive(Debug, Clone)]
struct LayerNormZero {
    linear: Linear,
    norm: LayerNorm32,
}

impl LayerNormZero {
    fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        Ok(Self {
            linear: candle_nn::linear(cfg.time_embed_dim, 6 * d, vb.pp("linear"))?,
            norm: LayerNorm32::new(d, cfg.norm_eps, cfg.norm_elementwise_affine, vb.pp("norm"))?,
        })
    }

    /// Returns (h_normed, e_normed, gate, enc_gate), gates `[B, 1, D]`.
    ///
    /// `action` = (action time embedding, video token count) for asynchronous noising: the
    /// `h` tokens after the first `n` (the action tokens) take shift/scale/gate from the same
    /// `linear` applied to the action embedding (no new parameters; per-group modulation of the
    /// "img" stream), and the gate becomes per token `[B, N + K, D]`. None = diffusers
    /// `CogVideoXLayerNormZero.forward` exactly (one modulation for all `h` tokens).
    fn forward(
        &self,
        h: &Tensor,
        e: &Tensor,
        temb: &Tensor,
        action: Option<(&Tensor, usize)>,
    ) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let m = self.linear.forward(&silu(temb)?)?.chunk(6, 1)?;
        let (hn, gate) = match action {
            None => (
                modulate(&self.norm.forward(h)?, &m[0], &m[1])?,
                m[2].unsqueeze(1)?,
            ),
            Some((atemb, n)) => {
                let ma = self.linear.forward(&silu(atemb)?)?.chunk(6, 1)?;
                let (b, s, d) = h.dims3()?;
                let k = s - n;
                // LayerNorm is per token, so normalising once and splitting is exact.
                let hn = self.norm.forward(h)?;
                let hn = Tensor::cat(
                    &[
                        modulate(&hn.narrow(1, 0, n)?, &m[0], &m[1])?,
                        modulate(&hn.narrow(1, n, k)?, &ma[0], &ma[1])?,
                    ],
                    1,
                )?;
                let gate = Tensor::cat(
                    &[
                        m[2].unsqueeze(1)?.broadcast_as((b, n, d))?,
                        ma[2].unsqueeze(1)?.broadcast_as((b, k, d))?,
                    ],
                    1,
                )?;
                (hn, gate)
            }
        };
        let en = modulate(&self.norm.forward(e)?, &m[3], &m[4])?;
        Ok((hn, en, gate, m[5].unsqueeze(1)?))
    }
}

/// Token counts of one forward: text, video, action.
#[derive(Debug, Clone, Copy)]
struct Layout {
    text: usize,
    video: usize,
    action: usize,
}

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
        mask: Option<&Tensor>,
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
        // Inference on CPU: fused QK-norm/RoPE + tiled attention (attention.rs); the causal mask
        // hides the action keys from the first text + video rows.
        let fused_rope = rope.map(|r| (r, lay.text, lay.video));
        let limit = mask.map(|_| lay.text + lay.video);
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
                scores = scores.broadcast_add(&m.narrow(0, start, len)?)?;
            }
            let p = softmax_f32(&scores)?.to_dtype(dtype)?;
            outs.push(p.matmul(&v)?);
            start += len;
        }
        let o = Tensor::cat(&outs, 2)?.transpose(1, 2)?.reshape((b, s, d))?;
        Ok(self.to_out.forward(&o)?)
    }
}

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

    /// `FeedForward(activation_fn="gelu-approximate")`: tanh GELU.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self
            .proj_out
            .forward(&super::activation::gelu_tanh(&self.proj_in.forward(x)?)?)?)
    }
}

/// `CogVideoXBlock`; the "hidden" stream holds video and action tokens (SAT: `img`), so the action
/// tokens share the video modulation.
#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNormZero,
    attn1: Attention,
    norm2: LayerNormZero,
    ff: FeedForward,
}

impl Block {
    fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: LayerNormZero::new(cfg, vb.pp("norm1"))?,
            attn1: Attention::new(cfg, vb.pp("attn1"))?,
            norm2: LayerNormZero::new(cfg, vb.pp("norm2"))?,
            ff: FeedForward::new(cfg, vb.pp("ff"))?,
        })
    }

    fn forward(
        &self,
        h: &Tensor,
        e: &Tensor,
        (temb, action_temb): (&Tensor, Option<&Tensor>),
        lay: Layout,
        rope: Option<&RopeTables>,
        mask: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let l = lay.text;
        let action = action_temb.map(|t| (t, lay.video));
        let (hn, en, gate, egate) = self.norm1.forward(h, e, temb, action)?;
        let a = self
            .attn1
            .forward(&Tensor::cat(&[&en, &hn], 1)?, lay, rope, mask)?;
        let n = a.dim(1)? - l;
        let h = (h + a.narrow(1, l, n)?.broadcast_mul(&gate)?)?;
        let e = (e + a.narrow(1, 0, l)?.broadcast_mul(&egate)?)?;
        let (hn, en, gate, egate) = self.norm2.forward(&h, &e, temb, action)?;
        let f = self.ff.forward(&Tensor::cat(&[&en, &hn], 1)?)?;
        let h = (h + f.narrow(1, l, n)?.broadcast_mul(&gate)?)?;
        let e = (e + f.narrow(1, 0, l)?.broadcast_mul(&egate)?)?;
        Ok((h, e))
    }
}

/// `AdaLayerNorm(chunk_dim=1)` + Linear: SiLU -> Linear(time -> 2D) chunks `[shift, scale]`.
#[derive(Debug, Clone)]
struct OutputHead {
    linear: Linear,
    norm: LayerNorm32,
    proj: Linear,
}

impl OutputHead {
    fn new(
        cfg: &TransformerConfig,
        out_dim: usize,
        vb_norm: VarBuilder,
        vb_proj: VarBuilder,
    ) -> Result<Self> {
        let d = cfg.inner_dim();
        Ok(Self {
            linear: candle_nn::linear(cfg.time_embed_dim, 2 * d, vb_norm.pp("linear"))?,
            norm: LayerNorm32::new(
                d,
                cfg.final_norm_eps(),
                cfg.norm_elementwise_affine,
                vb_norm.pp("norm"),
            )?,
            proj: candle_nn::linear(d, out_dim, vb_proj)?,
        })
    }

    fn forward(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        let m = self.linear.forward(&silu(temb)?)?.chunk(2, 1)?;
        let x = modulate(&self.norm.forward(x)?, &m[0], &m[1])?;
        Ok(self.proj.forward(&x)?)
    }
}

/// The action modality of `DiffusionTransformer_withact`.
#[derive(Debug, Clone)]
struct ActionModules {
    proj: Linear,
    pos_embedding: Tensor,
    robot_embedding: Embedding,
    head: OutputHead,
}

/// One forward's inputs. `hidden_states` are the noisy latents `[B, F, C, H, W]`; with
/// `image_latents` `[B, F, C', H, W]` the two are concatenated on channels (`[noisy | image]`,
/// released `OpenAIWrapper`), otherwise `hidden_states` must already carry `in_channels`.
#[derive(Debug, Clone, Copy)]
pub struct DitInputs<'a> {
    pub hidden_states: &'a Tensor,
    pub image_latents: Option<&'a Tensor>,
    /// T5 output `[B, L, text_embed_dim]`.
    pub encoder_hidden_states: &'a Tensor,
    /// Diffusion timestep per sample `[B]` (any numeric dtype; the integer DDPM t, not sigma).
    pub timestep: &'a Tensor,
    /// Asynchronous noising (paper "Asynchronous noising and inference"): the action tokens'
    /// timestep `[B]`. Its embedding (same `time_proj`/`time_embedding`) drives the action
    /// tokens' adaLN modulation in every block and the action head; text/video keep `timestep`.
    /// No new parameters. None = the released shared timestep (bit-identical).
    pub action_timestep: Option<&'a Tensor>,
    /// Noisy actions `[B, K, action_dim]` (required when the config has action tokens).
    pub actions: Option<&'a Tensor>,
    /// Robot ids `[B]` (integer); None leaves the robot embedding out (as a direct released
    /// network call without `robot_ids` does).
    pub robot_ids: Option<&'a Tensor>,
    /// RoPE tables overriding the ones the model builds (e.g. a sampler's precomputed tables).
    pub rope: Option<&'a RopeTables>,
}

impl<'a> DitInputs<'a> {
    pub fn new(
        hidden_states: &'a Tensor,
        encoder_hidden_states: &'a Tensor,
        timestep: &'a Tensor,
    ) -> Self {
        Self {
            hidden_states,
            image_latents: None,
            encoder_hidden_states,
            timestep,
            action_timestep: None,
            actions: None,
            robot_ids: None,
            rope: None,
        }
    }
}

/// Outputs: video v-prediction `[B, F, out_channels, H, W]` (F = 1 for `objective: action_only`)
/// and action v-prediction `[B, K, action_dim]` when the model has action tokens.
#[derive(Debug, Clone)]
pub struct DitOutput {
    pub video: Tensor,
    pub action: Option<Tensor>,
}

/// `CogVideoXTransformer3DModel` (+ VideoVLA action tokens).
#[derive(Debug, Clone)]
pub struct Transformer {
    cfg: TransformerConfig,
    /// `patch_embed.proj` Conv2d(k = s = p) as a matmul over flattened patches: weight
    /// `[D, C*p*p]` (the conv weight reshaped), optional bias `[D]`.
    proj_w: Tensor,
    proj_b: Option<Tensor>,
    text_proj: Linear,
    /// Learned (`[1, L + N, D]`) or sin-cos (same shape, zero text rows) positional embedding.
    pos_embedding: Option<Tensor>,
    time_linear_1: Linear,
    time_linear_2: Linear,
    blocks: Vec<Block>,
    norm_final: LayerNorm32,
    head: OutputHead,
    action: Option<ActionModules>,
    /// RoPE of the configured grid, built once.
    rope: Option<RopeTables>,
    device: Device,
    dtype: DType,
}

impl Transformer {
    /// Builds the network; `vb` paths reproduce diffusers key names (plus `action_*`).
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate("")?;
        let d = cfg.inner_dim();
        let p = cfg.patch_size;
        let pe = vb.pp("patch_embed");
        let proj_w = pe
            .pp("proj")
            .get((d, cfg.in_channels, p, p), "weight")?
            .reshape((d, cfg.in_channels * p * p))?;
        let proj_b = if cfg.patch_bias {
            Some(pe.pp("proj").get(d, "bias")?)
        } else {
            None
        };
        let text_proj = candle_nn::linear(cfg.text_embed_dim, d, pe.pp("text_proj"))?;
        let n_pos = cfg.max_text_seq_length + cfg.num_video_tokens();
        let pos_embedding = if cfg.use_learned_positional_embeddings {
            Some(pe.get((1, n_pos, d), "pos_embedding")?)
        } else if !cfg.use_rotary_positional_embeddings {
            // diffusers: a non-persistent sin-cos buffer (2B).
            Some(sincos_pos_embed_3d(cfg, cfg.latent_frames(), vb.device())?.to_dtype(vb.dtype())?)
        } else {
            None
        };
        let te = vb.pp("time_embedding");
        let time_linear_1 = candle_nn::linear(d, cfg.time_embed_dim, te.pp("linear_1"))?;
        let time_linear_2 =
            candle_nn::linear(cfg.time_embed_dim, cfg.time_embed_dim, te.pp("linear_2"))?;
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::new(cfg, vb.pp("transformer_blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let norm_final = LayerNorm32::new(
            d,
            cfg.norm_eps,
            cfg.norm_elementwise_affine,
            vb.pp("norm_final"),
        )?;
        let head = OutputHead::new(
            cfg,
            p * p * cfg.out_channels,
            vb.pp("norm_out"),
            vb.pp("proj_out"),
        )?;
        let action = if cfg.has_actions() {
            Some(ActionModules {
                proj: candle_nn::linear(cfg.action_dim, d, vb.pp("action_proj"))?,
                pos_embedding: vb.get((1, cfg.num_action_tokens, d), "action_pos_embedding")?,
                robot_embedding: candle_nn::embedding(
                    cfg.num_robot_ids,
                    d,
                    vb.pp("action_robotid_embedding"),
                )?,
                head: OutputHead::new(
                    cfg,
                    cfg.action_dim,
                    vb.pp("action_norm_out"),
                    vb.pp("action_proj_out"),
                )?,
            })
        } else {
            None
        };
        let rope = if cfg.use_rotary_positional_embeddings {
            Some(Self::build_rope(cfg, Self::default_grid(cfg), vb.device())?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            proj_w,
            proj_b,
            text_proj,
            pos_embedding,
            time_linear_1,
            time_linear_2,
            blocks,
            norm_final,
            head,
            action,
            rope,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    fn default_grid(cfg: &TransformerConfig) -> (usize, usize, usize) {
        let f = match cfg.objective {
            Objective::ActionOnly => 1,
            _ => cfg.latent_frames(),
        };
        (
            f,
            cfg.sample_height / cfg.patch_size,
            cfg.sample_width / cfg.patch_size,
        )
    }

    fn build_rope(
        cfg: &TransformerConfig,
        grid: (usize, usize, usize),
        device: &Device,
    ) -> Result<RopeTables> {
        let base = (
            cfg.sample_height / cfg.patch_size,
            cfg.sample_width / cfg.patch_size,
        );
        RopeTables::new(cfg.attention_head_dim, grid, cfg.rope_grid, base, device)
    }

    /// RoPE tables for latent `frames x height x width` (in latent pixels) in the configured grid
    /// mode; build once per resolution and pass via [`DitInputs::rope`].
    pub fn rope_tables(&self, frames: usize, height: usize, width: usize) -> Result<RopeTables> {
        let p = self.cfg.patch_size;
        Self::build_rope(&self.cfg, (frames, height / p, width / p), &self.device)
    }

    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn check_input(name: &str, t: &Tensor, want: &[Option<usize>]) -> Result<()> {
        let ok = t.rank() == want.len()
            && t.dims()
                .iter()
                .zip(want)
                .all(|(&d, w)| w.is_none_or(|w| w == d));
        if ok {
            return Ok(());
        }
        let exp: Vec<String> = want
            .iter()
            .map(|w| w.map_or("*".to_string(), |w| w.to_string()))
            .collect();
        Err(Error::msg(format!(
            "transformer input `{name}`: expected shape [{}], got {:?}",
            exp.join(", "),
            t.dims()
        )))
    }

    /// One denoiser call: returns the video and action v-predictions.
    pub fn forward(&self, inp: &DitInputs) -> Result<DitOutput> {
        let cfg = &self.cfg;
        let dt = self.dtype;
        let x = inp.hidden_states;
        Self::check_input("hidden_states", x, &[None; 5])?;
        let (b, mut f, _, hh, ww) = x.dims5()?;
        let mut x = match inp.image_latents {
            Some(img) => {
                Self::check_input(
                    "image_latents",
                    img,
                    &[Some(b), Some(f), None, Some(hh), Some(ww)],
                )?;
                Tensor::cat(&[&x.to_dtype(dt)?, &img.to_dtype(dt)?], 2)?
            }
            None => x.to_dtype(dt)?,
        };
        Self::check_input(
            "hidden_states (+ image_latents)",
            &x,
            &[Some(b), Some(f), Some(cfg.in_channels), Some(hh), Some(ww)],
        )?;
        let p = cfg.patch_size;
        if !hh.is_multiple_of(p) || !ww.is_multiple_of(p) {
            return Err(Error::msg(format!(
                "transformer input: latent height/width {hh}x{ww} must be multiples of patch_size {p}"
            )));
        }
        if cfg.objective == Objective::ActionOnly && f > 1 {
            // Ablation: future-video tokens are dropped; only the observation frame remains.
            x = x.narrow(1, 0, 1)?;
            f = 1;
        }
        let enc = inp.encoder_hidden_states;
        Self::check_input(
            "encoder_hidden_states",
            enc,
            &[Some(b), None, Some(cfg.text_embed_dim)],
        )?;
        let l = enc.dim(1)?;
        Self::check_input("timestep", inp.timestep, &[Some(b)])?;
        let (gh, gw) = (hh / p, ww / p);
        let n = f * gh * gw;

        // 1. time embedding (diffusers `CogVideoXTransformer3DModel.forward`: `time_proj` then
        // `time_embedding`; sinusoid in f32, cast to the model dtype as diffusers does).
        let embed_time = |t: &Tensor| -> Result<Tensor> {
            let t_emb = timestep_embedding(
                t,
                cfg.inner_dim(),
                cfg.flip_sin_to_cos,
                cfg.freq_shift as f64,
            )?
            .to_dtype(dt)?;
            Ok(self
                .time_linear_2
                .forward(&silu(&self.time_linear_1.forward(&t_emb)?)?)?)
        };
        let temb = embed_time(inp.timestep)?;

        // 2. patch embedding: text first, then video (t, h, w) row-major.
        let txt = self.text_proj.forward(&enc.to_dtype(dt)?)?;
        // Conv2d with kernel = stride = p is a matmul over non-overlapping patches; tokens come
        // out in (f, y, x) order, features in the conv weight's (c, py, px) order.
        let c = cfg.in_channels;
        let patches = x
            .reshape(vec![b * f, c, gh, p, gw, p])?
            .permute(vec![0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((b * n, c * p * p))?;
        let mut vid = patches.matmul(&self.proj_w.t()?)?;
        if let Some(bias) = &self.proj_b {
            vid = vid.broadcast_add(bias)?;
        }
        let vid = vid.reshape((b, n, cfg.inner_dim()))?;
        let mut tv = Tensor::cat(&[&txt, &vid], 1)?;
        if let Some(pos) = &self.pos_embedding {
            if l != cfg.max_text_seq_length {
                return Err(Error::msg(format!(
                    "encoder_hidden_states: the positional embedding covers {} text tokens, got {l}",
                    cfg.max_text_seq_length
                )));
            }
            if gh != cfg.sample_height / p || gw != cfg.sample_width / p || l + n > pos.dim(1)? {
                return Err(Error::msg(format!(
                    "transformer input: latent grid {f}x{hh}x{ww} does not fit the positional embedding \
                     (built for {}x{}x{}; learned embeddings cannot change resolution)",
                    cfg.latent_frames(),
                    cfg.sample_height,
                    cfg.sample_width
                )));
            }
            tv = tv.broadcast_add(&pos.narrow(1, 0, l + n)?)?;
        }
        let e = tv.narrow(1, 0, l)?;
        let mut h = tv.narrow(1, l, n)?;

        // Action tokens after the video tokens (released `ImagePatchEmbeddingMixin_withact`).
        let k = match (&self.action, inp.actions) {
            (Some(am), Some(a)) => {
                Self::check_input(
                    "actions",
                    a,
                    &[Some(b), Some(cfg.num_action_tokens), Some(cfg.action_dim)],
                )?;
                let mut ae = am
                    .proj
                    .forward(&a.to_dtype(dt)?)?
                    .broadcast_add(&am.pos_embedding)?;
                if let Some(ids) = inp.robot_ids {
                    Self::check_input("robot_ids", ids, &[Some(b)])?;
                    let ids = ids.to_dtype(DType::U32)?;
                    let max = ids.max(0)?.to_scalar::<u32>()? as usize;
                    if max >= cfg.num_robot_ids {
                        return Err(Error::msg(format!(
                            "robot_ids: id {max} out of range (num_robot_ids = {})",
                            cfg.num_robot_ids
                        )));
                    }
                    ae = ae.broadcast_add(&am.robot_embedding.forward(&ids)?.unsqueeze(1)?)?;
                }
                h = Tensor::cat(&[&h, &ae], 1)?;
                cfg.num_action_tokens
            }
            (Some(_), None) => {
                return Err(Error::msg(
                    "transformer input `actions` is required: the model has action tokens",
                ))
            }
            (None, Some(_)) => {
                return Err(Error::msg(
                    "transformer input `actions` given but the model has no action tokens (num_action_tokens = 0)",
                ))
            }
            (None, None) => 0,
        };
        let lay = Layout {
            text: l,
            video: n,
            action: k,
        };
        // Asynchronous noising: the action tokens' own time embedding (same MLP).
        let action_temb = match inp.action_timestep {
            Some(_) if k == 0 => return Err(Error::msg(NO_ACTION_TOKENS_FOR_TIMESTEP)),
            Some(at) => {
                Self::check_input("action_timestep", at, &[Some(b)])?;
                Some(embed_time(at)?)
            }
            None => None,
        };

        // 3. RoPE tables: given, cached for the configured grid, or built for this grid.
        let built;
        let rope = if !cfg.use_rotary_positional_embeddings {
            None
        } else if let Some(r) = inp.rope {
            if r.len() < n {
                return Err(Error::msg(format!(
                    "rope tables cover {} video tokens, the input has {n}",
                    r.len()
                )));
            }
            Some(r)
        } else {
            match &self.rope {
                Some(r) if r.grid == (f, gh, gw) => Some(r),
                _ => {
                    built = Self::build_rope(cfg, (f, gh, gw), &self.device)?;
                    Some(&built)
                }
            }
        };
        let mask = match (cfg.attention, k) {
            (AttentionMode::Causal, k) if k > 0 => Some(self.causal_mask(l + n, k)?),
            _ => None,
        };

        let mut e = e;
        for blk in &self.blocks {
            (h, e) = blk.forward(
                &h,
                &e,
                (&temb, action_temb.as_ref()),
                lay,
                rope,
                mask.as_ref(),
            )?;
        }
        let h = self.norm_final.forward(&h)?;

        // 4. output heads.
        let v = self.head.forward(&h.narrow(1, 0, n)?, &temb)?;
        let co = cfg.out_channels;
        let video = v
            .reshape(vec![b, f, gh, gw, co, p, p])?
            .permute(vec![0, 1, 4, 2, 5, 3, 6])?
            .reshape((b, f, co, hh, ww))?;
        let action = match &self.action {
            Some(am) => Some(
                am.head
                    .forward(&h.narrow(1, n, k)?, action_temb.as_ref().unwrap_or(&temb))?,
            ),
            None => None,
        };
        Ok(DitOutput { video, action })
    }

    /// Additive mask `[S, S]` (f32): text and video queries cannot see the `k` action keys.
    fn causal_mask(&self, tv: usize, k: usize) -> Result<Tensor> {
        let s = tv + k;
        let mut m = vec![0f32; s * s];
        for row in m.chunks_mut(s).take(tv) {
            for c in &mut row[tv..] {
                *c = f32::NEG_INFINITY;
            }
        }
        Ok(Tensor::from_vec(m, (s, s), &self.device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::load::expected_shapes;
    use candle_nn::{Init, VarMap};

    use crate::test_util::tiny_transformer as tiny;

    /// Random VarMap-backed model (every tensor random, so nothing hides behind zeros).
    fn build(cfg: &TransformerConfig) -> (Transformer, VarMap) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        // Register with a random init first so every parameter is non-trivial.
        for (name, shape) in expected_shapes(cfg) {
            vm.get(
                shape.as_slice(),
                &name,
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.3,
                },
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
        }
        (Transformer::new(cfg, vb).unwrap(), vm)
    }

    struct Io {
        x: Tensor,
        img: Tensor,
        txt: Tensor,
        t: Tensor,
        a: Tensor,
        ids: Tensor,
    }

    fn io(cfg: &TransformerConfig) -> Io {
        let d = Device::Cpu;
        let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &d).unwrap();
        Io {
            x: r(&[2, 3, 4, 8, 8]),
            img: r(&[2, 3, 4, 8, 8]),
            txt: r(&[2, cfg.max_text_seq_length, cfg.text_embed_dim]),
            t: Tensor::new(&[999f32, 10.0], &d).unwrap(),
            a: r(&[2, cfg.num_action_tokens, cfg.action_dim]),
            ids: Tensor::new(&[7u32, 1], &d).unwrap(),
        }
    }

    fn run(m: &Transformer, io: &Io, x: &Tensor, img: &Tensor, a: &Tensor) -> DitOutput {
        let mut inp = DitInputs::new(x, &io.txt, &io.t);
        inp.image_latents = Some(img);
        inp.actions = Some(a);
        inp.robot_ids = Some(&io.ids);
        m.forward(&inp).unwrap()
    }

    use crate::test_util::max_abs_diff as diff;

    #[test]
    fn expected_shapes_match_what_new_reads() {
        for k in [0, 6] {
            let cfg = tiny(k);
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            Transformer::new(&cfg, vb).unwrap();
            let got: std::collections::BTreeMap<String, Vec<usize>> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.dims().to_vec()))
                .collect();
            assert_eq!(got, expected_shapes(&cfg));
        }
    }

    #[test]
    fn outputs_have_documented_shapes_and_bidirectional_sees_actions() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        assert_eq!(o.video.dims(), &[2, 3, 4, 8, 8]);
        assert_eq!(o.action.as_ref().unwrap().dims(), &[2, 6, 7]);
        let a2 = (&io.a * 2.0).unwrap();
        let o2 = run(&m, &io, &io.x, &io.img, &a2);
        assert!(
            diff(&o.video, &o2.video) > 1e-4,
            "video must depend on actions"
        );
    }

    #[test]
    fn causal_attention_hides_actions_from_text_and_video() {
        let mut cfg = tiny(6);
        cfg.attention = AttentionMode::Causal;
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let a2 = (&io.a * 2.0).unwrap();
        let o2 = run(&m, &io, &io.x, &io.img, &a2);
        assert!(diff(&o.video, &o2.video) < 1e-6, "video saw the actions");
        assert!(diff(o.action.as_ref().unwrap(), o2.action.as_ref().unwrap()) > 1e-4);
        // Actions still see video.
        let x2 = (&io.x * 2.0).unwrap();
        let o3 = run(&m, &io, &x2, &io.img, &io.a);
        assert!(diff(o.action.as_ref().unwrap(), o3.action.as_ref().unwrap()) > 1e-4);
    }

    #[test]
    fn action_only_drops_future_frames() {
        let mut cfg = tiny(6);
        cfg.objective = Objective::ActionOnly;
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        assert_eq!(o.video.dims(), &[2, 1, 4, 8, 8]);
        // Same as the joint model on the observation frame alone.
        let mut joint = cfg.clone();
        joint.objective = Objective::Joint;
        let j = Transformer::new(
            &joint,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x0 = io.x.narrow(1, 0, 1).unwrap();
        let i0 = io.img.narrow(1, 0, 1).unwrap();
        let oj = run(&j, &io, &x0, &i0, &io.a);
        assert!(diff(&o.video, &oj.video) < 1e-6);
        assert!(diff(o.action.as_ref().unwrap(), oj.action.as_ref().unwrap()) < 1e-6);
        // Future frames have no influence.
        let x2 = Tensor::cat(&[&x0, &(io.x.narrow(1, 1, 2).unwrap() * 5.0).unwrap()], 1).unwrap();
        let o2 = run(&m, &io, &x2, &io.img, &io.a);
        assert!(diff(o.action.as_ref().unwrap(), o2.action.as_ref().unwrap()) < 1e-6);
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("actions"), "{e}");
        inp.actions = Some(&io.txt);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("[2, 6, 7]"), "{e}");
        inp.actions = Some(&io.a);
        let bad = Tensor::new(&[100u32, 0], &Device::Cpu).unwrap();
        inp.robot_ids = Some(&bad);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("robot_ids") && e.contains("100"), "{e}");
    }

    /// `run` with the action tokens on their own timestep (async noising).
    fn run_async(m: &Transformer, io: &Io, ta: &Tensor) -> DitOutput {
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.actions = Some(&io.a);
        inp.robot_ids = Some(&io.ids);
        inp.action_timestep = Some(ta);
        m.forward(&inp).unwrap()
    }

    #[test]
    fn action_timestep_equal_to_timestep_is_the_shared_path() {
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &io.t);
        assert_eq!(diff(&o.video, &oa.video), 0.0);
        assert_eq!(
            diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()),
            0.0
        );
    }

    #[test]
    fn action_timestep_drives_only_the_action_tokens() {
        let ta = Tensor::new(&[3f32, 700.0], &Device::Cpu).unwrap();
        // Bidirectional: the action modulation and head change the actions directly and the
        // video only through attention to the action tokens.
        let cfg = tiny(6);
        let (m, _vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &ta);
        assert!(diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()) > 1e-4);
        assert!(diff(&o.video, &oa.video) > 1e-4);
        // Causal: text/video never attend to action keys, so the video is exactly unchanged.
        let mut cfg = tiny(6);
        cfg.attention = AttentionMode::Causal;
        let (m, _vm) = build(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let oa = run_async(&m, &io, &ta);
        assert_eq!(
            diff(&o.video, &oa.video),
            0.0,
            "video saw the action timestep"
        );
        assert!(diff(o.action.as_ref().unwrap(), oa.action.as_ref().unwrap()) > 1e-4);
        // Bad shape / no action tokens are errors.
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.actions = Some(&io.a);
        let one = Tensor::new(&[3f32], &Device::Cpu).unwrap();
        inp.action_timestep = Some(&one);
        let e = m.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("action_timestep"), "{e}");
        let (m0, _vm0) = build(&tiny(0));
        let mut inp = DitInputs::new(&io.x, &io.txt, &io.t);
        inp.image_latents = Some(&io.img);
        inp.action_timestep = Some(&ta);
        let e = m0.forward(&inp).unwrap_err().to_string();
        assert!(e.contains("action_timestep"), "{e}");
    }

    /// One `TimestepSync::Async` training step through `TrainingObjective::step` and the
    /// pipeline's `DitDenoiser` (which passes the action timestep): finite loss and gradients,
    /// including the shared adaLN linear and the action head's.
    #[test]
    fn async_training_step_has_finite_loss_and_grads() {
        use crate::diffusion::{NoiseSource, TimestepSync, TrainingObjective};
        let cfg = tiny(6);
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let one = |t: &Tensor| t.narrow(0, 0, 1).unwrap();
        let mut den = crate::pipeline::DitDenoiser::new(
            &m,
            &one(&io.txt),
            &one(&io.img),
            &one(&io.ids),
            None,
            None,
        )
        .unwrap();
        let mut obj =
            TrainingObjective::from_config(&crate::config::DiffusionSection::default()).unwrap();
        obj.sync = TimestepSync::Async;
        let mut noise = NoiseSource::seeded(7);
        let (l, nb) = obj
            .step(&mut den, &one(&io.x), &one(&io.a), &mut noise)
            .unwrap();
        assert_ne!(
            nb.video_timesteps, nb.action_timesteps,
            "seed 7 draws equal t"
        );
        let total = l.total.to_scalar::<f32>().unwrap();
        assert!(total.is_finite() && total > 0.0, "loss {total}");
        let g = l.total.backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in [
            "transformer_blocks.0.norm1.linear.weight",
            "transformer_blocks.1.norm2.linear.weight",
            "action_norm_out.linear.weight",
            "time_embedding.linear_1.weight",
        ] {
            let gr = g
                .get(data[name].as_tensor())
                .unwrap_or_else(|| panic!("no grad for {name}"));
            let s = gr
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s.is_finite() && s > 0.0, "{name}: grad |sum| {s}");
        }
    }

    #[test]
    fn gradients_flow_through_every_op() {
        let cfg = tiny(6);
        let (m, vm) = build(&cfg);
        let io = io(&cfg);
        let o = run(&m, &io, &io.x, &io.img, &io.a);
        let loss = (o.video.sqr().unwrap().mean_all().unwrap()
            + o.action.unwrap().sqr().unwrap().mean_all().unwrap())
        .unwrap();
        let g = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in [
            "transformer_blocks.0.attn1.norm_q.weight",
            "action_robotid_embedding.weight",
            "patch_embed.pos_embedding",
            "transformer_blocks.1.norm1.linear.weight",
        ] {
            assert!(
                g.get(data[name].as_tensor()).is_some(),
                "no grad for {name}"
            );
        }
    }
}
