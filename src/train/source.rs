//! Where training batches come from: one [`WindowSource`] trait over the run's datasets, with
//! on-the-fly windows ([`OnTheFly`]: decoded RLDS / LeRobot episodes, optionally augmented
//! OpenVLA-style by `data.augment`) and the `videovla preprocess` latent cache
//! ([`super::latent_source::CachedWindows`]).
//!
//! Sample k of the stream is drawn from a generator seeded by (seed, k) alone, so the source's
//! whole state is the count of samples drawn (`TrainerState::samples_drawn`).

use super::batch::Batch;
use super::datasets::Datasets;
use super::seed::{self, mix};
use super::text::TextEmbeddings;
use crate::data::augment::{augment_windows, AugmentConfig};
use crate::data::window::Window;
use crate::Result;
use candle_core::Device;

/// A seeded stream of training batches.
pub trait WindowSource {
    /// The batch of stream samples `first .. first + n`.
    fn batch(
        &mut self,
        data: &mut Datasets,
        text: &mut TextEmbeddings,
        first: u64,
        n: usize,
        dev: &Device,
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
    /// Training sample `k`.
    pub fn window(&self, data: &mut Datasets, k: u64) -> Result<Window> {
        let s = mix(&[self.seed, seed::SAMPLE, k]);
        let mut w = data.draw(s, false)?;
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
    ) -> Result<Batch> {
        let windows = (first..first + n as u64)
            .map(|k| self.window(data, k))
            .collect::<Result<Vec<_>>>()?;
        Batch::from_windows(&windows, &data.spec, text, dev)
    }
}
