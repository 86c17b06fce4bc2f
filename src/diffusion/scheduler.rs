//! The scheduler trait each sampler file implements: a fixed plan (timesteps, ᾱ, CFG scales,
//! coefficients, noise draws) and the update of one stream at one step. Video latents and
//! actions are two streams updated with the same coefficients and their own noise. The loop
//! that calls the model, applies guidance and traces is written once, in `denoise.rs`.

use super::guidance::Guidance;
use super::kinds::SamplerKind;
use super::noise::Quantize;
use crate::Result;
use candle_core::Tensor;

/// One row of a sampler's schedule (what `videovla schedule` prints).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PlanStep {
    pub timestep: usize,
    pub alpha_cumprod: f64,
    pub cfg_scale: f64,
    /// Sampler-specific named coefficients (null where undefined, e.g. the first step's r;
    /// "inf"/"-inf" strings where non-finite).
    pub coefficients: serde_json::Map<String, serde_json::Value>,
}

/// The per-step table and the noise draws per step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Plan {
    pub sampler: SamplerKind,
    pub steps: Vec<PlanStep>,
    /// Draws after the initial video and action noise, per step (video and action draws
    /// alternate: see [`Scheduler::draws`]).
    pub draws_per_step: Vec<usize>,
}

/// One stream's update at one step.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    /// The stream's current sample x_t `[B, ..]`.
    pub sample: &'a Tensor,
    /// The guided model output in the scheduler's parametrisation
    /// ([`Scheduler::guidance_operand`] of each branch, then combined).
    pub output: &'a Tensor,
    /// This stream's `pred_original_sample` of the previous step (multistep solvers); `None` at
    /// the first step.
    pub prev_x0: Option<&'a Tensor>,
    /// This stream's draws for the step, one per entry of [`Scheduler::draws`].
    pub noise: &'a [Tensor],
}

/// diffusers' `SchedulerOutput` names.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub prev_sample: Tensor,
    pub pred_original_sample: Tensor,
}

/// A sampler's schedule and update rule. The guidance setting travels with it (its plan prints
/// the CFG scales); the loop applies it.
pub trait Scheduler {
    fn kind(&self) -> SamplerKind;
    fn num_steps(&self) -> usize;
    /// The DDPM timestep of step `i` (`i < num_steps()`), in sampling order.
    fn timestep(&self, i: usize) -> usize;
    fn guidance(&self) -> Guidance;
    /// How the initial (video, actions) noise is drawn.
    fn initial_noise(&self) -> [Quantize; 2];
    /// The (video, action) draw pairs step `i` makes, in order, named for errors.
    fn draws(&self, i: usize) -> &'static [[&'static str; 2]];
    /// The per-step table (timesteps in sampling order, ᾱ, CFG scale, coefficients).
    fn plan(&self) -> Result<Plan>;
    /// What classifier-free guidance combines at step `i`, per branch, from the model's
    /// v-prediction `v` (`[k·B, ..]`, k branches) and the stream's sample `x` (`[B, ..]`).
    fn guidance_operand(&self, i: usize, v: &Tensor, x: &Tensor) -> Result<Tensor>;
    /// The update of one stream at step `i`.
    fn step(&self, i: usize, input: StepInput) -> Result<StepOutput>;
}

/// A JSON number; non-finite values (λ = −∞ at the zero-SNR step, h = ∞, r = ∞) become the
/// strings "inf" / "-inf" / "nan" (JSON has no such numbers).
pub(crate) fn num(v: f64) -> serde_json::Value {
    match serde_json::Number::from_f64(v) {
        Some(n) => serde_json::Value::Number(n),
        None if v.is_nan() => "nan".into(),
        None if v > 0.0 => "inf".into(),
        None => "-inf".into(),
    }
}

/// The draw of a stream that step `i` asks for, or an error naming the missing one.
pub(crate) fn draw(noise: &[Tensor], k: usize, i: usize) -> Result<&Tensor> {
    noise.get(k).ok_or_else(|| {
        crate::Error::msg(format!(
            "step {i}: expected at least {} noise draws for the stream, found {}",
            k + 1,
            noise.len()
        ))
    })
}
