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

    /// Posterior draw (`data.vae_posterior`) x scaling of cached moments `[B, 2C, F, h, w]`, as
    /// `[B, F, C, h, w]`: the rule of [`Self::encode_video`] without the encoder.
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

    /// The posterior of `frames_of` each window's `[1, F, 3, H, W]` frames, its moments memoised
    /// per window in `memo`; a window's frames are read only on a memo miss.
    fn posterior(
        &self,
        memo: &Mutex<HashMap<WindowKey, Tensor>>,
        b: &Batch,
        frames_of: impl Fn(Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<DiagonalGaussian> {
        let ms = b
            .keys
            .iter()
            .enumerate()
            .map(|(i, key)| self.moments(memo, key, || Ok(frames_of(b.window_frames(i)?)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(DiagonalGaussian::from_moments(&Tensor::cat(&ms, 0)?)?)
    }

    /// Whether the loss of window `key` reads its pixels: not once both its memos hold it and
    /// the observation takes no pixel noise.
    pub fn needs_pixels(&self, key: &WindowKey) -> bool {
        self.r.objective.augment_observation
            || !self.memo.lock().expect("memo lock").contains_key(key)
            || !self.obs_memo.lock().expect("memo lock").contains_key(key)
    }

    /// Posterior draw (`data.vae_posterior`) x scaling of each window's frames, `[B, F', C, h,
    /// w]`; the draw is fresh from `seed`.
    fn encode_video(&self, b: &Batch, seed: u64) -> Result<Tensor> {
        let post = self.posterior(&self.memo, b, Ok)?;
        Ok(to_dit_latents(
            &self.draw(&post, seed)?,
            self.r.config.vae.scaling_factor,
        )?)
    }

    /// Posterior sample x scaling of each window's observation (pixel frame 0), `[B, 1, C, h,
    /// w]`, as [`Self::encode`] of the batch's first frames (the release encodes the image
    /// condition on its own and samples it), with the moments memoised per window.
    fn encode_observation(&self, b: &Batch, seed: u64) -> Result<Tensor> {
        let post = self.posterior(&self.obs_memo, b, |f| f.narrow(1, 0, 1))?;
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
        let mut x0 = match &b.moments {
            Some(m) => self.scaled_draw(m, mix(&[seed, seed::POSTERIOR, 0]))?,
            None => self.encode_video(b, mix(&[seed, seed::POSTERIOR, 0]))?,
        };
        if x0.dim(1)? > frames_needed {
            x0 = x0.narrow(1, 0, frames_needed)?;
        }
        let text = if train {
            self.objective.drop_text(&b.text, &mut noise)?
        } else {
            b.text.clone()
        };
        let img = match &b.moments {
            // The causal VAE's first latent frame depends on pixel frame 0 alone, so it is the
            // observation's latent; pixel noise (`augment_observation`) cannot apply to it.
            Some(m) => self.scaled_draw(&m.narrow(2, 0, 1)?, mix(&[seed, seed::POSTERIOR, 1]))?,
            // Pixel noise on the observation makes every encoding new: no memo then.
            None if train && self.r.objective.augment_observation => {
                let obs = b.frames()?.narrow(1, 0, 1)?;
                let obs = self.objective.augment_observation(&obs, &mut noise)?;
                self.encode(&obs, mix(&[seed, seed::POSTERIOR, 1]))?
            }
            None => self.encode_observation(b, mix(&[seed, seed::POSTERIOR, 1]))?,
        };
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
