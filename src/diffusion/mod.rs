//! Diffusion: the zero-SNR v-prediction schedule, the schedulers (`ddim` = diffusers
//! `CogVideoXDDIMScheduler`, `dpmpp2m-sde` = the released `VPSDEDPMPP2MSampler_withact`), the
//! one denoising loop that drives them with classifier-free guidance, and the training
//! objective. The loop drives any [`Denoiser`] (the DiT, or a replay of recorded outputs in
//! tests) and updates video latents and actions jointly.
//!
//! Files: `kinds` (the config's closed name sets), `schedule` (ᾱ table), `guidance`,
//! `scheduler` (the trait), `ddim` and `dpmpp` (one scheduler each: plan + step), `model` (the
//! network interface), `denoise` (the loop), `sampler` (builds the configured one), `noise`,
//! `loss`.

pub mod ddim;
pub mod denoise;
pub mod dpmpp;
pub mod guidance;
pub mod kinds;
pub mod loss;
pub mod model;
pub mod noise;
pub mod sampler;
pub mod schedule;
pub mod scheduler;

pub use ddim::Ddim;
pub use denoise::{denoise, denoise_async, SampleOutput, SampleShape, Sampler, StepTrace};
pub use dpmpp::DpmPp2mSde;
pub use guidance::Guidance;
pub use kinds::{BetaSchedule, CfgMode, PredictionType, SamplerKind};
pub use loss::{LossOutput, NoisedBatch, TimestepSampling, TimestepSync, TrainingObjective};
pub use model::{Branches, Denoiser, ModelInput, Prediction};
pub use noise::{NoiseSource, Quantize, Rng};
pub use sampler::{build_sampler, SamplerOverrides};
pub use schedule::NoiseSchedule;
pub use scheduler::{Plan, PlanStep, Scheduler, StepInput, StepOutput};
