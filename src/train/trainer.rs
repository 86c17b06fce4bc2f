//! The training loop, a pipeline of small parts: a [`WindowSource`] (on-the-fly windows or
//! the latent cache) → batches with lazily encoded T5 embeddings → the [`Engine`] loss →
//! [`step::step`] (backward, accumulation, clipping, AdamW) → metrics, validation
//! ([`Validation`]), plots and atomic checkpoints.
//!
//! Determinism: every random draw comes from a generator seeded by the run seed and the
//! position in the run ([`super::seed`]), so the state to resume is the weights, the AdamW
//! moments and the [`TrainerState`], and a resumed run reproduces the uninterrupted one bit for
//! bit (same device and thread count).
//!
//! Data parallel ([`train_on`] with a [`GradReducer`]): rank r of W draws samples
//! `[first + r·B, first + (r+1)·B)` of each micro-batch's global window of W·B (so the job
//! draws what one process with batch W·B would), its timesteps from its stratum of the
//! schedule and its noise from its own seeds; the ranks average gradients before identical
//! AdamW steps. Rank 0 alone writes the run directory (recipe, metrics, TensorBoard,
//! checkpoints, plot), validates and shows the bar; every rank reads the recipe and the
//! resume state.
//!
//! Non-finite steps: a step whose loss or gradient norm is not finite applies nothing and is
//! counted; `max_consecutive_nonfinite` of them in a row stop the run with an error naming the
//! step. No checkpoint is written during such a run of steps (so pruning never drops the last
//! good one) and weights with a non-finite value are never checkpointed.

use super::checkpoint::{self, CheckpointData, FaultHook, TrainerState};
use super::config::TrainConfig;
use super::datasets::Datasets;
use super::dist::{GradReducer, Shard};
use super::engine::{mean_f64, scalar, Engine};
use super::eval::Validation;
use super::latent_source::{self, ComponentDirs};
use super::metrics::{progress_bar, Interval, MetricsLog, Throughput, ValRecord};
use super::optim::{AdamW, AdamWParams};
use super::params::TrainParams;
use super::plot::write_run_plot;
use super::prefetch::Feed;
use super::seed::{self, mix};
use super::setup::{self, Components};
use super::source::{all_pixels, OnTheFly, WindowSource};
use super::step::{self, StepOptions};
use super::text::TextEmbeddings;
use crate::bundle::NORM_STATS_FILE;
use crate::data::stats::NormStats;
use crate::diffusion::TimestepSampling;
use crate::models::vae::{AutoencoderKLCogVideoX, VaeParts};
use crate::{Error, Result};
use candle_core::{DType, Device};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

/// How to run (not part of the recipe).
#[derive(Clone)]
pub struct TrainOptions {
    pub run_dir: PathBuf,
    /// Continue from `RUN_DIR/latest` (the recipe comes from its trainer_state.json).
    pub resume: bool,
    pub device: Device,
    pub progress: bool,
    /// Fault injection into checkpoint writes (crash tests); None in normal runs.
    pub fault: Option<FaultHook>,
}

impl std::fmt::Debug for TrainOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainOptions")
            .field("run_dir", &self.run_dir)
            .field("resume", &self.resume)
            .field("device", &self.device)
            .field("progress", &self.progress)
            .field("fault", &self.fault.is_some())
            .finish()
    }
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub steps: usize,
    pub last_loss: Option<f64>,
    pub last_val: Option<ValRecord>,
    pub checkpoint: PathBuf,
    pub wall_s: f64,
    pub trainable_params: usize,
    pub frozen_params: usize,
    pub skipped_nonfinite: usize,
    /// Windows drawn (by this process, since it started) without their frames, their latents
    /// being memoised.
    pub windows_undecoded: u64,
}

/// The recipe, the checkpoint to resume from and its state: `--resume` continues `latest`
/// (with `overrides` applied to its recipe); a fresh run refuses a directory holding a run.
/// Only the `lead` rank creates the directory and clears incomplete checkpoints (the others
/// read, and take the same decisions from the same files).
fn open_run(
    recipe: TrainConfig,
    overrides: &[String],
    o: &TrainOptions,
    lead: bool,
) -> Result<(TrainConfig, Option<(PathBuf, TrainerState)>)> {
    let run_dir = &o.run_dir;
    if lead {
        std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
        checkpoint::remove_stale_temps(run_dir)?;
    }
    let latest = checkpoint::latest(run_dir)?;
    if !o.resume {
        if latest.is_some() {
            return Err(Error::msg(format!(
                "{} already holds a run (`latest` exists): pass --resume to continue it, or pick another --run-dir",
                run_dir.display()
            )));
        }
        return Ok((recipe, None));
    }
    let dir = latest.ok_or_else(|| {
        Error::msg(format!(
            "--resume {}: no checkpoint yet ({} missing)",
            run_dir.display(),
            checkpoint::LATEST
        ))
    })?;
    let st = checkpoint::read_state(&dir)?;
    // `--set` on resume changes the saved recipe (e.g. max_steps to train longer).
    let text = serde_json::to_string(&st.recipe).map_err(|e| Error::msg(e.to_string()))?;
    let r = TrainConfig::from_json_str(&text, &dir.display().to_string(), overrides)?;
    tracing::info!("resuming {} at step {}", dir.display(), st.step);
    Ok((r, Some((dir, st))))
}

/// The frozen VAE encoder, the objective (timesteps from this rank's stratum) and the DiT
/// parameters (from `init` or `resume`).
fn build_engine<'a>(
    r: &'a TrainConfig,
    dev: &'a Device,
    compute: DType,
    comps: &Components,
    resume: Option<&Path>,
    shard: Shard,
) -> Result<Engine<'a>> {
    let vae_dtype = if dev.is_cpu() { DType::F32 } else { compute };
    // Training only encodes: the decoder is never built.
    let vae = AutoencoderKLCogVideoX::load_parts(&comps.vae, vae_dtype, dev, VaeParts::Encoder)?;
    let weights = resume.map(|d| d.join(checkpoint::MODEL_FILE));
    let init = setup::initial_state(r, weights.as_deref())?;
    let params = TrainParams::new(init, r.trainable.patterns.clone(), r.seed, compute);
    let mut objective = setup::objective(r)?;
    if let TimestepSampling::Stratified { .. } = objective.sampling {
        objective.sampling = TimestepSampling::Stratified {
            rank: shard.rank,
            world_size: shard.world_size,
        };
    }
    Ok(Engine {
        r,
        dev,
        compute,
        vae,
        objective,
        params,
        memo: std::sync::Mutex::new(HashMap::new()),
        obs_memo: std::sync::Mutex::new(HashMap::new()),
    })
}

/// Logs what this VAE and scaling give the DiT (it expects roughly unit-variance latents;
/// CogVideoX-5B's scaling_factor 0.7 does that for its VAE).
fn report_latent_scale(engine: &Engine, data: &mut Datasets) -> Result<()> {
    let w = data.draw(mix(&[engine.r.seed, seed::SAMPLE, 0]), false, &all_pixels)?;
    let frames = w.frames_tensor(&data.spec, engine.dev)?.unsqueeze(0)?;
    let z = engine.encode(&frames, 0)?;
    let std = scalar(&z.flatten_all()?.var(0)?)?.sqrt();
    let mean = mean_f64(&z)?;
    tracing::info!(
        "video latents x scaling_factor {}: mean {mean:.3}, std {std:.3}",
        engine.r.config.vae.scaling_factor
    );
    Ok(())
}

/// Validates the model at step `s` and logs the summary line above the bar.
fn validate(
    engine: &Engine,
    v: &Validation,
    data: &Datasets,
    text: &mut TextEmbeddings,
    s: usize,
    bar: &indicatif::ProgressBar,
) -> Result<ValRecord> {
    let dit = engine.model()?;
    let v = v
        .run(engine, &dit, data, text, s)
        .map_err(|e| Error::msg(format!("step {s}: validation: {e}")))?;
    bar.suspend(|| {
        tracing::info!(
            "step {s}: val loss {:.4} (video {:.4} action {:.4}); open-loop action MSE {} vs \
             mean-action baseline {}",
            v.val_loss,
            v.val_video_loss,
            v.val_action_loss,
            v.open_loop_mse.map_or("-".into(), |x| format!("{x:.5}")),
            v.mean_action_mse.map_or("-".into(), |x| format!("{x:.5}")),
        )
    });
    Ok(v)
}

/// Writes the checkpoint of `state.step` atomically (pruning to `checkpoint.keep_last`).
fn save_checkpoint(
    engine: &Engine,
    opt: &AdamW,
    norm_stats: &NormStats,
    state: &TrainerState,
    config_json: &str,
    o: &TrainOptions,
) -> Result<PathBuf> {
    let model = engine.params.state_dict()?;
    let data = CheckpointData {
        config_json: config_json.to_string(),
        model: &model,
        optimizer: opt,
        norm_stats,
        state,
    };
    let keep = engine.r.checkpoint.keep_last;
    checkpoint::save(&o.run_dir, &data, keep, o.fault.as_ref())
}

/// `m`'s value; a thread that panicked holding it has already failed the run.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Runs (or resumes) a training run in this process alone.
pub fn train(recipe: TrainConfig, overrides: &[String], o: &TrainOptions) -> Result<TrainSummary> {
    train_on(recipe, overrides, o, None)
}

/// Runs (or resumes) a training run as one rank of a data-parallel job (`ranks`: the job's
/// collective; None = this process alone). Every rank runs this with the same recipe, run
/// directory and options.
pub fn train_on(
    recipe: TrainConfig,
    overrides: &[String],
    o: &TrainOptions,
    ranks: Option<&dyn GradReducer>,
) -> Result<TrainSummary> {
    let t_start = Instant::now();
    let run_dir = &o.run_dir;
    let shard = Shard::of(ranks);
    let lead = shard.rank == 0;
    let (r, resumed) = open_run(recipe, overrides, o, lead)?;
    let resume_from = resumed.as_ref().map(|(d, _)| d.clone());
    let dev = &o.device;
    let compute = setup::compute_dtype(&r, dev)?;
    let comps = setup::components(&r.config)?;
    let saved_stats = resume_from.as_ref().map(|d| d.join(NORM_STATS_FILE));
    let mut data = Datasets::open(&r, saved_stats.as_deref())?;
    let text_dir = r
        .data
        .text_cache
        .as_ref()
        .map_or_else(|| run_dir.join("text-cache"), PathBuf::from);
    let mut text = TextEmbeddings::new(
        &comps.tokenizer,
        &comps.text_encoder,
        &text_dir,
        compute,
        dev,
        r.config.text.max_length,
    )?;
    let mut source: Box<dyn WindowSource> = match &r.data.latent_cache {
        Some(dir) => {
            if r.objective.augment_observation {
                tracing::warn!(
                    "data.latent_cache: the image condition is the cached first latent frame, so \
                     objective.augment_observation (pixel noise on the observation) is not applied"
                );
            }
            let dirs = ComponentDirs {
                vae: &comps.vae,
                text_encoder: &comps.text_encoder,
            };
            Box::new(latent_source::open(&r, &data, &dirs, dir)?)
        }
        None => Box::new(OnTheFly {
            seed: r.seed,
            augment: r.data.augment.clone(),
        }),
    };
    let engine = build_engine(&r, dev, compute, &comps, resume_from.as_deref(), shard)?;
    drop(engine.model()?); // registers the Vars
    let vars = engine.params.trainable();
    if vars.is_empty() {
        return Err(Error::field(
            "trainable.patterns",
            format!("{:?}", r.trainable.patterns),
            "patterns matching at least one DiT parameter",
        ));
    }
    let (n_train, n_frozen) = engine.params.counts();
    let job_batch = r.effective_batch() * shard.world_size;
    if lead {
        tracing::info!(
            "DiT: {n_train} trainable, {n_frozen} frozen parameters; effective batch {job_batch} \
             ({} per rank x {} ranks)",
            r.effective_batch(),
            shard.world_size
        );
    }
    let mut opt = AdamW::new(
        vars,
        AdamWParams {
            beta1: r.optimizer.betas[0],
            beta2: r.optimizer.betas[1],
            eps: r.optimizer.eps,
            weight_decay: r.optimizer.weight_decay,
        },
    )?;
    let mut state = match resumed {
        Some((dir, st)) => {
            opt.load(&dir.join(checkpoint::OPTIMIZER_FILE))?;
            TrainerState {
                recipe: r.clone(),
                ..st
            }
        }
        None => TrainerState {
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
    let config_json = comps.config.to_json_pretty() + "\n";
    let (log, validation) = if lead {
        let log = MetricsLog::open(run_dir, resume_from.as_ref().map(|_| state.step))?;
        let recipe_path = run_dir.join("recipe.json");
        crate::util::fs::write_atomic(&recipe_path, (r.to_json_pretty() + "\n").as_bytes())?;
        let validation = Validation::new(&engine, &mut data, &mut text)?;
        report_latent_scale(&engine, &mut data)?;
        (Some(log), validation)
    } else {
        (None, None)
    };

    let bar = progress_bar(o.progress && lead, r.max_steps, state.step);
    let mut throughput = Throughput::start();
    let mut last_loss = None;
    let mut last_val = None;
    let mut last_ckpt = resume_from.clone();
    let elapsed0 = state.elapsed_s;
    let name = r.name.clone().unwrap_or_else(|| "run".into());
    let undecoded = AtomicU64::new(0);
    let (data, text) = (Mutex::new(data), Mutex::new(text));
    let stride = shard.stride(r.batch_size);
    std::thread::scope(|sc| -> Result<()> {
        // Micro-batch at stream position `at`: its windows (pixels only where the memo lacks
        // them), instructions embedded, the encoder's moments attached.
        let produce = |at| {
            let mine = shard.samples(at, r.batch_size);
            let pixels = |d: &str, e, t| {
                let need = engine.needs_pixels(&(d.to_string(), e, t));
                undecoded.fetch_add(u64::from(!need), Ordering::Relaxed);
                need
            };
            let mut b = source.batch(
                &mut lock(&data),
                &mut lock(&text),
                mine.start,
                r.batch_size,
                dev,
                &pixels,
            )?;
            engine.attach_moments(&mut b, true)?;
            Ok(b)
        };
        let mut feed = Feed::start(sc, r.data.prefetch, state.samples_drawn, stride, produce);
        while state.step < r.max_steps {
            let step = state.step;
            let lr = super::lr::lr_at(r.optimizer.lr, &r.schedule, step, r.max_steps);
            // Rebuilt every step: under a bf16 compute dtype the model holds casts of the f32
            // masters that AdamW has just updated.
            let dit = engine.model()?;
            let opts = StepOptions {
                lr,
                grad_accum: r.grad_accum,
                clip: r.clip_grad_norm,
            };
            let first = state.samples_drawn;
            let samples = &mut state.samples_drawn;
            let draw = |micro| {
                let b = feed.take(*samples)?;
                *samples += shard.stride(r.batch_size);
                engine.loss(&dit, &b, shard.step_seed(r.seed, step, micro), true)
            };
            let outcome = match ranks {
                None => step::step(&mut opt, &opts, draw)?,
                Some(red) => {
                    let out = step::step_distributed(&mut opt, &opts, red, draw)?;
                    // Ranks may stop at different micro-batches of a skipped step: the stream
                    // advances by the whole step on every rank.
                    state.samples_drawn = first + shard.stride(r.batch_size) * r.grad_accum as u64;
                    out
                }
            };
            drop(dit);
            state.step += 1;
            let s = state.step;
            let applied = step::tally(
                outcome,
                s,
                &mut state.consecutive_nonfinite,
                &mut state.skipped_nonfinite,
                r.max_consecutive_nonfinite,
                &bar,
                || {
                    Some(
                        last_ckpt
                            .as_ref()
                            .map_or("no checkpoint was written".into(), |p| {
                                format!("the latest checkpoint is {}", p.display())
                            }),
                    )
                },
            )?;
            if let Some(st) = applied {
                state.interval.add(&st);
                last_loss = Some(st.loss);
            }
            throughput.add(job_batch);
            bar.inc(1);
            if s % r.log_every == 0 || s == r.max_steps {
                let mut rec = state.interval.take(s, lr, state.skipped_nonfinite);
                rec.samples_per_s = throughput.take_rate();
                rec.elapsed_s = elapsed0 + t_start.elapsed().as_secs_f64();
                let msg = format!(
                    "loss {:.4} (video {:.4} action {:.4}) lr {:.2e} |g| {:.3} {:.2} samples/s",
                    rec.loss, rec.video_loss, rec.action_loss, lr, rec.grad_norm, rec.samples_per_s
                );
                if let Some(log) = &log {
                    if o.progress {
                        bar.set_message(msg);
                    } else {
                        tracing::info!("step {s}: {msg}");
                    }
                    log.append(&rec)?;
                }
            }
            let val_every = r.validation.every > 0 && s % r.validation.every == 0;
            if let (Some(v), true) = (&validation, val_every || s == r.max_steps) {
                let v = validate(&engine, v, &lock(&data), &mut lock(&text), s, &bar)?;
                if let Some(log) = &log {
                    log.append(&v)?;
                }
                last_val = Some(v);
            }
            if s % r.checkpoint.every == 0 || s == r.max_steps {
                if state.consecutive_nonfinite > 0 {
                    bar.suspend(|| {
                        tracing::warn!("step {s}: no checkpoint after a non-finite step")
                    });
                    continue;
                }
                let Some(log) = &log else {
                    // Rank 0 writes this checkpoint.
                    last_ckpt = Some(run_dir.join(checkpoint::step_dir_name(s)));
                    continue;
                };
                state.elapsed_s = elapsed0 + t_start.elapsed().as_secs_f64();
                let stats = lock(&data).stats.clone();
                let dir = save_checkpoint(&engine, &opt, &stats, &state, &config_json, o)?;
                write_run_plot(run_dir, log, &name)?;
                bar.suspend(|| tracing::info!("checkpoint {}", dir.display()));
                last_ckpt = Some(dir);
            }
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    let checkpoint = last_ckpt.ok_or_else(|| Error::msg("no checkpoint was written"))?;
    Ok(TrainSummary {
        steps: state.step,
        last_loss,
        last_val,
        checkpoint,
        wall_s: t_start.elapsed().as_secs_f64(),
        trainable_params: n_train,
        frozen_params: n_frozen,
        skipped_nonfinite: state.skipped_nonfinite,
        windows_undecoded: undecoded.into_inner(),
    })
}
