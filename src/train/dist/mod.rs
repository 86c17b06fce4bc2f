//! Data-parallel training, one process per GPU, as torch.distributed runs the release's
//! trainer: every rank holds the whole model, draws its own shard of the sample stream, and
//! the ranks sum their gradients with NCCL (bucketed, [`bucket`]) before identical clipping
//! and AdamW steps, so the weights stay identical without ever being sent.
//!
//! A rank learns its place from torchrun's variables (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`,
//! [`DistConfig::from_env`]); the NCCL id travels through a shared file ([`rendezvous`]).
//! The collective itself is NCCL's ([`nccl`], feature `nccl`); the rest (sharding, strata,
//! bucketing, the step's agreement on non-finite values) is device-generic and CPU-tested
//! against any [`GradReducer`].

pub mod bucket;
pub mod job;
#[cfg(feature = "nccl")]
pub mod nccl;
pub mod rendezvous;

pub use job::{DistConfig, GradReducer, Shard, LOCAL_RANK_VAR, RANK_VAR, WORLD_SIZE_VAR};

use crate::{Error, Result};
use candle_core::Device;
use std::path::Path;
use std::time::Duration;

/// Ok when this build can join a data-parallel job (feature `nccl`); otherwise the error
/// saying how to rebuild.
pub fn require_nccl(cfg: &DistConfig) -> Result<()> {
    if cfg!(feature = "nccl") {
        Ok(())
    } else {
        Err(no_nccl(cfg))
    }
}

fn no_nccl(cfg: &DistConfig) -> Error {
    Error::msg(format!(
        "RANK={} WORLD_SIZE={}: data-parallel training needs NCCL, and this videovla was built \
         without it (rebuild with `cargo build --release --features nccl`, which needs the CUDA \
         toolkit and NCCL)",
        cfg.rank, cfg.world_size
    ))
}

/// Connects this rank to the job over NCCL on `dev` (a CUDA device), the NCCL id passing
/// through the rendezvous file (rank 0 writes it; the others wait up to `timeout`).
pub fn connect(
    cfg: &DistConfig,
    dev: &Device,
    rendezvous: &Path,
    timeout: Duration,
) -> Result<Box<dyn GradReducer>> {
    #[cfg(feature = "nccl")]
    {
        Ok(Box::new(nccl::NcclReducer::connect(
            cfg, dev, rendezvous, timeout,
        )?))
    }
    #[cfg(not(feature = "nccl"))]
    {
        let _ = (dev, rendezvous, timeout);
        Err(no_nccl(cfg))
    }
}
