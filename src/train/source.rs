//! Where training batches come from: one [`WindowSource`] trait over the run's datasets, with
//! on-the-fly windows ([`OnTheFly`]: decoded RLDS / LeRobot episodes, optionally augmented
//! OpenVLA-style by `data.augment`) and the `videovla preprocess` latent cache
//! ([`super::latent_source::CachedWindows`]).
//!
//! Sample k of the stream is drawn from a generator seeded by (seed, k) alone, so the source's
//! whole state is the count of samples drawn (`TrainerState::samples_drawn`).
//!
//! The trainer says which windows need their pixels ([`Pixels`]): a window whose VAE latents it
//! has memoised comes without frames, saving its JPEG decoding and resizing.

use super::batch::Batch;
use super::datasets::Datasets;
use super::seed::{self, mix};
use super::text::TextEmbeddings;
use crate::data::augment::{augment_windows, AugmentConfig};
use crate::data::window::Window;
use crate::Result;
use candle_core::Device;

/// Whether the window of (dataset, episode, start step) needs its frames.
pub type Pixels<'a> = &'a dyn Fn(&str, usize, usize) -> bool;

/// Every window needs its frames.
pub fn all_pixels(_: &str, _: usize, _: usize) -> bool {
    true
}

/// A seeded stream of training batches.
pub trait WindowSource: Send {
    /// The batch of stream samples `first .. first + n`, frames only where `pixels` says.
    fn batch(
        &mut self,
        data: &mut Datasets,
        text: &mut TextEmbeddings,
        first: u64,
        n: usize,
        dev: &Device,
        pixels: Pixels,
    ) -> Result<Batch>;
}

/// Windows decoded from the training episodes as they are drawn.
pub struct OnTheFly {
    pub seed: u64,
    /// Image augmentation of each window (off unless `augment.enabled`), drawn from the
    /// sample's seed.
    pub augment: AugmentConfig,
}

impl OnTheFly {
    /// Training sample `k`, its frames only where `pixels` says.
    pub fn window(&self, data: &mut Datasets, k: u64, pixels: Pixels) -> Result<Window> {
        let s = mix(&[self.seed, seed::SAMPLE, k]);
        let mut w = data.draw(s, false, pixels)?;
        augment_windows(std::slice::from_mut(&mut w), &data.spec, &self.augment, s);
        Ok(w)
    }
}

impl WindowSource for OnTheFly {
    fn batch(
        &mut self,
        data: &mut Datasets,
        text: &mut TextEmbeddings,
        first: u64,
        n: usize,
        dev: &Device,
        pixels: Pixels,
    ) -> Result<Batch> {
        let windows = (first..first + n as u64)
            .map(|k| self.window(data, k, pixels))
            .collect::<Result<Vec<_>>>()?;
        Batch::from_windows(&windows, &data.spec, text, dev)
    }
}
