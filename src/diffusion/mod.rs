//! Diffusion: the zero-SNR v-prediction schedule, the samplers (`ddim` = diffusers
//! `CogVideoXDDIMScheduler`, `dpmpp2m-sde` = the released `VPSDEDPMPP2MSampler_withact`) with
//! classifier-free guidance, and the training objective. Samplers drive any [`Denoiser`]
//! (the DiT, or a replay of recorded outputs in tests) and update video latents and actions
//! jointly.

pub mod ddim;
pub mod dpmpp;
pub mod guidance;
pub mod loss;
pub mod noise;
pub mod sampler;
pub mod schedule;

pub use ddim::Ddim;
pub use dpmpp::DpmPp2mSde;
pub use guidance::{CfgMode, Guidance};
pub use loss::{LossOutput, NoisedBatch, TimestepSampling, TimestepSync, TrainingObjective};
pub use noise::{NoiseSource, Quantize, Rng};
pub use sampler::{
    build_sampler, sample_async, Branches, Denoiser, ModelInput, Plan, PlanStep, Prediction,
    SampleOutput, SampleShape, Sampler, SamplerKind, SamplerOverrides, StepTrace,
};
pub use schedule::NoiseSchedule;
