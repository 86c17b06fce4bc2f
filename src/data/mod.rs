//! Robot data: Open X-Embodiment RLDS shards read natively (no TensorFlow), LeRobot datasets,
//! OXE action standardisation, normalisation statistics and training windows.
//!
//! Pipeline: [`rlds::RldsDataset`] / [`lerobot::LeRobotDataset`] → raw [`rlds::Episode`] →
//! [`transforms`] (per-dataset standardisation to the 7-D action, configured by the
//! [`registry`]) → [`stats`] (bounds-q99 normalisation) → [`window`] (frames + action chunk
//! with padding masks) → [`loader`] (seeded weighted mixture on a bounded worker pool).

pub mod augment;
pub mod example;
pub mod features;
pub mod image;
pub mod latent_cache;
pub mod lerobot;
pub mod loader;
pub mod open;
pub mod preprocess;
pub mod proprio;
pub mod registry;
pub mod rlds;
pub mod source;
pub mod stats;
pub mod tfrecord;
pub mod transforms;
pub mod window;
