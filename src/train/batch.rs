//! Batching: windows (pixels) or latent-cache samples (posterior moments) stacked with their
//! text embeddings and normalised actions into what the objective reads.

use super::text::TextEmbeddings;
use crate::data::latent_cache::LatentSample;
use crate::data::window::{Window, WindowSpec};
use crate::{Error, Result};
use candle_core::{Device, Tensor};

/// A batch ready for the objective.
pub struct Batch {
    /// `[F, 3, H, W]` frames in [-1, 1] per sample: `None` for a window built without them (the
    /// trainer holds its latents) and for every sample of the latent cache.
    pub frames: Vec<Option<Tensor>>,
    /// `[B, 2C, F', h, w]` VAE posterior moments of the video (mean, then log-variance;
    /// unscaled): stored in the latent cache, or attached ahead of the step by
    /// `Engine::attach_moments`; `None` until then.
    pub moments: Option<Tensor>,
    /// `[B, 2C, 1, h, w]` moments of each observation (pixel frame 0) encoded on its own, as
    /// the release encodes the image condition; attached as `moments`. Never set for the latent
    /// cache, whose observation is the first latent frame of `moments`.
    pub obs_moments: Option<Tensor>,
    /// Samples of the latent cache (no pixels, no observation encoding of their own).
    pub cached: bool,
    pub actions: Tensor,
    pub text: Tensor,
    /// (dataset, episode, start step) per sample: the key of the latent memo.
    pub keys: Vec<(String, usize, usize)>,
}

impl Batch {
    /// A batch of windows, their instructions embedded through `text`.
    pub fn from_windows(
        windows: &[Window],
        spec: &WindowSpec,
        text: &mut TextEmbeddings,
        dev: &Device,
    ) -> Result<Self> {
        let frames = windows
            .iter()
            .map(|w| {
                (!w.frames.is_empty())
                    .then(|| w.frames_tensor(spec, dev))
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        let actions = windows
            .iter()
            .map(|w| w.actions_tensor(dev))
            .collect::<Result<Vec<_>>>()?;
        let instructions: Vec<&str> = windows.iter().map(|w| w.instruction.as_str()).collect();
        Ok(Self {
            frames,
            moments: None,
            obs_moments: None,
            cached: false,
            actions: Tensor::stack(&actions, 0)?,
            text: text.embed(&instructions)?.to_device(dev)?,
            keys: windows
                .iter()
                .map(|w| (w.dataset.clone(), w.episode, w.step))
                .collect(),
        })
    }

    /// A batch of latent-cache samples: moments, text embeddings and actions as stored.
    pub fn from_cached(samples: &[LatentSample], dev: &Device) -> Result<Self> {
        let moments = samples
            .iter()
            .map(|s| Ok(Tensor::cat(&[&s.video_mean, &s.video_logvar], 0)?))
            .collect::<Result<Vec<_>>>()?;
        let actions: Vec<Tensor> = samples.iter().map(|s| s.actions.clone()).collect();
        let text: Vec<Tensor> = samples.iter().map(|s| s.text_embedding.clone()).collect();
        Ok(Self {
            frames: vec![None; samples.len()],
            moments: Some(Tensor::stack(&moments, 0)?.to_device(dev)?),
            obs_moments: None,
            cached: true,
            actions: Tensor::stack(&actions, 0)?.to_device(dev)?,
            text: Tensor::stack(&text, 0)?.to_device(dev)?,
            keys: samples
                .iter()
                .map(|s| (s.meta.dataset.clone(), s.meta.episode, s.meta.step))
                .collect(),
        })
    }

    /// Sample `i`'s frames as `[1, F, 3, H, W]`.
    pub fn window_frames(&self, i: usize) -> Result<Tensor> {
        match self.frames.get(i) {
            Some(Some(f)) => Ok(f.unsqueeze(0)?),
            _ => Err(Error::msg(format!(
                "sample {i} of the batch has no pixel frames (a latent-cache sample, or a \
                 window built without them)"
            ))),
        }
    }

    /// All frames, `[B, F, 3, H, W]`.
    pub fn frames(&self) -> Result<Tensor> {
        let all = (0..self.frames.len())
            .map(|i| self.window_frames(i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::cat(&all, 0)?)
    }
}
