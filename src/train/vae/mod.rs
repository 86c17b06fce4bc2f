//! `videovla train-vae`: trains the `AutoencoderKLCogVideoX` that inference uses, from scratch
//! or from a diffusers `vae/` (whole, or decoder-only), on clips of the registered datasets.
//! Its parts: the recipe (`config`), the parameters and their init (`params`), the objective
//! and PSNR (`loss`), held-out clip validation (`eval`), checkpoints holding a diffusers
//! `vae/` (`checkpoint`), the train records and charts (`plot`) and the loop (`trainer`),
//! which reuses the DiT trainer's datasets, optimiser step, AdamW, LR schedule, metrics log and
//! checkpoint publication.

pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod loss;
pub mod params;
pub mod plot;
pub mod trainer;

pub use config::{ReconLoss, TrainPart, VaeTrainConfig};
pub use trainer::{train_vae, VaeTrainOptions, VaeTrainSummary};
