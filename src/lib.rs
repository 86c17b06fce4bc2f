//! videovla: VideoVLA (a robot policy built from the CogVideoX-5B video diffusion transformer
//! extended with action tokens) on candle.
//!
//! The library holds models, diffusion, data, training, serving and shared infrastructure
//! ([`util`]); it never touches clap. Only [`bundle::hub`] reaches the network: it downloads
//! Hugging Face hub sources missing from the local cache (cargo feature `hub`, default on; off
//! with `HF_HUB_OFFLINE=1`). The `videovla` binary (`src/main.rs`, `src/cli/`) is the
//! user-facing edge.

pub mod bundle;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod device;
pub mod diffusion;
pub mod error;
pub mod eval;
pub mod models;
pub mod pipeline;
pub mod serve;
#[cfg(test)]
pub(crate) mod test_util;
pub mod train;
pub mod util;
pub mod video;

pub use error::{Error, Result};
