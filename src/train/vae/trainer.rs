//! The VAE training loop: seeded clips from the registered datasets → [`vae_loss`] through the
//! inference model built over the trainable `Var`s → the shared [`step::step`] (backward,
//! accumulation, clipping, AdamW) → metrics, held-out PSNR, plots and atomic checkpoints.
//!
//! Determinism: clip k comes from a generator seeded by (seed, k) and the posterior noise of
//! step s / micro-batch j from (seed, s, j), so a resumed run (weights, AdamW moments and the
//! [`VaeTrainerState`]) reproduces the uninterrupted one bit for bit on the same machine.

use super::checkpoint::{self, VaeTrainerState, VAE_DIR};
use super::config::VaeTrainConfig;
use super::eval::{clip_tensor, HeldOutClips, VaeValRecord};
use super::loss::vae_loss;
use super::params::{load_state, scratch_state, VaeParams};
use super::plot::{write_vae_plots, VaeTrainRecord};
use crate::train::checkpoint::{latest, remove_stale_temps, FaultHook, OPTIMIZER_FILE};
use crate::train::datasets::Datasets;
use crate::train::engine::scalar;
use crate::train::metrics::{progress_bar, Interval, MetricsLog, Throughput};
use crate::train::optim::{AdamW, AdamWParams};
use crate::train::seed::{self, mix};
use crate::train::source::{all_pixels, OnTheFly};
use crate::train::step::{self, MicroLoss, StepOptions};
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How to run (not part of the recipe).
#[derive(Clone)]
pub struct VaeTrainOptions {
    pub run_dir: PathBuf,
    /// Continue from `RUN_DIR/latest` (the recipe comes from its trainer_state.json).
    pub resume: bool,
    pub device: Device,
    pub progress: bool,
    /// Fault injection into checkpoint writes (crash tests); None in normal runs.
    pub fault: Option<FaultHook>,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct VaeTrainSummary {
    pub steps: usize,
    pub last_loss: Option<f64>,
    /// Held-out scores of the initial weights (a fresh run only) and of the last validation.
    pub first_val: Option<VaeValRecord>,
    pub last_val: Option<VaeValRecord>,
    /// The trained diffusers VAE directory (`RUN_DIR/step-N/vae`).
    pub vae_dir: PathBuf,
    pub wall_s: f64,
    /// Optimiser steps per second of this invocation's training (validation excluded).
    pub steps_per_s: f64,
    pub trainable_params: usize,
    pub frozen_params: usize,
    pub skipped_nonfinite: usize,
}

/// The recipe and, on `--resume`, the checkpoint and its state (`overrides` apply to the saved
/// recipe); a fresh run refuses a directory that holds a run.
fn open_run(
    recipe: VaeTrainConfig,
    overrides: &[String],
    o: &VaeTrainOptions,
) -> Result<(VaeTrainConfig, Option<(PathBuf, VaeTrainerState)>)> {
    let run_dir = &o.run_dir;
    std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
    remove_stale_temps(run_dir)?;
    let last = latest(run_dir)?;
    if !o.resume {
        if last.is_some() {
            return Err(Error::msg(format!(
                "{} already holds a run (`latest` exists): pass --resume to continue it, or pick another --run-dir",
                run_dir.display()
            )));
        }
        return Ok((recipe, None));
    }
    let dir = last.ok_or_else(|| {
        Error::msg(format!(
            "--resume {}: no checkpoint yet (`latest` missing)",
            run_dir.display()
        ))
    })?;
    let st = checkpoint::read_state(&dir)?;
    let text = serde_json::to_string(&st.recipe).map_err(|e| Error::msg(e.to_string()))?;
    let r = VaeTrainConfig::from_json_str(&text, &dir.display().to_string(), overrides)?;
    tracing::info!("resuming {} at step {}", dir.display(), st.step);
    Ok((r, Some((dir, st))))
}

/// A batch of training clips `[B, 3, T, H, W]`: stream samples `first .. first + n`.
fn clip_batch(
    src: &OnTheFly,
    data: &mut Datasets,
    first: u64,
    n: usize,
    dev: &Device,
) -> Result<Tensor> {
    let clips = (first..first + n as u64)
        .map(|k| clip_tensor(&src.window(data, k, &all_pixels)?, data, dev))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&clips, 0)?)
}

fn log_val(v: &VaeValRecord, what: &str) {
    tracing::info!(
        "{what}: held-out PSNR {:.2} dB over {} clips ({} frames); recon {:.5}, KL {:.2}, latent std {:.4}",
        v.psnr,
        v.clips,
        v.frames,
        v.val_recon_loss,
        v.val_kl,
        v.latent_std
    );
}

/// Runs (or resumes) a VAE training run.
pub fn train_vae(
    recipe: VaeTrainConfig,
    overrides: &[String],
    o: &VaeTrainOptions,
) -> Result<VaeTrainSummary> {
    let t_start = Instant::now();
    let run_dir = &o.run_dir;
    let (r, resumed) = open_run(recipe, overrides, o)?;
    let dev = &o.device;
    let cfg = r.vae_config()?;
    let spec = r.data.window_spec()?;
    let mut data = Datasets::open_section(&r.data.as_data_section(), r.seed, spec, None)?;
    let state0 = match (&resumed, &r.init) {
        (Some((dir, _)), _) => load_state(&dir.join(VAE_DIR), &cfg)?,
        (None, Some(init)) => load_state(Path::new(init), &cfg)?,
        (None, None) => scratch_state(&cfg, r.seed)?,
    };
    let params = VaeParams::new(&cfg, state0, r.train, dev)?;
    let (n_train, n_frozen) = params.counts();
    tracing::info!(
        "VAE: {n_train} trainable, {n_frozen} frozen parameters ({:?}); effective batch {}",
        r.train,
        r.effective_batch()
    );
    let mut opt = AdamW::new(
        params.trainable(),
        AdamWParams {
            beta1: r.optimizer.betas[0],
            beta2: r.optimizer.betas[1],
            eps: r.optimizer.eps,
            weight_decay: r.optimizer.weight_decay,
        },
    )?;
    let mut state = match resumed {
        Some((dir, st)) => {
            opt.load(&dir.join(OPTIMIZER_FILE))?;
            VaeTrainerState {
                recipe: r.clone(),
                ..st
            }
        }
        None => VaeTrainerState {
            step: 0,
            samples_drawn: 0,
            seed: r.seed,
            consecutive_nonfinite: 0,
            skipped_nonfinite: 0,
            elapsed_s: 0.0,
            interval: Interval::default(),
            recipe: r.clone(),
        },
    };
    let fresh = state.step == 0;
    let log = MetricsLog::open(run_dir, (!fresh).then_some(state.step))?;
    crate::util::fs::write_atomic(
        &run_dir.join("recipe.json"),
        (r.to_json_pretty() + "\n").as_bytes(),
    )?;
    let held = HeldOutClips::new(&mut data, r.validation.max_clips)?;
    if held.clips.is_empty() {
        tracing::warn!("no held-out clips (no held-out episode is long enough): no PSNR");
    }
    let validate =
        |params: &VaeParams, data: &Datasets, step: usize| -> Result<Option<VaeValRecord>> {
            if held.clips.is_empty() {
                return Ok(None);
            }
            let v = held
                .run(&params.frozen_model()?, &r, data, dev, step)
                .map_err(|e| Error::msg(format!("step {step}: validation: {e}")))?;
            log.append(&v)?;
            Ok(Some(v))
        };
    let first_val = if fresh {
        let v = validate(&params, &data, 0)?;
        if let Some(v) = &v {
            log_val(v, "initial weights");
        }
        v
    } else {
        None
    };
    let src = OnTheFly {
        seed: r.seed,
        augment: r.data.augment.clone(),
    };
    let bar = progress_bar(o.progress, r.max_steps, state.step);
    let mut throughput = Throughput::start();
    let (mut train_s, steps0) = (0f64, state.step);
    let mut last_loss = None;
    let mut last_val = None;
    let mut last_ckpt = latest(run_dir)?;
    let elapsed0 = state.elapsed_s;
    let name = r.name.clone().unwrap_or_else(|| "vae".into());
    while state.step < r.max_steps {
        let t_step = Instant::now();
        let s0 = state.step;
        let lr = crate::train::lr::lr_at(r.optimizer.lr, &r.schedule, s0, r.max_steps);
        let vae = params.model()?;
        let opts = StepOptions {
            lr,
            grad_accum: r.grad_accum,
            clip: r.clip_grad_norm,
        };
        let samples = &mut state.samples_drawn;
        let outcome = step::step(&mut opt, &opts, |micro| {
            let x = clip_batch(&src, &mut data, *samples, r.batch_size, dev)?;
            *samples += r.batch_size as u64;
            let noise = mix(&[r.seed, seed::STEP, s0 as u64, micro as u64]);
            let l = vae_loss(&vae, &x, r.loss, r.kl_weight, noise)?;
            Ok(MicroLoss::new(l.total, scalar(&l.recon)?, scalar(&l.kl)?))
        })?;
        drop(vae);
        train_s += t_step.elapsed().as_secs_f64();
        state.step += 1;
        let s = state.step;
        let applied = step::tally(
            outcome,
            s,
            &mut state.consecutive_nonfinite,
            &mut state.skipped_nonfinite,
            r.max_consecutive_nonfinite,
            &bar,
            || None,
        )?;
        if let Some(st) = applied {
            state.interval.add(&st);
            last_loss = Some(st.loss);
        }
        throughput.add(r.effective_batch());
        bar.inc(1);
        if s % r.log_every == 0 || s == r.max_steps {
            let mut rec = state.interval.take(s, lr, state.skipped_nonfinite);
            rec.samples_per_s = throughput.take_rate();
            rec.elapsed_s = elapsed0 + t_start.elapsed().as_secs_f64();
            let rec = VaeTrainRecord::from_interval(&rec);
            let msg = format!(
                "loss {:.5} (recon {:.5} KL {:.1}) lr {:.2e} |g| {:.3} {:.2} clips/s",
                rec.loss, rec.recon_loss, rec.kl, lr, rec.grad_norm, rec.clips_per_s
            );
            if o.progress {
                bar.set_message(msg);
            } else {
                tracing::info!("step {s}: {msg}");
            }
            log.append(&rec)?;
        }
        let val_now = (r.validation.every > 0 && s % r.validation.every == 0) || s == r.max_steps;
        if val_now {
            if let Some(v) = validate(&params, &data, s)? {
                bar.suspend(|| log_val(&v, &format!("step {s}")));
                last_val = Some(v);
            }
        }
        if s % r.checkpoint.every == 0 || s == r.max_steps {
            if state.consecutive_nonfinite > 0 {
                bar.suspend(|| tracing::warn!("step {s}: no checkpoint after a non-finite step"));
                continue;
            }
            state.elapsed_s = elapsed0 + t_start.elapsed().as_secs_f64();
            let dir = checkpoint::save(
                run_dir,
                &cfg,
                &params.state_dict()?,
                &opt,
                &state,
                o.fault.as_ref(),
            )?;
            write_vae_plots(run_dir, &name)?;
            bar.suspend(|| tracing::info!("checkpoint {}", dir.display()));
            last_ckpt = Some(dir);
        }
    }
    bar.finish_and_clear();
    let ckpt = last_ckpt.ok_or_else(|| Error::msg("no checkpoint was written"))?;
    let done = state.step - steps0;
    Ok(VaeTrainSummary {
        steps: state.step,
        last_loss,
        first_val,
        last_val,
        vae_dir: ckpt.join(VAE_DIR),
        wall_s: t_start.elapsed().as_secs_f64(),
        steps_per_s: if train_s > 0.0 {
            done as f64 / train_s
        } else {
            0.0
        },
        trainable_params: n_train,
        frozen_params: n_frozen,
        skipped_nonfinite: state.skipped_nonfinite,
    })
}
