//! The NCCL collective (candle's cudarc bindings): one communicator per rank on its CUDA
//! device's stream, so the all-reduce is ordered with candle's kernels and the gradients never
//! leave the GPU. A tensor reaches NCCL through a [`CustomOp1`] whose CUDA forward hands its
//! buffer to `ncclAllReduce` (sum) into a fresh buffer of the same size.

use super::job::{DistConfig, GradReducer};
use super::rendezvous;
use crate::{Error, Result};
use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
use candle_core::cuda_backend::CudaStorageSlice;
use candle_core::{CpuStorage, CudaStorage, CustomOp1, Device, Layout, Shape, Tensor};
use std::ffi::c_char;
use std::path::Path;
use std::time::Duration;

/// Bytes of an NCCL unique id (`NCCL_UNIQUE_ID_BYTES`).
pub const ID_BYTES: usize = 128;

/// This rank's communicator.
pub struct NcclReducer {
    comm: Comm,
}

impl NcclReducer {
    /// Joins the job: rank 0 creates the id and publishes it, the others read it, then every
    /// rank initialises its communicator (a collective: it returns once all ranks joined).
    pub fn connect(cfg: &DistConfig, dev: &Device, file: &Path, timeout: Duration) -> Result<Self> {
        let Device::Cuda(cuda) = dev else {
            return Err(Error::msg(format!(
                "rank {}: NCCL needs a CUDA device, got {dev:?} (pass --device cuda:N)",
                cfg.rank
            )));
        };
        let nccl = |what: &str, e: &dyn std::fmt::Debug| {
            Error::msg(format!("rank {}: NCCL {what}: {e:?}", cfg.rank))
        };
        let id = if cfg.rank == 0 {
            let id = Id::new().map_err(|e| nccl("unique id", &e))?;
            let bytes: Vec<u8> = id.internal().iter().map(|&c| c as u8).collect();
            rendezvous::publish(file, &bytes)?;
            id
        } else {
            let bytes = rendezvous::wait(file, ID_BYTES, timeout, cfg.rank)?;
            let mut internal = [0 as c_char; ID_BYTES];
            for (d, s) in internal.iter_mut().zip(&bytes) {
                *d = *s as c_char;
            }
            Id::uninit(internal)
        };
        let comm = Comm::from_rank(cuda.cuda_stream(), cfg.rank, cfg.world_size, id)
            .map_err(|e| nccl("communicator init", &e))?;
        if cfg.rank == 0 {
            rendezvous::retire(file);
        }
        tracing::info!(
            "rank {} of {}: NCCL communicator on {dev:?}",
            cfg.rank,
            cfg.world_size
        );
        Ok(Self { comm })
    }
}

impl GradReducer for NcclReducer {
    fn rank(&self) -> usize {
        self.comm.rank()
    }

    fn world_size(&self) -> usize {
        self.comm.world_size()
    }

    fn all_reduce_sum(&self, t: &Tensor) -> Result<Tensor> {
        Ok(t.apply_op1_no_bwd(&AllReduceSum { comm: &self.comm })?)
    }
}

/// `ncclAllReduce(sum)` of a contiguous F32 / F64 CUDA tensor.
struct AllReduceSum<'a> {
    comm: &'a Comm,
}

fn op_error(msg: String) -> candle_core::Error {
    candle_core::Error::Msg(msg)
}

impl CustomOp1 for AllReduceSum<'_> {
    fn name(&self) -> &'static str {
        "nccl-all-reduce-sum"
    }

    fn cpu_fwd(&self, _: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Err(op_error(format!(
            "NCCL all-reduce of a CPU tensor {:?}: data-parallel training runs on CUDA devices",
            l.dims()
        )))
    }

    fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
        let (lo, hi) = l.contiguous_offsets().ok_or_else(|| {
            op_error(format!(
                "NCCL all-reduce: tensor {:?} is not contiguous",
                l.dims()
            ))
        })?;
        let dev = s.device.clone();
        let failed = |e: &dyn std::fmt::Debug| op_error(format!("ncclAllReduce: {e:?}"));
        let out = match &s.slice {
            CudaStorageSlice::F32(src) => {
                let mut dst = dev.alloc_zeros::<f32>(hi - lo)?;
                self.comm
                    .all_reduce(&src.slice(lo..hi), &mut dst, &ReduceOp::Sum)
                    .map_err(|e| failed(&e))?;
                CudaStorage::wrap_cuda_slice(dst, dev)
            }
            CudaStorageSlice::F64(src) => {
                let mut dst = dev.alloc_zeros::<f64>(hi - lo)?;
                self.comm
                    .all_reduce(&src.slice(lo..hi), &mut dst, &ReduceOp::Sum)
                    .map_err(|e| failed(&e))?;
                CudaStorage::wrap_cuda_slice(dst, dev)
            }
            _ => {
                return Err(op_error(format!(
                    "NCCL all-reduce: {:?} tensor, expected f32 or f64",
                    l.dims()
                )))
            }
        };
        Ok((out, l.shape().clone()))
    }
}
