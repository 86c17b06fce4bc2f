//! The DiT's normalisation layers (diffusers `models/normalization.py`): an f32 LayerNorm,
//! `CogVideoXLayerNormZero` (the blocks' adaLN-zero) and `AdaLayerNorm` (the output heads).

use super::config::TransformerConfig;
use super::modulate::{modulate, GroupMod};
use crate::Result;
use candle_core::{DType, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

/// LayerNorm computed in f32 (the fused differentiable kernel on CPU, candle ops elsewhere).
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
        if super::fused::fused_enabled() && x.device().is_cpu() {
            // One differentiable pass (fused_norm.rs) instead of candle's op chain.
            let d = self.weight.elem_count();
            return Ok(super::fused_norm::norm_rope(
                &x,
                &self.weight,
                &self.bias,
                d,
                self.eps,
                None,
            )?);
        }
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

pub(crate) fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::silu(x)?)
}

/// One modulated stream of [`LayerNormZero::forward`]: normalised tokens and their gate
/// (one `[B, D]` row, or two with an action time embedding: video, then action tokens).
pub struct Modulated {
    pub normed: Tensor,
    pub gate: GroupMod,
}

/// `CogVideoXLayerNormZero`: SiLU -> Linear(time -> 6D) chunks
/// `[shift, scale, gate, enc_shift, enc_scale, enc_gate]`; one LayerNorm shared by both streams.
#[derive(Debug, Clone)]
pub struct LayerNormZero {
    linear: Linear,
    norm: LayerNorm32,
}

impl LayerNormZero {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        Ok(Self {
            linear: candle_nn::linear(cfg.time_embed_dim, 6 * d, vb.pp("linear"))?,
            norm: LayerNorm32::new(d, cfg.norm_eps, cfg.norm_elementwise_affine, vb.pp("norm"))?,
        })
    }

    /// Returns the (hidden, encoder) streams, normalised and modulated, with their gates.
    ///
    /// `action` = (action time embedding, video token count) for asynchronous noising: the
    /// `h` tokens after the first `n` (the action tokens) take shift/scale/gate from the same
    /// `linear` applied to the action embedding (no new parameters; per-group modulation of the
    /// "img" stream). None = diffusers `CogVideoXLayerNormZero.forward` exactly (one modulation
    /// for all `h` tokens).
    pub fn forward(
        &self,
        h: &Tensor,
        e: &Tensor,
        temb: &Tensor,
        action: Option<(&Tensor, usize)>,
    ) -> Result<(Modulated, Modulated)> {
        let m = self.linear.forward(&silu(temb)?)?.chunk(6, 1)?;
        let one = GroupMod::single;
        let (shift, scale, gate) = match action {
            None => (one(&m[0])?, one(&m[1])?, one(&m[2])?),
            Some((atemb, n)) => {
                let ma = self.linear.forward(&silu(atemb)?)?.chunk(6, 1)?;
                let two = |i: usize| GroupMod::split(&m[i], &ma[i], n);
                (two(0)?, two(1)?, two(2)?)
            }
        };
        // LayerNorm is per token, so one norm then per-group modulation is exact.
        let hidden = Modulated {
            normed: modulate(&self.norm.forward(h)?, &shift, &scale)?,
            gate,
        };
        let encoder = Modulated {
            normed: modulate(&self.norm.forward(e)?, &one(&m[3])?, &one(&m[4])?)?,
            gate: one(&m[5])?,
        };
        Ok((hidden, encoder))
    }
}

/// `AdaLayerNorm(chunk_dim=1)`: SiLU -> Linear(time -> 2D) chunks `[shift, scale]`, then the
/// modulated LayerNorm (`norm_out`, `action_norm_out`).
#[derive(Debug, Clone)]
pub struct AdaLayerNorm {
    linear: Linear,
    norm: LayerNorm32,
}

impl AdaLayerNorm {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        Ok(Self {
            linear: candle_nn::linear(cfg.time_embed_dim, 2 * d, vb.pp("linear"))?,
            norm: LayerNorm32::new(
                d,
                cfg.final_norm_eps(),
                cfg.norm_elementwise_affine,
                vb.pp("norm"),
            )?,
        })
    }

    pub fn forward(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        let m = self.linear.forward(&silu(temb)?)?.chunk(2, 1)?;
        let one = GroupMod::single;
        modulate(&self.norm.forward(x)?, &one(&m[0])?, &one(&m[1])?)
    }
}
