//! Batching: windows (pixels) or latent-cache samples (posterior moments) stacked with their
//! text embeddings and normalised actions into what the objective reads.

use super::text::TextEmbeddings;
use crate::data::latent_cache::LatentSample;
use crate::data::window::{Window, WindowSpec};
use crate::{Error, Result};
use candle_core::{Device, Tensor};

/// A batch ready for the objective.
pub struct Batch {
    /// `[B, F, 3, H, W]` frames in [-1, 1] (None for a batch from the latent cache).
    pub frames: Option<Tensor>,
    /// `[B, 2C, F', h, w]` cached VAE posterior moments (mean, then log-variance; unscaled).
    pub moments: Option<Tensor>,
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
            .map(|w| w.frames_tensor(spec, dev))
            .collect::<Result<Vec<_>>>()?;
        let actions = windows
            .iter()
            .map(|w| w.actions_tensor(dev))
            .collect::<Result<Vec<_>>>()?;
        let instructions: Vec<&str> = windows.iter().map(|w| w.instruction.as_str()).collect();
        Ok(Self {
            frames: Some(Tensor::stack(&frames, 0)?),
            moments: None,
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
            frames: None,
            moments: Some(Tensor::stack(&moments, 0)?.to_device(dev)?),
            actions: Tensor::stack(&actions, 0)?.to_device(dev)?,
            text: Tensor::stack(&text, 0)?.to_device(dev)?,
            keys: samples
                .iter()
                .map(|s| (s.meta.dataset.clone(), s.meta.episode, s.meta.step))
                .collect(),
        })
    }

    pub fn frames(&self) -> Result<&Tensor> {
        self.frames
            .as_ref()
            .ok_or_else(|| Error::msg("a latent-cache batch has no pixel frames"))
    }
}
