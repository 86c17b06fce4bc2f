//! Output heads: `norm_out` (`AdaLayerNorm`) + `proj_out`, then the unpatchify of
//! `CogVideoXTransformer3DModel.forward` step 5; the action head has the same shape
//! (`action_norm_out` + `action_proj_out`, released `FinalLayerMixin_withact`).

use super::config::TransformerConfig;
use super::norm::AdaLayerNorm;
use crate::Result;
use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};

#[derive(Debug, Clone)]
pub struct OutputHead {
    norm: AdaLayerNorm,
    proj: Linear,
}

impl OutputHead {
    /// The norm and the projection are sibling keys (`norm_out.*`, `proj_out.*`).
    pub fn new(
        cfg: &TransformerConfig,
        out_dim: usize,
        vb_norm: VarBuilder,
        vb_proj: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            norm: AdaLayerNorm::new(cfg, vb_norm)?,
            proj: candle_nn::linear(cfg.inner_dim(), out_dim, vb_proj)?,
        })
    }

    /// Tokens `[B, T, D]` -> `[B, T, out_dim]`.
    pub fn forward(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        Ok(self.proj.forward(&self.norm.forward(x, temb)?)?)
    }
}

/// Video tokens `[B, F*h*w, p*p*C]` (channel index `c*p*p + py*p + px`) -> `[B, F, C, h*p, w*p]`.
pub fn unpatchify(v: &Tensor, grid: (usize, usize, usize), p: usize) -> Result<Tensor> {
    let (b, _, d) = v.dims3()?;
    let (f, gh, gw) = grid;
    let co = d / (p * p);
    Ok(v.reshape(vec![b, f, gh, gw, co, p, p])?
        .permute(vec![0, 1, 4, 2, 5, 3, 6])?
        .reshape((b, f, co, gh * p, gw * p))?)
}
