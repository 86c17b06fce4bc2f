//! The network interface the denoising loop (and the training objective) drives: a
//! v-prediction model with its conditioning bound, called on the noisy video latents and actions.

use crate::Result;
use candle_core::Tensor;

/// Which conditioning branches one model call evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branches {
    /// Conditional only: outputs have the inputs' batch B.
    Cond,
    /// Unconditional (zero text embedding) then conditional: outputs have batch 2B, the first B
    /// unconditional. Image latent, noisy actions and robot id are the same in both halves.
    UncondCond,
}

/// One model call's inputs. The timesteps are DDPM indices (the time-embedding input); video and
/// actions share one unless an async ablation denoises them separately.
#[derive(Debug, Clone, Copy)]
pub struct ModelInput<'a> {
    /// Noisy video latents `[B, F, C, H, W]`.
    pub video: &'a Tensor,
    /// Noisy actions `[B, K, action_dim]`.
    pub actions: &'a Tensor,
    pub video_timestep: usize,
    pub action_timestep: usize,
    pub branches: Branches,
}

/// v-predictions for both streams (f32), batch B or 2B per `Branches`.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub video: Tensor,
    pub actions: Tensor,
}

/// A v-prediction network with its conditioning bound (text, image latent, robot id).
/// The DiT implements it; tests implement it by replaying recorded outputs.
pub trait Denoiser {
    fn predict_v(&mut self, input: &ModelInput) -> Result<Prediction>;
}
