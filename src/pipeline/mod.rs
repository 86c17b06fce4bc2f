//! End-to-end inference: instruction + observation image -> action chunk (and imagined video).
//!
//! Memory plan, as the released `sample_video_action.py` orders it: T5 encodes the instructions
//! first and is dropped (or the embedding comes from the cache); the VAE encodes the observation;
//! the DiT (mmap'd/loaded in the chosen dtype) samples; the VAE decoder runs only for `imagine`.

pub mod confidence;
pub mod norm;
pub mod observation;

pub use crate::bundle::hub::HubOptions;
pub use crate::bundle::{
    resolve_source, resolve_source_with, Bundle, BundleOverrides, Component, DitWeights,
    RELEASED_ROBOT_ID,
};
pub use confidence::Agreement;
pub use observation::{load_observation, observation_tensor};

use crate::diffusion::{
    build_sampler, Branches, Denoiser, ModelInput, NoiseSource, Prediction, SampleShape,
    SamplerOverrides,
};
use crate::models::t5::{encode_instructions, EmbeddingCache, EncodeOptions, T5Tokenizer};
use crate::models::transformer::{DitInputs, RopeTables, Transformer};
use crate::models::vae::{from_dit_latents, to_dit_latents, AutoencoderKLCogVideoX, VaeParts};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::time::Instant;

/// Text, image latents and robot ids of one branch layout, already in the model dtype.
struct Conditioning {
    text: Tensor,
    image: Tensor,
    ids: Tensor,
}

/// The DiT with its conditioning bound: what the samplers drive. The conditional and the
/// [uncond, cond] CFG batches are built once here, not per denoising step.
pub struct DitDenoiser<'a> {
    dit: &'a Transformer,
    cond: Conditioning,
    both: Conditioning,
    rope: Option<RopeTables>,
    /// Model calls made so far (for timing reports).
    pub calls: usize,
    /// Ticked once per model call (one call per sampler step; CFG batches both branches).
    pub progress: Option<indicatif::ProgressBar>,
}

impl<'a> DitDenoiser<'a> {
    /// `text` `[B, L, D]`, `image_latents` `[B, F, C, H, W]` (frame 0 = scaled observation latent,
    /// rest zeros), `robot_ids` `[B]`.
    pub fn new(
        dit: &'a Transformer,
        text: &Tensor,
        image_latents: &Tensor,
        robot_ids: &Tensor,
        rope: Option<RopeTables>,
        progress: Option<indicatif::ProgressBar>,
    ) -> Result<Self> {
        let dt = dit.dtype();
        let text = text.to_dtype(dt)?;
        let image = image_latents.to_dtype(dt)?;
        // Released CFG batch: [uncond (zero text), cond], same image/actions/robot id.
        let both = Conditioning {
            text: Tensor::cat(&[&text.zeros_like()?, &text], 0)?,
            image: Tensor::cat(&[&image, &image], 0)?,
            ids: Tensor::cat(&[robot_ids, robot_ids], 0)?,
        };
        let cond = Conditioning {
            text,
            image,
            ids: robot_ids.clone(),
        };
        Ok(Self {
            dit,
            cond,
            both,
            rope,
            calls: 0,
            progress,
        })
    }

    fn forward(
        &self,
        video: &Tensor,
        actions: &Tensor,
        t: usize,
        action_t: usize,
        c: &Conditioning,
    ) -> Result<Prediction> {
        let dt = self.dit.dtype();
        let b = video.dim(0)?;
        let timestep = Tensor::full(t as f32, b, video.device())?;
        // Async noising (`denoise_async`): the action tokens get their own timestep; a shared
        // one stays on the released single-timestep path.
        let action_timestep = if action_t != t {
            Some(Tensor::full(action_t as f32, b, video.device())?)
        } else {
            None
        };
        let video_in = video.to_dtype(dt)?;
        let actions_in = actions.to_dtype(dt)?;
        let out = self.dit.forward(&DitInputs {
            hidden_states: &video_in,
            image_latents: Some(&c.image),
            encoder_hidden_states: &c.text,
            timestep: &timestep,
            action_timestep: action_timestep.as_ref(),
            actions: Some(&actions_in),
            robot_ids: Some(&c.ids),
            rope: self.rope.as_ref(),
        })?;
        let action = out
            .action
            .ok_or_else(|| Error::msg("the transformer has no action head (num_action_tokens = 0): not a VideoVLA checkpoint"))?;
        Ok(Prediction {
            video: out.video.to_dtype(DType::F32)?,
            actions: action.to_dtype(DType::F32)?,
        })
    }
}

impl Denoiser for DitDenoiser<'_> {
    fn predict_v(&mut self, input: &ModelInput) -> Result<Prediction> {
        self.calls += 1;
        if let Some(p) = &self.progress {
            p.inc(1);
        }
        let (t, ta) = (input.video_timestep, input.action_timestep);
        let p = match input.branches {
            Branches::Cond => self.forward(input.video, input.actions, t, ta, &self.cond)?,
            Branches::UncondCond => {
                let two = |x: &Tensor| Tensor::cat(&[x, x], 0);
                self.forward(&two(input.video)?, &two(input.actions)?, t, ta, &self.both)?
            }
        };
        let at = |what: &str| {
            format!(
                "denoise, model call {} (timestep {t}): the transformer's {what}",
                self.calls
            )
        };
        crate::util::ensure_finite(&p.actions, &at("action prediction"))?;
        crate::util::ensure_finite(&p.video, &at("video prediction"))?;
        Ok(p)
    }
}

/// One observation + instruction.
#[derive(Debug, Clone)]
pub struct Request {
    pub image: crate::data::image::Rgb8,
    pub instruction: String,
}

/// Everything `predict` needs beyond the requests.
#[derive(Debug, Clone)]
pub struct PredictOptions {
    pub sampler: SamplerOverrides,
    pub seed: u64,
    pub robot_id: u32,
    /// Latent frames to imagine (including the observation frame); None = the config's.
    pub latent_frames: Option<usize>,
    pub dtype: DType,
    pub device: Device,
    pub text_cache: Option<std::path::PathBuf>,
    /// Keep the VAE loaded and decode the predicted latents (imagine).
    pub decode: bool,
    pub progress: bool,
    /// Replaces every random draw (for parity tests against recorded reference runs).
    pub noise: Option<InjectedNoise>,
    /// Chunks drawn per request (1 = one chunk; more: see [`confidence`]).
    pub samples: usize,
}

/// Recorded draws: the observation posterior noise and the sampler's draws in order.
#[derive(Debug, Clone)]
pub struct InjectedNoise {
    /// `[B, C, 1, h, w]` standard normal for `mean + std * eps`.
    pub observation: Tensor,
    /// Initial video, initial actions, then the per-step draws (see `Sampler::plan`).
    pub sampler: Vec<Tensor>,
}

/// Wall-clock time per stage, in milliseconds.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Timing {
    pub text: f64,
    pub vae_encode: f64,
    pub denoise: f64,
    pub vae_decode: f64,
    pub total: f64,
}

/// Output of one batched `predict`.
pub struct PredictOutput {
    /// `[B, K, action_dim]` raw (normalised) actions, as the model outputs them.
    pub raw_actions: Tensor,
    /// `[B, F, C, h, w]` predicted video latents (scaled, as the DiT sees them).
    pub latents: Tensor,
    /// `[B, 3, T, H, W]` decoded frames in [-1, 1] when `decode` was set.
    pub video: Option<Tensor>,
    pub timing: Timing,
    pub model_calls: usize,
    /// The agreement of the chunks when more than one was drawn per request.
    pub agreement: Option<Agreement>,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Stage 1: tokenizes and encodes the instructions (`[B, L, D]`); T5 is loaded only on cache
/// misses and dropped before this returns.
pub fn encode_text(
    bundle: &Bundle,
    texts: &[&str],
    dtype: DType,
    dev: &Device,
    cache: Option<&std::path::Path>,
) -> Result<Tensor> {
    let tokenizer = T5Tokenizer::from_path(&bundle.tokenizer)?;
    let cache = cache.map(EmbeddingCache::open).transpose()?;
    let encoded = encode_instructions(
        &tokenizer,
        texts,
        &EncodeOptions {
            model_dir: &bundle.text_encoder,
            dtype,
            device: dev,
            max_length: bundle.config.text.max_length,
            batch_size: texts.len(),
            cache: cache.as_ref(),
            model_id: None,
        },
    )?;
    crate::util::ensure_finite(&encoded.embeddings, "text encoder (T5) output")?;
    Ok(encoded.embeddings)
}

/// Stage 2: `[B, 3, 1, H, W]` observations in [-1, 1] at the model resolution.
pub fn observations(bundle: &Bundle, requests: &[Request], dev: &Device) -> Result<Tensor> {
    let (h, w) = bundle.config.image_size();
    let obs = requests
        .iter()
        .map(|r| observation_tensor(&r.image, h, w, dev))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&obs, 0)?)
}

/// Stage 2b: the image condition `[B, F, C, h, w]`: frame 0 = scaling x posterior sample of the
/// observation (as the released `encode_first_stage`), the other frames zeros.
pub fn image_latents(
    vae: &AutoencoderKLCogVideoX,
    obs: &Tensor,
    scaling_factor: f64,
    frames: usize,
    noise: Option<&Tensor>,
    seed: u64,
) -> Result<Tensor> {
    let posterior = vae.encode(&obs.to_dtype(vae.dtype())?)?;
    let z0 = match noise {
        Some(n) => posterior.sample_with_noise(&n.to_dtype(posterior.mode().dtype())?)?,
        None => posterior.sample(seed ^ OBS_NOISE_SALT)?,
    };
    let z0 = to_dit_latents(&z0, scaling_factor)?; // B,1,C,h,w
    crate::util::ensure_finite(&z0, "VAE encode: the observation latent")?;
    let (b, _, c, lh, lw) = z0.dims5()?;
    if frames > 1 {
        Ok(Tensor::cat(
            &[
                &z0,
                &Tensor::zeros((b, frames - 1, c, lh, lw), DType::F32, z0.device())?,
            ],
            1,
        )?)
    } else {
        Ok(z0)
    }
}

/// Stage 3: joint denoising of video latents and actions.
pub fn denoise(
    bundle: &Bundle,
    dit: &Transformer,
    text: Tensor,
    image_latents: Tensor,
    opts: &PredictOptions,
) -> Result<(crate::diffusion::SampleOutput, usize)> {
    let cfg = &bundle.config;
    let (b, frames, c, lh, lw) = image_latents.dims5()?;
    let dev = image_latents.device().clone();
    let sampler = build_sampler(&cfg.diffusion, &opts.sampler)?;
    let robot_ids = Tensor::full(opts.robot_id, b, &dev)?;
    let rope = if dit.config().use_rotary_positional_embeddings {
        Some(dit.rope_tables(frames, lh, lw)?)
    } else {
        None
    };
    let progress = opts.progress.then(|| {
        let p = indicatif::ProgressBar::new(sampler.num_steps() as u64);
        p.set_style(
            indicatif::ProgressStyle::with_template(
                "denoising {bar:30} {pos}/{len} steps [{elapsed_precise} < {eta_precise}]",
            )
            .expect("valid template"),
        );
        p
    });
    let mut den = DitDenoiser::new(dit, &text, &image_latents, &robot_ids, rope, progress)?;
    let shape = SampleShape {
        video: vec![b, frames, c, lh, lw],
        actions: vec![b, cfg.model.num_action_tokens, cfg.model.action_dim],
        device: dev,
    };
    let mut noise = match &opts.noise {
        Some(n) => NoiseSource::injected(n.sampler.iter().cloned()),
        None => NoiseSource::seeded(opts.seed),
    };
    let out = sampler.sample(&mut den, &shape, &mut noise, false)?;
    if let Some(p) = &den.progress {
        p.finish_and_clear();
    }
    // Finite model outputs can still overflow in the sampler's arithmetic (a huge --cfg-scale).
    crate::util::ensure_finite(&out.actions, "denoise: the sampled actions")?;
    crate::util::ensure_finite(&out.video, "denoise: the sampled video latents")?;
    Ok((out, den.calls))
}

/// Stage 3 with `opts.samples` chunks per request: one denoise over the requests repeated
/// `samples` times (each row draws its own noise), then the medoid chunk of each request and
/// the agreement of all (`None` for one sample, which is exactly [`denoise`]).
pub fn denoise_samples(
    bundle: &Bundle,
    dit: &Transformer,
    text: Tensor,
    image_latents: Tensor,
    opts: &PredictOptions,
) -> Result<(crate::diffusion::SampleOutput, usize, Option<Agreement>)> {
    let n = opts.samples;
    confidence::check_samples(n)?;
    if n == 1 {
        let (out, calls) = denoise(bundle, dit, text, image_latents, opts)?;
        return Ok((out, calls, None));
    }
    if opts.noise.is_some() {
        return Err(Error::msg(
            "--samples > 1 draws its own noise: it cannot replay injected noise",
        ));
    }
    let text = confidence::repeat_batch(&text, n)?;
    let image = confidence::repeat_batch(&image_latents, n)?;
    let (out, calls) = denoise(bundle, dit, text, image, opts)?;
    let a = confidence::agreement(&out.actions, &out.video, n)?;
    let chosen = crate::diffusion::SampleOutput {
        video: confidence::select(&out.video, n, &a.chosen)?,
        actions: confidence::select(&out.actions, n, &a.chosen)?,
        trace: out.trace,
    };
    Ok((chosen, calls, Some(a)))
}

/// Runs the whole pipeline on a batch of requests.
pub fn predict(
    bundle: &Bundle,
    requests: &[Request],
    opts: &PredictOptions,
) -> Result<PredictOutput> {
    if requests.is_empty() {
        return Err(Error::msg("predict: no requests"));
    }
    let cfg = &bundle.config;
    let frames = cfg.sample_latent_frames(opts.latent_frames)?;
    let t_total = Instant::now();
    let dev = &opts.device;

    let t0 = Instant::now();
    let texts: Vec<&str> = requests.iter().map(|r| r.instruction.as_str()).collect();
    let text = encode_text(bundle, &texts, opts.dtype, dev, opts.text_cache.as_deref())?;
    let text_ms = ms(t0);

    let t0 = Instant::now();
    let vae_dt = vae_dtype(opts.dtype, dev);
    let vae = AutoencoderKLCogVideoX::load_parts(&bundle.vae, vae_dt, dev, VaeParts::Encoder)?;
    let obs = observations(bundle, requests, dev)?;
    let noise = opts.noise.as_ref().map(|n| &n.observation);
    let image = image_latents(&vae, &obs, cfg.vae.scaling_factor, frames, noise, opts.seed)?;
    // The encoder is dropped before the DiT loads; imagine loads the decoder after the DiT is gone.
    drop(vae);
    let vae_encode_ms = ms(t0);

    let t0 = Instant::now();
    let dit = load_dit(bundle, opts.dtype, dev)?;
    let (out, model_calls, agreement) = denoise_samples(bundle, &dit, text, image, opts)?;
    drop(dit);
    let denoise_ms = ms(t0);

    // Imagine: decode the latents (the VAE batches latent frames as the released code does).
    let t0 = Instant::now();
    let video = match opts.decode {
        true => {
            let vae =
                AutoencoderKLCogVideoX::load_parts(&bundle.vae, vae_dt, dev, VaeParts::Decoder)?;
            let z = from_dit_latents(&out.video, cfg.vae.scaling_factor)?.to_dtype(vae.dtype())?;
            let v = vae.decode(&z)?.to_dtype(DType::F32)?;
            crate::util::ensure_finite(&v, "VAE decode: the imagined frames")?;
            Some(v)
        }
        false => None,
    };
    let vae_decode_ms = if video.is_some() { ms(t0) } else { 0.0 };
    Ok(PredictOutput {
        raw_actions: out.actions,
        latents: out.video,
        video,
        timing: Timing {
            text: text_ms,
            vae_encode: vae_encode_ms,
            denoise: denoise_ms,
            vae_decode: vae_decode_ms,
            total: ms(t_total),
        },
        model_calls,
        agreement,
    })
}

/// Seed salt for the observation posterior sample, so it differs from the sampler's stream.
const OBS_NOISE_SALT: u64 = 0x5EED_0B5E_7A71_0000;

/// candle's CPU backend has no bf16 conv2d: the VAE runs in f32 there.
fn vae_dtype(dtype: DType, dev: &Device) -> DType {
    if dev.is_cpu() && dtype == DType::BF16 {
        tracing::warn!("bf16 convolutions are not supported on CPU: running the VAE in f32");
        DType::F32
    } else {
        dtype
    }
}

/// Loads the DiT of a bundle (our layout or the released SAT checkpoint).
pub fn load_dit(bundle: &Bundle, dtype: DType, dev: &Device) -> Result<Transformer> {
    use crate::models::transformer::{load, LoadOptions};
    let opts = LoadOptions {
        config: Some(bundle.config.model.clone()),
        ..Default::default()
    };
    match &bundle.dit {
        DitWeights::Safetensors(files) if files.len() == 1 => load(&files[0], &opts, dtype, dev),
        DitWeights::Safetensors(_) => load(&bundle.root, &opts, dtype, dev),
        DitWeights::Sat(p) => load(p, &opts, dtype, dev),
    }
}
