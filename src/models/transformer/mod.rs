//! The VideoVLA diffusion transformer: diffusers `CogVideoXTransformer3DModel`
//! (`models/transformers/cogvideox_transformer_3d.py`) extended with action tokens as in the
//! released `dit_video_concat_withact.DiffusionTransformer_withact`.
//!
//! Sequence layout `[text (L) | video (F*h*w) | action (K)]`. Text and video follow diffusers;
//! the action tokens (`action_proj`, `action_pos_embedding`, `action_robotid_embedding`) share
//! the video adaLN modulation in every block, get no RoPE, and have their own output head.

pub mod activation;
pub mod attention;
pub mod config;
pub mod keymap;
pub mod load;
pub mod lora;
pub mod model;
pub mod rope;
pub mod sincos;
pub mod synthetic;

pub use config::{AttentionMode, Objective, RopeGrid, TransformerConfig};
pub use load::{expected_shapes, load, LoadOptions};
pub use lora::{LoraConfig, LoraLinear};
pub use model::{DitInputs, DitOutput, Transformer};
pub use rope::RopeTables;
