//! DDIM with v-prediction (diffusers `CogVideoXDDIMScheduler.step`), applied to the video
//! latents and the actions with the same coefficients. Guidance combines v itself, as
//! `CogVideoXPipeline` combines `noise_pred` before `step`.
//!
//! diffusers ignores `eta`; η = 0 (default) reproduces it exactly. η > 0 is an opt-in: the
//! standard DDIM variance σ = η·√((1−ᾱ_p)/(1−ᾱ_t)·(1−ᾱ_t/ᾱ_p)), one fresh draw per stream and
//! step (video, then actions).

use super::guidance::Guidance;
use super::kinds::SamplerKind;
use super::noise::Quantize;
use super::schedule::NoiseSchedule;
use super::scheduler::{draw, num, Plan, PlanStep, Scheduler, StepInput, StepOutput};
use crate::{Error, Result};
use candle_core::Tensor;

/// Per-step scalars, computed once in f64 (diffusers keeps ᾱ in float64).
#[derive(Debug, Clone, Copy)]
pub struct DdimCoefficients {
    pub timestep: usize,
    /// `t − T // N`; negative means "use final_alpha_cumprod".
    pub prev_timestep: i64,
    pub alpha_cumprod: f64,
    pub alpha_cumprod_prev: f64,
    /// x0 = `x0_from_x`·x + `x0_from_v`·v.
    pub x0_from_x: f64,
    pub x0_from_v: f64,
    /// prev = `prev_from_x`·x + `prev_from_x0`·x0 + `noise`·z.
    pub prev_from_x: f64,
    pub prev_from_x0: f64,
    pub noise: f64,
}

#[derive(Debug, Clone)]
pub struct Ddim {
    schedule: NoiseSchedule,
    timesteps: Vec<usize>,
    guidance: Guidance,
    coeffs: Vec<DdimCoefficients>,
}

impl Ddim {
    pub fn new(
        schedule: NoiseSchedule,
        steps: usize,
        guidance: Guidance,
        eta: f64,
    ) -> Result<Self> {
        if !(0.0..=1.0).contains(&eta) {
            return Err(Error::field("--eta", eta, "0..=1"));
        }
        let timesteps = schedule.trailing_timesteps(steps)?;
        let stride = (schedule.num_train_timesteps() / steps) as i64;
        let coeffs = timesteps
            .iter()
            .map(|&t| {
                let prev = t as i64 - stride;
                let a_t = schedule.alpha_cumprod_at(t as i64)?;
                let a_p = schedule.alpha_cumprod_at(prev)?;
                let var = (1.0 - a_p) / (1.0 - a_t) * (1.0 - a_t / a_p);
                let sigma = eta * var.max(0.0).sqrt();
                // η = 0: A = √((1−ᾱ_p)/(1−ᾱ_t)) exactly as diffusers writes it.
                let a = if eta == 0.0 {
                    ((1.0 - a_p) / (1.0 - a_t)).sqrt()
                } else {
                    (1.0 - a_p - sigma * sigma).max(0.0).sqrt() / (1.0 - a_t).sqrt()
                };
                Ok(DdimCoefficients {
                    timestep: t,
                    prev_timestep: prev,
                    alpha_cumprod: a_t,
                    alpha_cumprod_prev: a_p,
                    x0_from_x: a_t.sqrt(),
                    x0_from_v: -(1.0 - a_t).sqrt(),
                    prev_from_x: a,
                    prev_from_x0: a_p.sqrt() - a_t.sqrt() * a,
                    noise: sigma,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            schedule,
            timesteps,
            guidance,
            coeffs,
        })
    }

    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    pub fn coefficients(&self) -> &[DdimCoefficients] {
        &self.coeffs
    }

    pub fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn coefficient(&self, i: usize) -> Result<&DdimCoefficients> {
        self.coeffs
            .get(i)
            .ok_or_else(|| Error::msg(format!("step {i} out of range 0..{}", self.coeffs.len())))
    }

    /// The per-step table: t, ᾱ_t, ᾱ_prev, the x0 and prev coefficients and σ.
    pub fn plan(&self) -> Result<Plan> {
        let n = self.timesteps.len();
        let mut steps = Vec::with_capacity(n);
        let mut draws = Vec::with_capacity(n);
        for (i, c) in self.coeffs.iter().enumerate() {
            let mut m = serde_json::Map::new();
            m.insert("prev_timestep".into(), c.prev_timestep.into());
            m.insert("alpha_cumprod_prev".into(), num(c.alpha_cumprod_prev));
            m.insert("x0_from_x".into(), num(c.x0_from_x));
            m.insert("x0_from_v".into(), num(c.x0_from_v));
            m.insert("prev_from_x".into(), num(c.prev_from_x));
            m.insert("prev_from_x0".into(), num(c.prev_from_x0));
            m.insert("noise".into(), num(c.noise));
            steps.push(PlanStep {
                timestep: c.timestep,
                alpha_cumprod: c.alpha_cumprod,
                cfg_scale: self.guidance.scale_at(c.timestep, n)?,
                coefficients: m,
            });
            draws.push(2 * Scheduler::draws(self, i).len());
        }
        Ok(Plan {
            sampler: SamplerKind::Ddim,
            steps,
            draws_per_step: draws,
        })
    }

    /// diffusers `step(v, t, x)` for step `i` without noise: (prev_sample, pred_original_sample).
    pub fn step(&self, i: usize, v: &Tensor, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = self.coefficient(i)?;
        // x0 = √ᾱ·x − √(1−ᾱ)·v, written as diffusers does (the v term subtracted).
        let x0 = (x.affine(c.x0_from_x, 0.0)? - v.affine(-c.x0_from_v, 0.0)?)?;
        let prev = (x.affine(c.prev_from_x, 0.0)? + x0.affine(c.prev_from_x0, 0.0)?)?;
        Ok((prev, x0))
    }
}

/// η > 0 only: one draw per stream where σ > 0 (every step but the last, where ᾱ_prev = 1).
const ETA_DRAWS: &[[&str; 2]] = &[["ddim video noise", "ddim action noise"]];

impl Scheduler for Ddim {
    fn kind(&self) -> SamplerKind {
        SamplerKind::Ddim
    }

    fn num_steps(&self) -> usize {
        self.timesteps.len()
    }

    fn timestep(&self, i: usize) -> usize {
        self.timesteps[i]
    }

    fn guidance(&self) -> Guidance {
        self.guidance
    }

    /// diffusers: latents = randn · init_noise_sigma (1.0).
    fn initial_noise(&self) -> [Quantize; 2] {
        [Quantize::None, Quantize::None]
    }

    fn draws(&self, i: usize) -> &'static [[&'static str; 2]] {
        match self.coeffs.get(i) {
            Some(c) if c.noise > 0.0 => ETA_DRAWS,
            _ => &[],
        }
    }

    fn plan(&self) -> Result<Plan> {
        Ddim::plan(self)
    }

    fn guidance_operand(&self, _i: usize, v: &Tensor, _x: &Tensor) -> Result<Tensor> {
        Ok(v.clone())
    }

    fn step(&self, i: usize, input: StepInput) -> Result<StepOutput> {
        let (mut prev, x0) = Ddim::step(self, i, input.output, input.sample)?;
        let c = self.coefficient(i)?;
        if c.noise > 0.0 {
            prev = (prev + draw(input.noise, 0, i)?.affine(c.noise, 0.0)?)?;
        }
        Ok(StepOutput {
            prev_sample: prev,
            pred_original_sample: x0,
        })
    }
}
