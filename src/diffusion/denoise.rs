//! The denoising loop, written once for every scheduler: draw the initial noise, then per step
//! call the model (both CFG branches in one batch), combine the branches, draw the step's noise
//! and let the scheduler update the video latents and the actions. The async ablation runs the
//! same loop twice, once per stream. Mirrors `CogVideoXPipeline.__call__`'s loop and the
//! release's `VideoDDIMSampler.__call__` / `sampler_step` order.

use super::guidance::combine;
use super::model::{Branches, Denoiser, ModelInput, Prediction};
use super::noise::{NoiseSource, Quantize};
use super::scheduler::{Scheduler, StepInput};
use crate::{Error, Result};
use candle_core::{Device, Tensor};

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

/// A scheduler driven by the loop: what `build_sampler` returns. Every [`Scheduler`] is one.
pub trait Sampler: Scheduler {
    /// The whole run from noise drawn from `noise` (initial video, then initial actions, then
    /// the per-step draws of `plan().draws_per_step`).
    fn sample(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        trace: bool,
    ) -> Result<SampleOutput>;

    /// The async inference ablation ([`denoise_async`]).
    fn sample_async(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        num_train_timesteps: usize,
        trace: bool,
    ) -> Result<SampleOutput>;
}

impl<S: Scheduler> Sampler for S {
    fn sample(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        trace: bool,
    ) -> Result<SampleOutput> {
        denoise(self, model, shape, noise, trace)
    }

    fn sample_async(
        &self,
        model: &mut dyn Denoiser,
        shape: &SampleShape,
        noise: &mut NoiseSource,
        num_train_timesteps: usize,
        trace: bool,
    ) -> Result<SampleOutput> {
        denoise_async(self, model, shape, noise, num_train_timesteps, trace)
    }
}

/// Which stream a run of the loop denoises, and what the model sees of the other one. Both
/// streams are always stepped (and draw their noise); a phase only replaces one model input.
#[derive(Debug, Clone, Copy)]
enum Phase<'a> {
    /// Video and actions together, one timestep (the release, diffusers).
    Joint,
    /// The model sees `actions` frozen at `action_timestep` instead of the action stream.
    Video {
        actions: &'a Tensor,
        action_timestep: usize,
    },
    /// The model sees the clean `video` at timestep 0 instead of the video stream.
    Actions { video: &'a Tensor },
}

/// Joint denoising of video latents and actions with `scheduler` (one model call per step).
pub fn denoise(
    scheduler: &dyn Scheduler,
    model: &mut dyn Denoiser,
    shape: &SampleShape,
    noise: &mut NoiseSource,
    trace: bool,
) -> Result<SampleOutput> {
    run(scheduler, model, shape, noise, trace, Phase::Joint)
}

/// Async inference ablation: denoise the video first (actions held at pure noise, action
/// timestep `num_train_timesteps − 1`), then the actions conditioned on the clean video (video
/// timestep 0). Needs a model trained with independent timesteps (`TimestepSync::Async`).
/// The frozen action noise is drawn first, then each phase makes a full run's draws (video
/// phase first); the other stream's trajectory of each phase is discarded.
pub fn denoise_async(
    scheduler: &dyn Scheduler,
    model: &mut dyn Denoiser,
    shape: &SampleShape,
    noise: &mut NoiseSource,
    num_train_timesteps: usize,
    trace: bool,
) -> Result<SampleOutput> {
    let action_timestep = num_train_timesteps.checked_sub(1).ok_or_else(|| {
        Error::field("diffusion.num_train_timesteps", num_train_timesteps, ">= 1")
    })?;
    let frozen = noise.draw(
        &shape.actions,
        Quantize::None,
        &shape.device,
        "async: frozen action noise",
    )?;
    let video_phase = Phase::Video {
        actions: &frozen,
        action_timestep,
    };
    let video = run(scheduler, model, shape, noise, trace, video_phase)?;
    let action_phase = Phase::Actions {
        video: &video.video,
    };
    let actions = run(scheduler, model, shape, noise, trace, action_phase)?;
    let mut steps = video.trace;
    steps.extend(actions.trace);
    Ok(SampleOutput {
        video: video.video,
        actions: actions.actions,
        trace: steps,
    })
}

/// The loop itself.
fn run(
    s: &dyn Scheduler,
    model: &mut dyn Denoiser,
    shape: &SampleShape,
    noise: &mut NoiseSource,
    trace: bool,
    phase: Phase,
) -> Result<SampleOutput> {
    let dev = &shape.device;
    let [qv, qa] = s.initial_noise();
    let mut x = noise.draw(&shape.video, qv, dev, "initial video noise")?;
    let mut ax = noise.draw(&shape.actions, qa, dev, "initial action noise")?;
    let g = s.guidance();
    let guided = g.guided();
    let branches = if guided {
        Branches::UncondCond
    } else {
        Branches::Cond
    };
    let n = s.num_steps();
    let mut prev_x0: Option<(Tensor, Tensor)> = None;
    let mut steps = Vec::new();
    for i in 0..n {
        let t = s.timestep(i);
        let (video, video_timestep) = match phase {
            Phase::Actions { video } => (video, 0),
            _ => (&x, t),
        };
        let (actions, action_timestep) = match phase {
            Phase::Video {
                actions,
                action_timestep,
            } => (actions, action_timestep),
            _ => (&ax, t),
        };
        let p = model.predict_v(&ModelInput {
            video,
            actions,
            video_timestep,
            action_timestep,
            branches,
        })?;
        check_prediction(&p, video, actions, guided)?;
        let scale = g.scale_at(t, n)?;
        let guide = |both: Tensor| -> Result<Tensor> {
            if guided {
                combine(&both, scale)
            } else {
                Ok(both)
            }
        };
        let d = guide(s.guidance_operand(i, &p.video, &x)?)?;
        let ad = guide(s.guidance_operand(i, &p.actions, &ax)?)?;
        let (mut zv, mut za) = (Vec::new(), Vec::new());
        for [what_v, what_a] in s.draws(i) {
            zv.push(noise.draw(&shape.video, Quantize::None, dev, what_v)?);
            za.push(noise.draw(&shape.actions, Quantize::None, dev, what_a)?);
        }
        let (old_v, old_a) = match &prev_x0 {
            Some((v, a)) => (Some(v), Some(a)),
            None => (None, None),
        };
        let v = s.step(
            i,
            StepInput {
                sample: &x,
                output: &d,
                prev_x0: old_v,
                noise: &zv,
            },
        )?;
        let a = s.step(
            i,
            StepInput {
                sample: &ax,
                output: &ad,
                prev_x0: old_a,
                noise: &za,
            },
        )?;
        x = v.prev_sample;
        ax = a.prev_sample;
        if trace {
            steps.push(StepTrace {
                step: i,
                timestep: t,
                cfg_scale: scale,
                video: x.clone(),
                actions: ax.clone(),
                video_x0: v.pred_original_sample.clone(),
                action_x0: a.pred_original_sample.clone(),
            });
        }
        prev_x0 = Some((v.pred_original_sample, a.pred_original_sample));
    }
    Ok(SampleOutput {
        video: x,
        actions: ax,
        trace: steps,
    })
}

/// Checks a model output against the expected batch and trailing shape.
fn check_prediction(p: &Prediction, video: &Tensor, actions: &Tensor, guided: bool) -> Result<()> {
    let k = if guided { 2 } else { 1 };
    for (name, out, inp) in [("video", &p.video, video), ("actions", &p.actions, actions)] {
        let mut want = inp.dims().to_vec();
        if let Some(b) = want.first_mut() {
            *b *= k;
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DiffusionSection;
    use crate::diffusion::ddim::Ddim;
    use crate::diffusion::dpmpp::DpmPp2mSde;
    use crate::diffusion::guidance::Guidance;
    use crate::diffusion::kinds::CfgMode;
    use crate::diffusion::schedule::NoiseSchedule;

    /// Answers v = `uncond` / `cond` (constants) per branch; records the (video, action)
    /// timesteps and the first action value of each call.
    struct Constant {
        uncond: f64,
        cond: f64,
        calls: Vec<(usize, usize, f32)>,
    }

    fn constant(uncond: f64, cond: f64) -> Constant {
        Constant {
            uncond,
            cond,
            calls: vec![],
        }
    }

    impl Denoiser for Constant {
        fn predict_v(&mut self, i: &ModelInput) -> Result<Prediction> {
            let first: f32 = i.actions.flatten_all()?.get(0)?.to_scalar()?;
            self.calls
                .push((i.video_timestep, i.action_timestep, first));
            let halves: &[f64] = match i.branches {
                Branches::UncondCond => &[self.uncond, self.cond],
                Branches::Cond => &[self.cond],
            };
            let fill = |t: &Tensor| -> Result<Tensor> {
                let parts = halves
                    .iter()
                    .map(|&c| Tensor::full(c as f32, t.dims(), t.device()))
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Ok(Tensor::cat(&parts, 0)?)
            };
            Ok(Prediction {
                video: fill(i.video)?,
                actions: fill(i.actions)?,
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

    fn schedule() -> NoiseSchedule {
        NoiseSchedule::from_config(&DiffusionSection::default()).unwrap()
    }

    fn guidance(mode: CfgMode) -> Guidance {
        Guidance {
            mode,
            scale: 6.0,
            exp: 5.0,
        }
    }

    fn schedulers(mode: CfgMode, steps: usize) -> Vec<Box<dyn Sampler>> {
        vec![
            Box::new(Ddim::new(schedule(), steps, guidance(mode), 0.0).unwrap()),
            Box::new(Ddim::new(schedule(), steps, guidance(mode), 0.5).unwrap()),
            Box::new(DpmPp2mSde::new(&schedule(), 1.0, steps, guidance(mode)).unwrap()),
        ]
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn cfg_none_makes_one_branch_calls_and_seeded_runs_repeat() {
        for s in schedulers(CfgMode::None, 5) {
            let mut m = constant(0.0, 0.0);
            let a = s
                .sample(&mut m, &shape(), &mut NoiseSource::seeded(3), false)
                .unwrap();
            assert_eq!(m.calls.len(), 5);
            let b = s
                .sample(&mut m, &shape(), &mut NoiseSource::seeded(3), false)
                .unwrap();
            assert_eq!(values(&a.video), values(&b.video), "{:?}", s.kind());
            assert_eq!(values(&a.actions), values(&b.actions), "{:?}", s.kind());
        }
    }

    /// At t = 999 (ᾱ = 0) DDIM's x0 is −v, so a one-step run exposes the guided v itself:
    /// uncond + s·(cond − uncond) with the uncond half first.
    #[test]
    fn guidance_combines_the_uncond_first_halves_with_the_plan_scale() {
        for (mode, want) in [
            (CfgMode::Constant, 1.0 + 6.0 * (3.0 - 1.0)),
            (CfgMode::None, 3.0),
        ] {
            let ddim = Ddim::new(schedule(), 1, guidance(mode), 0.0).unwrap();
            let mut m = constant(1.0, 3.0);
            let out = ddim
                .sample(&mut m, &shape(), &mut NoiseSource::seeded(0), true)
                .unwrap();
            let st = &out.trace[0];
            assert_eq!(st.cfg_scale, ddim.plan().unwrap().steps[0].cfg_scale);
            for x0 in [&st.video_x0, &st.action_x0] {
                assert!(
                    values(x0).iter().all(|&v| (v as f64 + want).abs() < 1e-5),
                    "{mode:?}: x0 {:?} vs {}",
                    &values(x0)[..3],
                    -want
                );
            }
        }
    }

    /// The loop consumes exactly the draws the plan announces: one fewer is an error, none
    /// is left over.
    #[test]
    fn the_loop_draws_what_the_plan_says() {
        for mode in [CfgMode::Dynamic, CfgMode::None] {
            for s in schedulers(mode, 6) {
                let plan = s.plan().unwrap();
                let per_step: usize = plan.draws_per_step.iter().sum();
                let sh = shape();
                let mut draws = vec![];
                let mut src = NoiseSource::seeded(5);
                for k in 0..2 + per_step {
                    let dims = if k % 2 == 0 { &sh.video } else { &sh.actions };
                    draws.push(src.draw(dims, Quantize::None, &sh.device, "t").unwrap());
                }
                let mut inj = NoiseSource::injected(draws.clone());
                s.sample(&mut constant(0.2, 0.5), &sh, &mut inj, false)
                    .unwrap();
                assert_eq!(inj.remaining(), 0, "{:?} {mode:?}", s.kind());
                draws.pop();
                let mut short = NoiseSource::injected(draws);
                assert!(
                    s.sample(&mut constant(0.2, 0.5), &sh, &mut short, false)
                        .is_err(),
                    "{:?} {mode:?}: one draw short must fail",
                    s.kind()
                );
            }
        }
    }

    #[test]
    fn async_inference_freezes_then_conditions() {
        let ddim = Ddim::new(schedule(), 3, guidance(CfgMode::Dynamic), 0.0).unwrap();
        let mut m = constant(0.0, 0.0);
        let out = ddim
            .sample_async(&mut m, &shape(), &mut NoiseSource::seeded(1), 1000, true)
            .unwrap();
        let ts: Vec<(usize, usize)> = m.calls.iter().map(|c| (c.0, c.1)).collect();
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
        assert!(m.calls[..3].iter().all(|c| c.2 == m.calls[0].2));
        assert_eq!(out.trace.len(), 6);
        // The result pairs the video phase's video with the action phase's actions.
        assert_eq!(values(&out.video), values(&out.trace[2].video));
        assert_eq!(values(&out.actions), values(&out.trace[5].actions));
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
        for s in schedulers(CfgMode::Dynamic, 3) {
            let e = s
                .sample(&mut Bad, &shape(), &mut NoiseSource::seeded(0), false)
                .unwrap_err()
                .to_string();
            assert!(e.contains("expected shape"), "{e}");
        }
    }
}
