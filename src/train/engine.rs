//! The training objective on one batch, as the released `SATVideoDiffusionEngine_withact`:
//! frozen VAE latents (+ the observation image condition) → `TrainingObjective` noising →
//! DiT forward over the trainable / frozen parameters → video + action loss.

use super::batch::Batch;
use super::config::{Posterior, TrainConfig};
use super::params::TrainParams;
use super::seed::{self, mix};
use super::step::MicroLoss;
use crate::diffusion::{NoiseSource, Prediction, TrainingObjective};
use crate::models::transformer::{DitInputs, GradSink, Objective, Transformer};
use crate::models::vae::{to_dit_latents, AutoencoderKLCogVideoX, DiagonalGaussian};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::sync::Mutex;

/// Everything a loss needs.
pub struct Engine<'a> {
    pub r: &'a TrainConfig,
    pub dev: &'a Device,
    pub compute: DType,
    pub vae: AutoencoderKLCogVideoX,
    pub objective: TrainingObjective,
    pub params: TrainParams,
    /// Video posterior moments per window (`data.memo_latents` entries at most).
    pub memo: Mutex<HashMap<WindowKey, Tensor>>,
    /// Observation (pixel frame 0) posterior moments per window, as `memo`.
    pub obs_memo: Mutex<HashMap<WindowKey, Tensor>>,
}

/// (dataset, episode, start step): the key of a window's memoised moments.
pub type WindowKey = (String, usize, usize);

pub fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

pub fn mean_f64(t: &Tensor) -> Result<f64> {
    scalar(&t.to_dtype(DType::F32)?.mean_all()?)
}

impl Engine<'_> {
    /// The DiT over the current parameters.
    pub fn model(&self) -> Result<Transformer> {
        Transformer::new(&self.r.config.model, self.params.var_builder(self.dev))
    }

    pub fn latent_frames(&self) -> usize {
        match self.r.config.model.objective {
            Objective::ActionOnly => 1,
            _ => self.r.config.model.latent_frames(),
        }
    }

    /// Posterior sample x scaling of `[B, F, 3, H, W]` frames as `[B, F', C, h, w]`.
    pub fn encode(&self, frames: &Tensor, seed: u64) -> Result<Tensor> {
        let x = frames
            .permute((0, 2, 1, 3, 4))?
            .to_dtype(self.vae.dtype())?;
        let z = self.vae.encode(&x)?.sample(seed)?;
        Ok(to_dit_latents(&z, self.r.config.vae.scaling_factor)?)
    }

    fn draw(&self, post: &DiagonalGaussian, seed: u64) -> Result<Tensor> {
        Ok(match self.r.data.vae_posterior {
            Posterior::Sample => post.sample(seed)?,
            Posterior::Mode => post.mode().clone(),
        })
    }

    /// Posterior draw (`data.vae_posterior`) x scaling of moments `[B, 2C, F, h, w]`, as
    /// `[B, F, C, h, w]`: the DiT's clean video latents.
    fn scaled_draw(&self, moments: &Tensor, seed: u64) -> Result<Tensor> {
        let post = DiagonalGaussian::from_moments(moments)?;
        Ok(to_dit_latents(
            &self.draw(&post, seed)?,
            self.r.config.vae.scaling_factor,
        )?)
    }

    /// The frozen encoder's moments `[1, 2C, F', h, w]` of one window's `frames` (`[1, F, 3, H,
    /// W]`), memoised under `key` in `memo` while it holds fewer than `data.memo_latents`. The
    /// encoder runs per window, so values do not depend on the batch or on the memo.
    fn moments(
        &self,
        memo: &Mutex<HashMap<WindowKey, Tensor>>,
        key: &WindowKey,
        frames: impl FnOnce() -> Result<Tensor>,
    ) -> Result<Tensor> {
        if let Some(m) = memo.lock().expect("memo lock").get(key) {
            return Ok(m.clone());
        }
        let x = frames()?
            .permute((0, 2, 1, 3, 4))?
            .to_dtype(self.vae.dtype())?;
        let m = self.vae.encode_moments(&x)?;
        let mut memo = memo.lock().expect("memo lock");
        if memo.len() < self.r.data.memo_latents {
            memo.insert(key.clone(), m.clone());
        }
        Ok(m)
    }

    /// The moments `[B, 2C, F', h, w]` of `frames_of` each window's `[1, F, 3, H, W]` frames,
    /// memoised per window in `memo`; a window's frames are read only on a memo miss.
    fn batch_moments(
        &self,
        memo: &Mutex<HashMap<WindowKey, Tensor>>,
        b: &Batch,
        frames_of: impl Fn(Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<Tensor> {
        let ms = b
            .keys
            .iter()
            .enumerate()
            .map(|(i, key)| self.moments(memo, key, || Ok(frames_of(b.window_frames(i)?)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&ms, 0)?)
    }

    /// Whether the loss of window `key` reads its pixels: not once both its memos hold it and
    /// the observation takes no pixel noise.
    pub fn needs_pixels(&self, key: &WindowKey) -> bool {
        self.r.objective.augment_observation
            || !self.memo.lock().expect("memo lock").contains_key(key)
            || !self.obs_memo.lock().expect("memo lock").contains_key(key)
    }

    /// Whether a `train` loss encodes each observation afresh (pixel noise on it).
    fn observation_noise(&self, train: bool) -> bool {
        train && self.r.objective.augment_observation
    }

    /// The video moments of `b`: attached ahead, or from the memo / the encoder now.
    fn video_moments(&self, b: &Batch) -> Result<Tensor> {
        match &b.moments {
            Some(m) => Ok(m.clone()),
            None => self.batch_moments(&self.memo, b, Ok),
        }
    }

    /// The observations' (pixel frame 0) moments of `b`, as [`Self::video_moments`].
    fn observation_moments(&self, b: &Batch) -> Result<Tensor> {
        match &b.obs_moments {
            Some(m) => Ok(m.clone()),
            None => self.batch_moments(&self.obs_memo, b, |f| f.narrow(1, 0, 1)),
        }
    }

    /// Attaches what the frozen encoder gives `b` (from the memo, or encoded on a miss): the
    /// video moments, and the observation's unless a `train` loss puts pixel noise on it. The
    /// trainer's prefetch runs this ahead of the step; the loss computes whatever is still
    /// missing the same way, so the values do not depend on who ran it.
    pub fn attach_moments(&self, b: &mut Batch, train: bool) -> Result<()> {
        b.moments = Some(self.video_moments(b)?);
        if !b.cached && !self.observation_noise(train) {
            b.obs_moments = Some(self.observation_moments(b)?);
        }
        Ok(())
    }

    /// The image condition's clean latents `[B, 1, C, h, w]`: a posterior sample x scaling of
    /// each observation, as [`Self::encode`] of the batch's first frames (the release encodes
    /// the image condition on its own and samples it, `video` moments unused); for the latent
    /// cache, a draw of the first latent frame of `video`; with pixel noise (`train` and
    /// `augment_observation`), the noised frames encoded afresh.
    fn observation_latents(
        &self,
        b: &Batch,
        video: &Tensor,
        train: bool,
        noise: &mut NoiseSource,
        seed: u64,
    ) -> Result<Tensor> {
        if b.cached {
            // The causal VAE's first latent frame depends on pixel frame 0 alone, so it is the
            // observation's latent; pixel noise (`augment_observation`) cannot apply to it.
            return self.scaled_draw(&video.narrow(2, 0, 1)?, seed);
        }
        if self.observation_noise(train) {
            // Pixel noise on the observation makes every encoding new: no memo then.
            let obs = b.frames()?.narrow(1, 0, 1)?;
            let obs = self.objective.augment_observation(&obs, noise)?;
            return self.encode(&obs, seed);
        }
        let post = DiagonalGaussian::from_moments(&self.observation_moments(b)?)?;
        Ok(to_dit_latents(
            &post.sample(seed)?,
            self.r.config.vae.scaling_factor,
        )?)
    }

    /// Loss of one batch with every draw from `seed` (`train`: text dropout, observation noise
    /// and image dropout as the release; off for validation).
    pub fn loss(&self, dit: &Transformer, b: &Batch, seed: u64, train: bool) -> Result<MicroLoss> {
        let mut noise = NoiseSource::seeded(seed);
        let bs = b.actions.dim(0)?;
        let frames_needed = self.latent_frames();
        let video = self.video_moments(b)?;
        // Posterior draw (`data.vae_posterior`) x scaling, fresh from the seed.
        let mut x0 = self.scaled_draw(&video, mix(&[seed, seed::POSTERIOR, 0]))?;
        if x0.dim(1)? > frames_needed {
            x0 = x0.narrow(1, 0, frames_needed)?;
        }
        let text = if train {
            self.objective.drop_text(&b.text, &mut noise)?
        } else {
            b.text.clone()
        };
        let img_seed = mix(&[seed, seed::POSTERIOR, 1]);
        let img = self.observation_latents(b, &video, train, &mut noise, img_seed)?;
        let img = if train {
            self.objective
                .image_condition(&img, frames_needed, &mut noise)?
        } else {
            let mut o = self.objective.clone();
            o.image_dropout = 0.0;
            o.image_condition(&img, frames_needed, &mut noise)?
        };
        let nb = self.objective.noise(&x0, &b.actions, &mut noise)?;
        let ts: Vec<f32> = nb.video_timesteps.iter().map(|&t| t as f32).collect();
        let ts = Tensor::from_vec(ts, bs, self.dev)?;
        // `timestep_sync = async`: the action tokens take their own t (DitInputs::action_timestep).
        let tas = if nb.action_timesteps != nb.video_timesteps {
            let ta: Vec<f32> = nb.action_timesteps.iter().map(|&t| t as f32).collect();
            Some(Tensor::from_vec(ta, bs, self.dev)?)
        } else {
            None
        };
        let ids = Tensor::full(self.r.data.robot_id, bs, self.dev)?;
        let c = self.compute;
        let sink = (train && self.r.gradient_checkpointing).then(GradSink::new);
        let inputs = DitInputs {
            hidden_states: &nb.video.to_dtype(c)?,
            image_latents: Some(&img.to_dtype(c)?),
            encoder_hidden_states: &text.to_dtype(c)?,
            timestep: &ts,
            action_timestep: tas.as_ref(),
            actions: Some(&nb.actions.to_dtype(c)?),
            robot_ids: Some(&ids),
            rope: None,
        };
        let out = match &sink {
            Some(sink) => dit.forward_checkpointed(&inputs, sink)?,
            None => dit.forward(&inputs)?,
        };
        let action = out
            .action
            .ok_or_else(|| Error::msg("the DiT has no action head"))?;
        let pred = Prediction {
            video: out.video.to_dtype(DType::F32)?,
            actions: action.to_dtype(DType::F32)?,
        };
        let l = self.objective.loss(&nb, &pred, &x0, &b.actions)?;
        Ok(MicroLoss {
            video: mean_f64(&l.video)?,
            action: mean_f64(&l.action)?,
            total: l.total,
            sink,
        })
    }
}
