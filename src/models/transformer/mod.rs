//! The VideoVLA diffusion transformer: diffusers `CogVideoXTransformer3DModel`
//! (`models/transformers/cogvideox_transformer_3d.py`) extended with action tokens as in the
//! released `dit_video_concat_withact.DiffusionTransformer_withact`.
//!
//! Sequence layout `[text (L) | video (F*h*w) | action (K)]`. Text and video follow diffusers;
//! the action tokens (`action_proj`, `action_pos_embedding`, `action_robotid_embedding`) share
//! the video adaLN modulation in every block, get no RoPE, and have their own output head.

//!
//! `model.rs` is the forward of the architecture diagram; each part it delegates to has its own
//! file: `embeddings.rs` (time embedding, `CogVideoXPatchEmbed`), `action.rs` (action tokens),
//! `block.rs` (`CogVideoXBlock`, attention mask; `checkpoint.rs` runs one under activation
//! checkpointing), `norm.rs`, `head.rs` (output heads,
//! unpatchify), `rope.rs` / `sincos.rs` (positional tables, cached per grid by `grid_cache.rs`).
//! `attention.rs` / `activation.rs` are the fused CPU kernels behind the switch in `fused.rs`,
//! all differentiable: `flash.rs` (attention), `fused_norm.rs` (LayerNorm, QK-norm + RoPE) and
//! `modulate.rs` (adaLN modulation, gated residuals).

pub mod action;
pub mod activation;
pub mod attention;
pub mod block;
pub mod checkpoint;
pub mod config;
pub mod embeddings;
pub mod flash;
pub mod fused;
pub mod fused_norm;
pub mod grid_cache;
pub mod head;
pub mod inputs;
pub mod keymap;
pub mod load;
pub mod lora;
pub mod model;
pub mod modulate;
pub mod norm;
pub mod rope;
pub mod sincos;
pub mod synthetic;

pub use checkpoint::GradSink;
pub use config::{AttentionMode, LoraConfig, Objective, RopeGrid, TransformerConfig};
pub use inputs::{DitInputs, DitOutput};
pub use load::{expected_shapes, load, LoadOptions};
pub use lora::LoraLinear;
pub use model::Transformer;
pub use rope::RopeTables;
