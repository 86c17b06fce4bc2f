//! CogVideoX 3D causal VAE (diffusers `AutoencoderKLCogVideoX`).
