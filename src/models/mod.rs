//! Model ports, one module per upstream component.
//!
//! - `transformer`: diffusers `CogVideoXTransformer3DModel` + the VideoVLA action modality.
//! - `vae`: diffusers `AutoencoderKLCogVideoX` (3D causal VAE).
//! - `t5`: transformers `T5EncoderModel` (v1.1) and its tokenizer.

pub mod t5;
pub mod transformer;
pub mod vae;
