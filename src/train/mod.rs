//! `videovla train`: the training loop (`trainer`), its recipe (`config`),
//! trainable/frozen parameters behind one `VarBuilder` (`params`), AdamW + clipping +
//! accumulation (`optim`), the LR schedule (`lr`), atomic checkpoints (`checkpoint`),
//! `metrics.jsonl` (`metrics`) and `loss.png` (`plot`).

pub mod checkpoint;
pub mod config;
pub mod lr;
pub mod merge;
pub mod metrics;
pub mod optim;
pub mod params;
pub mod tensorboard;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{train, TrainOptions, TrainSummary};
