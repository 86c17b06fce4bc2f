//! The training objective of the release (`VideoDiffusionLoss_withact` + `DiscreteSampling` +
//! the conditioner's text dropout + `SATVideoDiffusionEngine_withact.shared_step`'s observation
//! augmentation and image-latent dropout).
//!
//! Per sample: t uniform in [0, T) (or in this rank's stratum), a = √ᾱ_t from the release's
//! f32 zero-SNR table, x_t = a·x0 + √(1−a²)·ε and a_t = a·act + √(1−a²)·ε_a (same t: sync; own
//! t for actions: async ablation), the model predicts v, x̂0 = a·x_t − √(1−a²)·v and
//! loss = w_v·mean((x̂0−x0)²/(1−a²)) + w_a·mean((â0−act)²/(1−a²)), averaged over the batch.
//! All ops are candle tensor ops, so the loss backpropagates.

use super::model::{Branches, Denoiser, ModelInput, Prediction};
use super::noise::{NoiseSource, Quantize};
use super::schedule::{shift_snr, NoiseSchedule};
use crate::config::DiffusionSection;
use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// Released recipe constants (`videovla_config.yaml`, `diffusion_video.py`).
pub const TEXT_DROPOUT: f64 = 0.1;
pub const IMAGE_DROPOUT: f64 = 0.05;
/// `add_noise_to_first_frame`: σ = exp(N(−3, 0.5)) per sample, in pixel space.
pub const IMAGE_NOISE_LOG_MEAN: f64 = -3.0;
pub const IMAGE_NOISE_LOG_STD: f64 = 0.5;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimestepSampling {
    /// Uniform over all T timesteps.
    Uniform,
    /// `DiscreteSampling(uniform_sampling=True)`: data-parallel ranks split [0, T) into
    /// contiguous strata and each draws from its own.
    Stratified { rank: usize, world_size: usize },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimestepSync {
    /// Video and actions of a sample share t (released).
    Sync,
    /// Actions get their own t (ablation).
    Async,
}

#[derive(Debug, Clone)]
pub struct TrainingObjective {
    /// √ᾱ per t (f32), the release's `DiscreteSampling`/denoiser table.
    table: Vec<f32>,
    pub video_loss_weight: f64,
    pub action_loss_weight: f64,
    pub sampling: TimestepSampling,
    pub sync: TimestepSync,
    pub text_dropout: f64,
    pub image_dropout: f64,
    pub image_noise_log_mean: f64,
    pub image_noise_log_std: f64,
}

/// Noised inputs of one training step.
#[derive(Debug, Clone)]
pub struct NoisedBatch {
    pub video: Tensor,
    pub actions: Tensor,
    pub video_timesteps: Vec<usize>,
    pub action_timesteps: Vec<usize>,
}

#[derive(Debug, Clone)]
pub struct LossOutput {
    /// Scalar: mean over the batch of w_v·video + w_a·action.
    pub total: Tensor,
    /// Per-sample losses `[B]`.
    pub video: Tensor,
    pub action: Tensor,
}

impl TrainingObjective {
    /// The released objective (weights 1/1, stratified-uniform t with one rank, sync, dropout
    /// 0.1 text / 0.05 image, σ_img = exp(N(−3, 0.5))).
    pub fn from_config(d: &DiffusionSection) -> Result<Self> {
        let s = NoiseSchedule::from_config(d)?;
        let mut ac = s.base_alphas_cumprod.clone();
        shift_snr(&mut ac, d.snr_shift_scale);
        let all: Vec<usize> = (0..ac.len()).collect();
        Ok(Self {
            table: super::dpmpp::release_rescaled_sqrt(&ac, &all),
            video_loss_weight: 1.0,
            action_loss_weight: 1.0,
            sampling: TimestepSampling::Stratified {
                rank: 0,
                world_size: 1,
            },
            sync: TimestepSync::Sync,
            text_dropout: TEXT_DROPOUT,
            image_dropout: IMAGE_DROPOUT,
            image_noise_log_mean: IMAGE_NOISE_LOG_MEAN,
            image_noise_log_std: IMAGE_NOISE_LOG_STD,
        })
    }

    pub fn alpha_sqrt(&self, t: usize) -> Result<f32> {
        self.table
            .get(t)
            .copied()
            .ok_or_else(|| Error::msg(format!("timestep {t} out of range 0..{}", self.table.len())))
    }

    /// The [lo, hi) range this rank draws t from.
    pub fn timestep_range(&self) -> Result<(usize, usize)> {
        let n = self.table.len();
        match self.sampling {
            TimestepSampling::Uniform => Ok((0, n)),
            TimestepSampling::Stratified { rank, world_size } => {
                if world_size == 0 || rank >= world_size {
                    return Err(Error::msg(format!(
                        "stratified timesteps: rank {rank} not in 0..{world_size}"
                    )));
                }
                // DiscreteSampling.__init__: the largest group count dividing both.
                let mut i = 1;
                let groups = loop {
                    if !world_size.is_multiple_of(i) || !n.is_multiple_of(world_size / i) {
                        i += 1;
                    } else {
                        break world_size / i;
                    }
                };
                let width = world_size / groups;
                let interval = n / groups;
                let g = rank / width;
                Ok((g * interval, (g + 1) * interval))
            }
        }
    }

    /// Draws t per sample; then noise: (video idx, [async: action idx], video ε, action ε) —
    /// the release's order (randint, randn_like, randn_like).
    pub fn noise(
        &self,
        x0: &Tensor,
        actions: &Tensor,
        noise: &mut NoiseSource,
    ) -> Result<NoisedBatch> {
        let b = x0.dim(0)?;
        if actions.dim(0)? != b {
            return Err(Error::msg(format!(
                "training batch: video has {b} samples, actions {:?}",
                actions.dims()
            )));
        }
        let (lo, hi) = self.timestep_range()?;
        let tv = noise.integers(b, lo, hi, "video timesteps")?;
        let ta = match self.sync {
            TimestepSync::Sync => tv.clone(),
            TimestepSync::Async => noise.integers(b, lo, hi, "action timesteps")?,
        };
        let dev = x0.device();
        let ev = noise.draw(x0.dims(), Quantize::None, dev, "video noise")?;
        let ea = noise.draw(actions.dims(), Quantize::None, dev, "action noise")?;
        let video = self.mix(&x0.to_dtype(DType::F32)?, &ev, &tv)?;
        let actions = self.mix(&actions.to_dtype(DType::F32)?, &ea, &ta)?;
        Ok(NoisedBatch {
            video,
            actions,
            video_timesteps: tv,
            action_timesteps: ta,
        })
    }

    /// Per-sample `[B, 1, ..]` tensors of a and √(1−a²) (f32, as the release computes them).
    fn coef(&self, ts: &[usize], like: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut shape = vec![ts.len()];
        shape.extend(std::iter::repeat_n(1, like.rank() - 1));
        let a: Vec<f32> = ts
            .iter()
            .map(|&t| self.alpha_sqrt(t))
            .collect::<Result<_>>()?;
        let s: Vec<f32> = a.iter().map(|a| (1.0 - a * a).sqrt()).collect();
        Ok((
            Tensor::from_vec(a, shape.as_slice(), like.device())?,
            Tensor::from_vec(s, shape.as_slice(), like.device())?,
        ))
    }

    fn mix(&self, x0: &Tensor, eps: &Tensor, ts: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coef(ts, x0)?;
        Ok((x0.broadcast_mul(&a)? + eps.broadcast_mul(&s)?)?)
    }

    /// Per-sample mean((x̂0 − x0)²/(1 − a²)) with x̂0 = v·(−√(1−a²)) + x_t·a.
    fn stream_loss(&self, v: &Tensor, x_t: &Tensor, x0: &Tensor, ts: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coef(ts, x_t)?;
        let x0_hat = (v.broadcast_mul(&s.neg()?)? + x_t.broadcast_mul(&a)?)?;
        let w: Vec<f32> = ts
            .iter()
            .map(|&t| self.alpha_sqrt(t).map(|a| 1.0 / (1.0 - a * a)))
            .collect::<Result<_>>()?;
        let w = Tensor::from_vec(w, a.dims(), x_t.device())?;
        let b = x_t.dim(0)?;
        let d = (x0_hat - x0.to_dtype(DType::F32)?)?
            .sqr()?
            .broadcast_mul(&w)?;
        Ok(d.reshape((b, ()))?.mean(1)?)
    }

    /// The loss from the model's v-predictions (`pred`: batch B, conditional branch).
    pub fn loss(
        &self,
        nb: &NoisedBatch,
        pred: &Prediction,
        x0: &Tensor,
        actions: &Tensor,
    ) -> Result<LossOutput> {
        if pred.video.dims() != nb.video.dims() || pred.actions.dims() != nb.actions.dims() {
            return Err(Error::msg(format!(
                "loss: prediction shapes video {:?} / actions {:?} do not match the inputs {:?} / {:?}",
                pred.video.dims(),
                pred.actions.dims(),
                nb.video.dims(),
                nb.actions.dims()
            )));
        }
        let video = self.stream_loss(&pred.video, &nb.video, x0, &nb.video_timesteps)?;
        let action = self.stream_loss(&pred.actions, &nb.actions, actions, &nb.action_timesteps)?;
        let total = (video.affine(self.video_loss_weight, 0.0)?
            + action.affine(self.action_loss_weight, 0.0)?)?
        .mean(0)?;
        Ok(LossOutput {
            total,
            video,
            action,
        })
    }

    /// Noise + one model call (its conditioning bound, text already dropped) + loss.
    pub fn step(
        &self,
        model: &mut dyn Denoiser,
        x0: &Tensor,
        actions: &Tensor,
        noise: &mut NoiseSource,
    ) -> Result<(LossOutput, NoisedBatch)> {
        let nb = self.noise(x0, actions, noise)?;
        // The trait carries one timestep per stream: one call when the batch shares t, else
        // one call per sample.
        let pred = if nb
            .video_timesteps
            .iter()
            .all(|&t| t == nb.video_timesteps[0])
            && nb
                .action_timesteps
                .iter()
                .all(|&t| t == nb.action_timesteps[0])
        {
            model.predict_v(&ModelInput {
                video: &nb.video,
                actions: &nb.actions,
                video_timestep: nb.video_timesteps[0],
                action_timestep: nb.action_timesteps[0],
                branches: Branches::Cond,
            })?
        } else {
            let mut v = Vec::new();
            let mut a = Vec::new();
            for i in 0..nb.video_timesteps.len() {
                let p = model.predict_v(&ModelInput {
                    video: &nb.video.narrow(0, i, 1)?,
                    actions: &nb.actions.narrow(0, i, 1)?,
                    video_timestep: nb.video_timesteps[i],
                    action_timestep: nb.action_timesteps[i],
                    branches: Branches::Cond,
                })?;
                v.push(p.video);
                a.push(p.actions);
            }
            Prediction {
                video: Tensor::cat(&v, 0)?,
                actions: Tensor::cat(&a, 0)?,
            }
        };
        Ok((self.loss(&nb, &pred, x0, actions)?, nb))
    }

    /// Text CFG dropout: each sample's embedding times Bernoulli(1 − rate) (the conditioner's
    /// `ucg_rate`; the unconditional embedding is zeros). Draws one keep-mask `[B]`.
    pub fn drop_text(&self, text: &Tensor, noise: &mut NoiseSource) -> Result<Tensor> {
        let b = text.dim(0)?;
        let p = 1.0 - self.text_dropout;
        let keep = noise.values(
            b,
            "text keep-mask",
            |r| {
                if r.uniform() < p {
                    1.0
                } else {
                    0.0
                }
            },
        )?;
        let mut shape = vec![b];
        shape.extend(std::iter::repeat_n(1, text.rank() - 1));
        let keep: Vec<f32> = keep.into_iter().map(|k| k as f32).collect();
        let m = Tensor::from_vec(keep, shape.as_slice(), text.device())?.to_dtype(text.dtype())?;
        Ok(text.broadcast_mul(&m)?)
    }

    /// Pixel-space noise augmentation of the observation frame (`add_noise_to_first_frame`):
    /// image + ε·exp(N(mean, std)) per sample. Draws log σ `[B]`, then ε of `image`'s shape.
    pub fn augment_observation(&self, image: &Tensor, noise: &mut NoiseSource) -> Result<Tensor> {
        let b = image.dim(0)?;
        let (m, s) = (self.image_noise_log_mean, self.image_noise_log_std);
        let log_sigma = noise.values(b, "observation log-sigma", |r| m + s * r.normal())?;
        // torch: normal() in f32, exp in f32, cast to the image dtype.
        let sigma: Vec<f32> = log_sigma.iter().map(|&l| (l as f32).exp()).collect();
        let mut shape = vec![b];
        shape.extend(std::iter::repeat_n(1, image.rank() - 1));
        let sigma =
            Tensor::from_vec(sigma, shape.as_slice(), image.device())?.to_dtype(image.dtype())?;
        let eps = noise
            .draw(
                image.dims(),
                Quantize::None,
                image.device(),
                "observation noise",
            )?
            .to_dtype(image.dtype())?;
        Ok((image + eps.broadcast_mul(&sigma)?)?)
    }

    /// The image condition: the observation latent `[B, 1, C, H, W]` followed by zeros up to
    /// `frames`, all zeros with probability `image_dropout` (one uniform draw per batch, as the
    /// release's `random.random()`).
    pub fn image_condition(
        &self,
        latent: &Tensor,
        frames: usize,
        noise: &mut NoiseSource,
    ) -> Result<Tensor> {
        let (b, f1, c, h, w) = latent.dims5()?;
        if f1 != 1 || frames == 0 {
            return Err(Error::msg(format!(
                "image condition: expected a [B, 1, C, H, W] latent and frames >= 1, found {:?}, frames {frames}",
                latent.dims()
            )));
        }
        let pad = Tensor::zeros((b, frames - 1, c, h, w), latent.dtype(), latent.device())?;
        let img = Tensor::cat(&[latent, &pad], 1)?;
        let u = noise.uniform("image dropout draw")?;
        Ok(if u < self.image_dropout {
            img.zeros_like()?
        } else {
            img
        })
    }
}
