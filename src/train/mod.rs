//! `videovla train`: the training loop (`trainer`) as a pipeline of small parts — the recipe
//! (`config`), the datasets and their split (`datasets`, `split`), training windows
//! (`source`: on the fly or from the latent cache, `latent_source`), lazily encoded
//! instructions (`text`), batches (`batch`) built ahead of the step (`prefetch`), the objective
//! (`engine`), one optimiser step (`step`, shared with `videovla bench train`), validation
//! (`eval`), trainable/frozen parameters (`params`), AdamW + clipping + accumulation (`optim`),
//! the LR schedule (`lr`), atomic checkpoints (`checkpoint`), `metrics.jsonl` (`metrics`) with
//! its TensorBoard twin (`tensorboard`) and `loss.png` (`plot`); data-parallel ranks over NCCL
//! (`dist`). `vae` trains the VAE (`videovla train-vae`) from the same parts.

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod datasets;
pub mod dist;
pub mod engine;
pub mod eval;
pub mod export;
pub mod latent_source;
pub mod lr;
pub mod merge;
pub mod metrics;
pub mod optim;
pub mod params;
pub mod plot;
pub mod prefetch;
pub mod seed;
pub mod setup;
pub mod source;
pub mod split;
pub mod step;
pub mod tensorboard;
pub mod text;
pub mod trainer;
pub mod vae;

pub use config::TrainConfig;
pub use trainer::{train, train_on, TrainOptions, TrainSummary};
