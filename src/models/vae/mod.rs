//! CogVideoX 3D causal VAE (diffusers `AutoencoderKLCogVideoX`, 0.42.1
//! `models/autoencoders/autoencoder_kl_cogvideox.py`).
//!
//! - `encode(video [B, 3, T, H, W] in [-1, 1]) -> DiagonalGaussian` (`[B, 16, (T-1)/4+1, H/8, W/8]`),
//!   `decode(z) -> video`; both batch frames exactly as upstream (`_encode`: 8 pixel frames per
//!   chunk, `_decode`: 2 latent frames per chunk, the first chunk taking the remainder) and carry
//!   each causal conv's last two input frames across chunks, so memory is bounded by one chunk
//!   and GroupNorm statistics are per chunk, as upstream.
//! - Optional spatial tiling ([`Tiling`], upstream `enable_tiling` overlap/blend).
//! - `scaling_factor` (0.7 for CogVideoX-5B / VideoVLA) is applied by callers, never inside
//!   ([`to_dit_latents`] / [`from_dit_latents`]).
//!
//! The CogVideoX VAE has no attention in its mid block; nothing to port there.

pub mod coders;
pub mod config;
pub mod conv;
pub(crate) mod conv_direct;
pub mod conv_train;
pub mod distribution;
pub mod latents;
pub mod layers;
pub mod model;
pub mod norm_train;

pub use coders::{Decoder3d, Encoder3d};
pub use config::VaeConfig;
pub use distribution::{gaussian_noise, DiagonalGaussian};
pub use latents::{from_dit_latents, to_dit_latents};
pub use layers::ConvCache;
pub use model::{
    frame_chunks, from_frame_major, to_frame_major, AutoencoderKLCogVideoX, Tiling, VaeParts,
    LATENT_FRAMES_BATCH, SAMPLE_FRAMES_BATCH,
};
