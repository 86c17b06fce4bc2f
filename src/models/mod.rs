//! Model ports, one module per upstream component.
//!
//! - `transformer`: diffusers `CogVideoXTransformer3DModel` + the VideoVLA action modality.
//! - `vae`: diffusers `AutoencoderKLCogVideoX` (3D causal VAE).
//! - `t5`: transformers `T5EncoderModel` (v1.1) and its tokenizer.
//! - `synthetic`: all-zero checkpoints with a model's real names and shapes (benchmarks).

pub mod synthetic;
pub mod t5;
pub mod transformer;
pub mod vae;
