//! The action tokens of the released `DiffusionTransformer_withact`: their embedding
//! (`ImagePatchEmbeddingMixin_withact` `action_proj` plus `action_pos_embedding` and the
//! optional `action_robotid_embedding`). Their output head is an [`super::head::OutputHead`].

use super::config::TransformerConfig;
use super::inputs::check_shape;
use crate::{Error, Result};
use candle_core::{DType, Module, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder};

/// `action_proj`, `action_pos_embedding`, `action_robotid_embedding` (top-level keys).
#[derive(Debug, Clone)]
pub struct ActionEmbed {
    proj: Linear,
    pos_embedding: Tensor,
    robot_embedding: Embedding,
    num_action_tokens: usize,
    action_dim: usize,
    num_robot_ids: usize,
}

impl ActionEmbed {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        Ok(Self {
            proj: candle_nn::linear(cfg.action_dim, d, vb.pp("action_proj"))?,
            pos_embedding: vb.get((1, cfg.num_action_tokens, d), "action_pos_embedding")?,
            robot_embedding: candle_nn::embedding(
                cfg.num_robot_ids,
                d,
                vb.pp("action_robotid_embedding"),
            )?,
            num_action_tokens: cfg.num_action_tokens,
            action_dim: cfg.action_dim,
            num_robot_ids: cfg.num_robot_ids,
        })
    }

    /// Noisy actions `[B, K, action_dim]` (+ robot ids `[B]`) -> action tokens `[B, K, D]` in
    /// `dtype`; `b` is the batch of the video latents.
    pub fn forward(
        &self,
        actions: &Tensor,
        robot_ids: Option<&Tensor>,
        b: usize,
        dtype: DType,
    ) -> Result<Tensor> {
        let want = [Some(b), Some(self.num_action_tokens), Some(self.action_dim)];
        check_shape("actions", actions, &want)?;
        let ae = self
            .proj
            .forward(&actions.to_dtype(dtype)?)?
            .broadcast_add(&self.pos_embedding)?;
        let Some(ids) = robot_ids else {
            return Ok(ae);
        };
        check_shape("robot_ids", ids, &[Some(b)])?;
        let ids = ids.to_dtype(DType::U32)?;
        let max = ids.max(0)?.to_scalar::<u32>()? as usize;
        if max >= self.num_robot_ids {
            return Err(Error::msg(format!(
                "robot_ids: id {max} out of range (num_robot_ids = {})",
                self.num_robot_ids
            )));
        }
        Ok(ae.broadcast_add(&self.robot_embedding.forward(&ids)?.unsqueeze(1)?)?)
    }
}
