//! DDIM with v-prediction (diffusers `CogVideoXDDIMScheduler.step` + the `CogVideoXPipeline`
//! loop), applied to the video latents and the actions with the same coefficients.
//!
//! diffusers ignores `eta`; η = 0 (default) reproduces it exactly. η > 0 is an opt-in: the
//! standard DDIM variance σ = η·√((1−ᾱ_p)/(1−ᾱ_t)·(1−ᾱ_t/ᾱ_p)), one fresh draw per stream and
//! step (video, then actions).

use super::guidance::{combine, Guidance};
use super::noise::{NoiseSource, Quantize};
use super::sampler::{
    check_prediction, num, Branches, Denoiser, ModelInput, Plan, PlanStep, SampleOutput,
    SampleShape, Sampler, StepTrace,
};
use super::schedule::NoiseSchedule;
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
    eta: f64,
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
            eta,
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

    /// diffusers `step(v, t, x)` for step `i` without noise: (prev_sample, pred_original_sample).
    pub fn step(&self, i: usize, v: &Tensor, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = self
            .coeffs
            .get(i)
            .ok_or_else(|| Error::msg(format!("step {i} out of range 0..{}", self.coeffs.len())))?;
        // x0 = √ᾱ·x − √(1−ᾱ)·v, written as diffusers does (the v term subtracted).
        let x0 = (x.affine(c.x0_from_x, 0.0)? - v.affine(-c.x0_from_v, 0.0)?)?;
        let prev = (x.affine(c.prev_from_x, 0.0)? + x0.affine(c.prev_from_x0, 0.0)?)?;
        Ok((prev, x0))
    }

    fn guide(&self, v: &Tensor, scale: f64) -> Result<Tensor> {
        if self.guidance.guided() {
            combine(v, scale)
        } else {
            Ok(v.clone())
        }
    }
}

impl Sampler for Ddim {
    fn name(&self) -> &'static str {
        "ddim"
    }

    fn num_steps(&self) -> usize {
        self.timesteps.len()
    }

    fn guidance(&self) -> Guidance {
        self.guidance
    }

    fn plan(&self) -> Result<Plan> {
        let n = self.timesteps.len();
        let mut steps = Vec::with_capacity(n);
        for c in &self.coeffs {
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
        }
        let per = if self.eta > 0.0 { 2 } else { 0 };
        Ok(Plan {
            sampler: "ddim",
            steps,
            draws_per_step: vec![per; n],
        })
    }

    fn sample(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        trace: bool,
    ) -> Result<SampleOutput> {
        let dev = &shape.device;
        // diffusers: latents = randn · init_noise_sigma (1.0).
        let mut x = noise.draw(&shape.video, Quantize::None, dev, "initial video noise")?;
        let mut ax = noise.draw(&shape.actions, Quantize::None, dev, "initial action noise")?;
        let n = self.timesteps.len();
        let guided = self.guidance.guided();
        let mut steps = Vec::new();
        for (i, c) in self.coeffs.iter().enumerate() {
            let t = c.timestep;
            let p = model.predict_v(&ModelInput {
                video: &x,
                actions: &ax,
                video_timestep: t,
                action_timestep: t,
                branches: if guided {
                    Branches::UncondCond
                } else {
                    Branches::Cond
                },
            })?;
            check_prediction(&p, &x, &ax, guided)?;
            let scale = self.guidance.scale_at(t, n)?;
            // The pipeline guides v (noise_pred), then steps.
            let v = self.guide(&p.video, scale)?;
            let av = self.guide(&p.actions, scale)?;
            let (mut nx, x0) = self.step(i, &v, &x)?;
            let (mut nax, ax0) = self.step(i, &av, &ax)?;
            if c.noise > 0.0 {
                let z = noise.draw(&shape.video, Quantize::None, dev, "ddim video noise")?;
                let za = noise.draw(&shape.actions, Quantize::None, dev, "ddim action noise")?;
                nx = (nx + z.affine(c.noise, 0.0)?)?;
                nax = (nax + za.affine(c.noise, 0.0)?)?;
            }
            x = nx;
            ax = nax;
            if trace {
                steps.push(StepTrace {
                    step: i,
                    timestep: t,
                    cfg_scale: scale,
                    video: x.clone(),
                    actions: ax.clone(),
                    video_x0: x0,
                    action_x0: ax0,
                });
            }
        }
        Ok(SampleOutput {
            video: x,
            actions: ax,
            trace: steps,
        })
    }
}
