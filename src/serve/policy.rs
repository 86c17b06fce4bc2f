//! A policy kept in memory between requests, and the worker thread that runs it.
//!
//! `pipeline::predict` loads T5, VAE and DiT per call (right for a one-shot CLI); a server keeps
//! the VAE and DiT loaded and memoises instruction embeddings (a closed loop repeats one
//! instruction every step), then runs the same stage functions, so a reply equals
//! `videovla predict` with the same seed.

use crate::data::image::Rgb8;
use crate::models::transformer::Transformer;
use crate::models::vae::{AutoencoderKLCogVideoX, VaeParts};
use crate::pipeline::norm::NormStatsFile;
use crate::pipeline::{self, observation_tensor, Bundle, PredictOptions};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};

/// Instruction embeddings kept in memory (cleared when full; one episode uses one).
pub const TEXT_MEMO_CAP: usize = 64;

/// One observation to act on.
#[derive(Debug, Clone)]
pub struct PolicyRequest {
    pub image: Rgb8,
    pub instruction: String,
    /// Robot embedding id; None = the server's `--robot-id`.
    pub robot_id: Option<u32>,
    /// Seed of every random draw; None = the server's `--seed`.
    pub seed: Option<u64>,
    /// Norm-stats dataset; None = the server's `--unnorm-key`.
    pub unnorm_key: Option<String>,
}

/// Per-request timing in milliseconds (openpi's `server_timing` plus our stages).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ServerTiming {
    /// Inference proper: text + VAE encode + denoise + unnormalise.
    pub infer_ms: f64,
    /// Time waiting in the queue behind earlier requests.
    pub queue_ms: f64,
    pub text_ms: f64,
    pub vae_encode_ms: f64,
    pub denoise_ms: f64,
}

/// The action chunk for one request.
#[derive(Debug, Clone)]
pub struct PolicyReply {
    /// `[K][D]` in robot units (unnormalised with `unnorm_key`'s stats; raw if the checkpoint has none).
    pub actions: Vec<Vec<f32>>,
    /// `[K][D]` as the model outputs them (normalised).
    pub raw_actions: Vec<Vec<f32>>,
    pub unnorm_key: Option<String>,
    /// Order of the action dims (from the norm stats; translation-first without stats).
    pub action_order: crate::data::transforms::ActionOrder,
    pub seed: u64,
    pub robot_id: u32,
    pub model_calls: usize,
    pub timing: ServerTiming,
    /// Agreement of the chunks when the server draws more than one per request (`--samples`).
    pub confidence: Option<Confidence>,
}

/// One request's agreement (see `pipeline::confidence`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Confidence {
    pub samples: usize,
    pub confidence: f64,
    pub action_spread: f64,
    pub latent_spread: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// candle's CPU backend has no bf16 conv2d: the VAE runs in f32 there (as `pipeline::predict`).
fn vae_dtype(dtype: DType, dev: &Device) -> DType {
    if dev.is_cpu() && dtype == DType::BF16 {
        DType::F32
    } else {
        dtype
    }
}

/// VAE and DiT loaded once; the text encoder runs per new instruction (or from `text_cache`).
pub struct LoadedPolicy {
    bundle: Bundle,
    vae: AutoencoderKLCogVideoX,
    dit: Transformer,
    stats: Option<NormStatsFile>,
    default_unnorm_key: Option<String>,
    opts: PredictOptions,
    text_memo: HashMap<String, Tensor>,
}

impl LoadedPolicy {
    /// Loads the VAE, DiT and norm stats; checks `unnorm_key` now so a bad key fails at start-up.
    pub fn load(
        bundle: Bundle,
        unnorm_key: Option<String>,
        mut opts: PredictOptions,
    ) -> Result<Self> {
        opts.progress = false;
        opts.decode = false;
        bundle.config.sample_latent_frames(opts.latent_frames)?;
        let dev = opts.device.clone();
        // The server never decodes: encoder only.
        let vae = AutoencoderKLCogVideoX::load_parts(
            &bundle.vae,
            vae_dtype(opts.dtype, &dev),
            &dev,
            VaeParts::Encoder,
        )?;
        let dit = pipeline::load_dit(&bundle, opts.dtype, &dev)?;
        let stats = bundle
            .norm_stats
            .as_deref()
            .map(NormStatsFile::load)
            .transpose()?;
        let default_unnorm_key = match (&stats, &unnorm_key) {
            (Some(s), _) => Some(s.select(unnorm_key.as_deref())?.0.to_string()),
            (None, Some(k)) => {
                return Err(Error::checkpoint(
                    &bundle.root,
                    format!("--unnorm-key `{k}` needs the checkpoint's norm_stats.json, which is missing: the actions cannot be unnormalised (drop --unnorm-key to serve raw, normalised actions)"),
                ))
            }
            (None, None) => {
                tracing::warn!("checkpoint has no norm_stats.json: `actions` will be the raw (normalised) model output");
                None
            }
        };
        Ok(Self {
            bundle,
            vae,
            dit,
            stats,
            default_unnorm_key,
            opts,
            text_memo: HashMap::new(),
        })
    }

    /// What the server tells a client on connect (openpi's `policy.metadata`).
    pub fn metadata(&self) -> serde_json::Value {
        let cfg = &self.bundle.config;
        let (h, w) = cfg.image_size();
        serde_json::json!({
            "policy": "videovla",
            "version": env!("CARGO_PKG_VERSION"),
            "action_horizon": cfg.model.num_action_tokens,
            "action_dim": cfg.model.action_dim,
            "image_size": [h, w],
            "unnorm_key": self.default_unnorm_key,
            "unnorm_keys": self.stats.as_ref().map(|s| s.stats.keys().cloned().collect::<Vec<_>>()),
            "robot_id": self.opts.robot_id,
            "seed": self.opts.seed,
            "latent_frames": cfg.sample_latent_frames(self.opts.latent_frames).unwrap_or(0),
        })
    }

    fn text_embedding(&mut self, instruction: &str) -> Result<Tensor> {
        if let Some(t) = self.text_memo.get(instruction) {
            return Ok(t.clone());
        }
        let t = pipeline::encode_text(
            &self.bundle,
            &[instruction],
            self.opts.dtype,
            &self.opts.device,
            self.opts.text_cache.as_deref(),
        )?;
        if self.text_memo.len() >= TEXT_MEMO_CAP {
            self.text_memo.clear();
        }
        self.text_memo.insert(instruction.to_string(), t.clone());
        Ok(t)
    }

    /// One action chunk: the stages of `pipeline::predict` for a batch of one.
    pub fn infer(&mut self, req: &PolicyRequest) -> Result<PolicyReply> {
        let t_all = Instant::now();
        let num_ids = self.dit.config().num_robot_ids;
        let robot_id = req.robot_id.unwrap_or(self.opts.robot_id);
        if robot_id as usize >= num_ids {
            return Err(Error::msg(format!("robot_id {robot_id} is out of range: this checkpoint has {num_ids} robot ids (0..{num_ids})")));
        }
        let unnorm = match (&self.stats, &req.unnorm_key) {
            (Some(s), Some(k)) => Some(s.select(Some(k))?),
            (Some(s), None) => Some(s.select(self.default_unnorm_key.as_deref())?),
            (None, Some(k)) => {
                return Err(Error::msg(format!(
                    "unnorm_key `{k}` given, but the checkpoint has no norm_stats.json"
                )))
            }
            (None, None) => None,
        };
        let unnorm = unnorm.map(|(k, s)| (k.to_string(), s.clone()));
        let action_order = match (&self.stats, &unnorm) {
            (Some(f), Some((k, _))) => f.stats.get(k).map(|d| d.action_order).unwrap_or_default(),
            _ => Default::default(),
        };
        let mut opts = self.opts.clone();
        opts.seed = req.seed.unwrap_or(opts.seed);
        opts.robot_id = robot_id;

        let t0 = Instant::now();
        let text = self.text_embedding(&req.instruction)?;
        let text_ms = ms(t0);

        let t0 = Instant::now();
        let cfg = &self.bundle.config;
        let (h, w) = cfg.image_size();
        let obs = observation_tensor(&req.image, h, w, &opts.device)?;
        let frames = cfg.sample_latent_frames(opts.latent_frames)?;
        let image = pipeline::image_latents(
            &self.vae,
            &obs,
            cfg.vae.scaling_factor,
            frames,
            None,
            opts.seed,
        )?;
        let vae_encode_ms = ms(t0);

        let t0 = Instant::now();
        let (out, model_calls, agreement) =
            pipeline::denoise_samples(&self.bundle, &self.dit, text, image, &opts)?;
        let confidence = agreement.map(|a| Confidence {
            samples: a.samples,
            confidence: a.confidence[0],
            action_spread: a.action_spread[0],
            latent_spread: a.latent_spread[0],
        });
        let denoise_ms = ms(t0);

        let raw: Vec<Vec<Vec<f32>>> = out.actions.to_vec3()?;
        let raw_actions = raw
            .into_iter()
            .next()
            .ok_or_else(|| Error::msg("denoise returned an empty batch"))?;
        let actions = match &unnorm {
            Some((_, s)) => crate::pipeline::norm::unnormalize_chunk(s, &raw_actions)?,
            None => raw_actions.clone(),
        };
        Ok(PolicyReply {
            actions,
            raw_actions,
            unnorm_key: unnorm.map(|(k, _)| k),
            action_order,
            seed: opts.seed,
            robot_id,
            model_calls,
            timing: ServerTiming {
                infer_ms: ms(t_all),
                queue_ms: 0.0,
                text_ms,
                vae_encode_ms,
                denoise_ms,
            },
            confidence,
        })
    }
}

struct Job {
    req: PolicyRequest,
    queued: Instant,
    reply: oneshot::Sender<Result<PolicyReply>>,
}

/// A dedicated thread owning the [`LoadedPolicy`]: requests go through a bounded FIFO queue and
/// are served one at a time in arrival order, off the async executor.
#[derive(Clone)]
pub struct PolicyWorker {
    tx: mpsc::Sender<Job>,
    metadata: serde_json::Value,
}

impl PolicyWorker {
    /// Starts the thread, loads the policy there (`load`) and waits until it is ready.
    pub fn spawn<F>(load: F, queue: usize) -> Result<Self>
    where
        F: FnOnce() -> Result<LoadedPolicy> + Send + 'static,
    {
        let (tx, mut rx) = mpsc::channel::<Job>(queue.max(1));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<serde_json::Value>>();
        std::thread::Builder::new()
            .name("videovla-policy".into())
            .spawn(move || {
                let mut policy = match load() {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(p.metadata()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                while let Some(job) = rx.blocking_recv() {
                    let queue_ms = ms(job.queued);
                    // A panic in one request must not take the server down with it.
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        policy.infer(&job.req)
                    }))
                    .unwrap_or_else(|_| Err(Error::msg("inference panicked (see the server log)")));
                    let _ = job.reply.send(r.map(|mut r| {
                        r.timing.queue_ms = queue_ms;
                        r
                    }));
                }
            })
            .map_err(|e| Error::msg(format!("cannot start the inference thread: {e}")))?;
        let metadata = ready_rx
            .recv()
            .map_err(|_| Error::msg("the inference thread died while loading the policy"))??;
        Ok(Self { tx, metadata })
    }

    /// The policy's metadata (sent to websocket clients on connect).
    pub fn metadata(&self) -> &serde_json::Value {
        &self.metadata
    }

    /// Queues a request and waits for its reply (waits for room when the queue is full).
    pub async fn infer(&self, req: PolicyRequest) -> Result<PolicyReply> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Job {
                req,
                queued: Instant::now(),
                reply,
            })
            .await
            .map_err(|_| Error::msg("the inference thread has stopped"))?;
        rx.await
            .map_err(|_| Error::msg("the inference thread stopped before replying"))?
    }
}
