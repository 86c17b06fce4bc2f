//! The model abstraction the samplers drive, and the sampler trait shared by `ddim` and
//! `dpmpp2m-sde`. Every sampler updates the video latents and the actions jointly, with the
//! same per-step coefficients and independent noise streams.

use super::guidance::{CfgMode, Guidance};
use super::noise::NoiseSource;
use super::schedule::NoiseSchedule;
use crate::config::DiffusionSection;
use crate::{Error, Result};
use candle_core::{Device, Tensor};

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

/// Shapes and device of one sampling run.
#[derive(Debug, Clone)]
pub struct SampleShape {
    pub video: Vec<usize>,
    pub actions: Vec<usize>,
    pub device: Device,
}

/// The state after one step (for tests and debugging).
#[derive(Debug, Clone)]
pub struct StepTrace {
    pub step: usize,
    pub timestep: usize,
    pub cfg_scale: f64,
    pub video: Tensor,
    pub actions: Tensor,
    /// Guided x0 predictions at this step.
    pub video_x0: Tensor,
    pub action_x0: Tensor,
}

#[derive(Debug, Clone)]
pub struct SampleOutput {
    pub video: Tensor,
    pub actions: Tensor,
    /// Filled when tracing was requested.
    pub trace: Vec<StepTrace>,
}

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

/// Which initial/per-step draws a sampler makes, in order (for injecting noise).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Plan {
    pub sampler: &'static str,
    pub steps: Vec<PlanStep>,
    /// Draw order, e.g. ["video init", "action init (bf16)", "step 0 video", ...] (count only
    /// per step, to keep it short: `draws_per_step[i]`).
    pub draws_per_step: Vec<usize>,
}

/// A sampler: a fixed schedule plus the update rule.
pub trait Sampler {
    fn name(&self) -> &'static str;
    fn num_steps(&self) -> usize;
    fn guidance(&self) -> Guidance;
    /// The per-step table (timesteps in sampling order, ᾱ, CFG scale, coefficients).
    fn plan(&self) -> Result<Plan>;
    /// Runs the whole loop from noise drawn from `noise` (initial video, then initial actions,
    /// then the per-step draws of `plan().draws_per_step`).
    fn sample(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        trace: bool,
    ) -> Result<SampleOutput>;
}

/// The samplers `--sampler` accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SamplerKind {
    Ddim,
    DpmPp2mSde,
}

impl std::str::FromStr for SamplerKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "ddim" => Ok(Self::Ddim),
            "dpmpp2m-sde" => Ok(Self::DpmPp2mSde),
            o => Err(Error::field(
                "diffusion.sampler",
                o,
                "\"ddim\" or \"dpmpp2m-sde\"",
            )),
        }
    }
}

/// Options that override the config's diffusion section (CLI flags).
#[derive(Debug, Clone, Default)]
pub struct SamplerOverrides {
    pub sampler: Option<SamplerKind>,
    pub steps: Option<usize>,
    pub cfg_scale: Option<f64>,
    pub cfg: Option<CfgMode>,
    pub eta: Option<f64>,
}

/// Builds the configured sampler (`diffusion.sampler`, steps, CFG) with CLI overrides.
pub fn build_sampler(d: &DiffusionSection, o: &SamplerOverrides) -> Result<Box<dyn Sampler>> {
    let schedule = NoiseSchedule::from_config(d)?;
    let kind = match o.sampler {
        Some(k) => k,
        None => d.sampler.parse()?,
    };
    let steps = o.steps.unwrap_or(d.num_inference_steps);
    let guidance = Guidance {
        mode: match o.cfg {
            Some(m) => m,
            None => d.cfg.parse()?,
        },
        scale: o.cfg_scale.unwrap_or(d.cfg_scale),
        exp: d.cfg_exp,
    };
    if guidance.mode == CfgMode::None && o.cfg_scale.is_some() {
        tracing::warn!("--cfg-scale is ignored with --cfg none");
    }
    Ok(match kind {
        SamplerKind::Ddim => Box::new(super::ddim::Ddim::new(
            schedule,
            steps,
            guidance,
            o.eta.unwrap_or(0.0),
        )?),
        SamplerKind::DpmPp2mSde => {
            if o.eta.is_some_and(|e| e != 0.0) {
                return Err(Error::msg(
                    "--eta applies to the ddim sampler only (dpmpp2m-sde is stochastic by construction)",
                ));
            }
            Box::new(super::dpmpp::DpmPp2mSde::new(
                &schedule,
                d.snr_shift_scale,
                steps,
                guidance,
            )?)
        }
    })
}

/// Checks a model output against the expected batch and trailing shape.
pub(crate) fn check_prediction(
    p: &Prediction,
    video: &Tensor,
    actions: &Tensor,
    guided: bool,
) -> Result<()> {
    let k = if guided { 2 } else { 1 };
    for (name, out, inp) in [("video", &p.video, video), ("actions", &p.actions, actions)] {
        let mut want = inp.dims().to_vec();
        want[0] *= k;
        if out.dims() != want.as_slice() {
            return Err(Error::msg(format!(
                "denoiser {name} output: expected shape {want:?} ({} branch{}), found {:?}",
                k,
                if guided { "es" } else { "" },
                out.dims()
            )));
        }
    }
    Ok(())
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

/// Video stream denoised with the actions frozen at their initial noise (action timestep T−1).
struct VideoPhase<'a> {
    inner: &'a mut dyn Denoiser,
    actions: Tensor,
    action_timestep: usize,
}

impl Denoiser for VideoPhase<'_> {
    fn predict_v(&mut self, i: &ModelInput) -> Result<Prediction> {
        self.inner.predict_v(&ModelInput {
            actions: &self.actions,
            action_timestep: self.action_timestep,
            ..*i
        })
    }
}

/// Action stream denoised with the video fixed to the clean result (video timestep 0).
struct ActionPhase<'a> {
    inner: &'a mut dyn Denoiser,
    video: Tensor,
}

impl Denoiser for ActionPhase<'_> {
    fn predict_v(&mut self, i: &ModelInput) -> Result<Prediction> {
        self.inner.predict_v(&ModelInput {
            video: &self.video,
            video_timestep: 0,
            ..*i
        })
    }
}

/// Async inference ablation: denoise the video first (actions held at pure noise, action
/// timestep `num_train_timesteps − 1`), then the actions conditioned on the clean video (video
/// timestep 0). Needs a model trained with independent timesteps (`TimestepSync::Async`).
/// Each phase is a full run of `sampler` with its own draws from `noise` (video phase first);
/// the other stream's trajectory of each phase is discarded.
pub fn sample_async(
    sampler: &dyn Sampler,
    model: &mut dyn Denoiser,
    shape: &SampleShape,
    noise: &mut NoiseSource,
    num_train_timesteps: usize,
    trace: bool,
) -> Result<SampleOutput> {
    let init_actions = noise.draw(
        &shape.actions,
        super::noise::Quantize::None,
        &shape.device,
        "async: frozen action noise",
    )?;
    let video = {
        let mut m = VideoPhase {
            inner: model,
            actions: init_actions,
            action_timestep: num_train_timesteps - 1,
        };
        sampler.sample(&mut m, shape, noise, trace)?
    };
    let mut m = ActionPhase {
        inner: model,
        video: video.video.clone(),
    };
    let actions = sampler.sample(&mut m, shape, noise, trace)?;
    let mut tr = video.trace;
    tr.extend(actions.trace);
    Ok(SampleOutput {
        video: video.video,
        actions: actions.actions,
        trace: tr,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    /// v = 0 for both streams; records the (video, action) timesteps of each call.
    struct Zero(Vec<(usize, usize, f32)>);

    impl Denoiser for Zero {
        fn predict_v(&mut self, i: &ModelInput) -> Result<Prediction> {
            let k = if i.branches == Branches::UncondCond {
                2
            } else {
                1
            };
            let first: f32 = i.actions.flatten_all()?.get(0)?.to_scalar()?;
            self.0.push((i.video_timestep, i.action_timestep, first));
            let z = |t: &Tensor| -> Result<Tensor> {
                let mut d = t.dims().to_vec();
                d[0] *= k;
                Ok(Tensor::zeros(d, DType::F32, t.device())?)
            };
            Ok(Prediction {
                video: z(i.video)?,
                actions: z(i.actions)?,
            })
        }
    }

    fn shape() -> SampleShape {
        SampleShape {
            video: vec![1, 2, 3, 2, 2],
            actions: vec![1, 6, 7],
            device: Device::Cpu,
        }
    }

    #[test]
    fn cfg_none_makes_one_branch_calls_and_seeded_runs_repeat() {
        let d = DiffusionSection::default();
        for kind in [SamplerKind::Ddim, SamplerKind::DpmPp2mSde] {
            let o = SamplerOverrides {
                sampler: Some(kind),
                steps: Some(5),
                cfg: Some(CfgMode::None),
                ..Default::default()
            };
            let s = build_sampler(&d, &o).unwrap();
            let mut m = Zero(vec![]);
            let a = s
                .sample(&mut m, &shape(), &mut NoiseSource::seeded(3), false)
                .unwrap();
            assert_eq!(m.0.len(), 5);
            let b = s
                .sample(&mut m, &shape(), &mut NoiseSource::seeded(3), false)
                .unwrap();
            let diff: f32 = (a.video - b.video)
                .unwrap()
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap();
            assert_eq!(diff, 0.0, "{kind:?}: same seed, same result");
        }
    }

    #[test]
    fn async_inference_freezes_then_conditions() {
        let d = DiffusionSection::default();
        let o = SamplerOverrides {
            sampler: Some(SamplerKind::Ddim),
            steps: Some(3),
            ..Default::default()
        };
        let s = build_sampler(&d, &o).unwrap();
        let mut m = Zero(vec![]);
        sample_async(
            s.as_ref(),
            &mut m,
            &shape(),
            &mut NoiseSource::seeded(1),
            1000,
            false,
        )
        .unwrap();
        let ts: Vec<(usize, usize)> = m.0.iter().map(|c| (c.0, c.1)).collect();
        assert_eq!(
            ts,
            vec![
                (999, 999),
                (666, 999),
                (332, 999),
                (0, 999),
                (0, 666),
                (0, 332)
            ]
        );
        // The video phase sees the same frozen action noise every step.
        assert!(m.0[..3].iter().all(|c| c.2 == m.0[0].2));
    }

    #[test]
    fn bad_denoiser_output_shape_is_an_error() {
        struct Bad;
        impl Denoiser for Bad {
            fn predict_v(&mut self, i: &ModelInput) -> Result<Prediction> {
                Ok(Prediction {
                    video: i.video.clone(),
                    actions: i.actions.clone(),
                })
            }
        }
        let s = build_sampler(&DiffusionSection::default(), &SamplerOverrides::default()).unwrap();
        let e = s
            .sample(&mut Bad, &shape(), &mut NoiseSource::seeded(0), false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected shape"), "{e}");
    }
}
