//! The VideoVLA diffusion transformer: diffusers `CogVideoXTransformer3DModel`
//! (`models/transformers/cogvideox_transformer_3d.py`) extended with action tokens as in the
//! released `dit_video_concat_withact.DiffusionTransformer_withact`.

pub mod config;

pub use config::{AttentionMode, Objective, RopeGrid, TransformerConfig};
