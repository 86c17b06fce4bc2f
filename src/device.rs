//! Device and dtype selection shared by every command.

use crate::{Error, Result};
use candle_core::{DType, Device};
use std::str::FromStr;

/// Where tensors live: `cpu`, `cuda` or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) => n.parse().map(Self::Cuda).map_err(|_| {
                    Error::msg(format!(
                        "device `{s}`: expected cpu, cuda or cuda:N with N a GPU index"
                    ))
                }),
                None => Err(Error::msg(format!(
                    "device `{s}`: expected cpu, cuda or cuda:N"
                ))),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device; a CUDA request on a build without the `cuda` feature is an error.
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => {
                if !candle_core::utils::cuda_is_available() {
                    return Err(Error::msg(format!(
                        "device cuda:{n} requested, but this videovla was built without CUDA \
                         support (rebuild with `cargo build --release --features cuda`)"
                    )));
                }
                Ok(Device::new_cuda(n)?)
            }
        }
    }

    /// bf16 on CUDA, f32 on CPU (candle's CPU backend has no bf16 conv and emulates bf16 matmul).
    pub fn default_dtype(self) -> DType {
        match self {
            Self::Cpu => DType::F32,
            Self::Cuda(_) => DType::BF16,
        }
    }
}

/// Parses `f32|bf16|f16` (also `float32`, `bfloat16`, `float16`, `fp16`).
pub fn parse_dtype(s: &str) -> Result<DType> {
    match s.trim().to_ascii_lowercase().as_str() {
        "f32" | "float32" | "fp32" => Ok(DType::F32),
        "bf16" | "bfloat16" => Ok(DType::BF16),
        "f16" | "float16" | "fp16" | "half" => Ok(DType::F16),
        other => Err(Error::msg(format!(
            "dtype `{other}`: expected one of f32, bf16, f16"
        ))),
    }
}

/// Short lowercase name of a dtype as users write it.
pub fn dtype_name(dtype: DType) -> &'static str {
    dtype.as_str()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_devices() {
        assert_eq!("cpu".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cpu);
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
        assert_eq!("CUDA:3".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(3));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        assert!("tpu".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn parses_dtypes_and_defaults() {
        assert_eq!(parse_dtype("bf16").unwrap(), DType::BF16);
        assert_eq!(parse_dtype("float16").unwrap(), DType::F16);
        let err = parse_dtype("int8").unwrap_err().to_string();
        assert!(
            err.contains("int8") && err.contains("f32, bf16, f16"),
            "{err}"
        );
        assert_eq!(DeviceSpec::Cpu.default_dtype(), DType::F32);
        assert_eq!(DeviceSpec::Cuda(0).default_dtype(), DType::BF16);
    }

    #[test]
    fn cuda_without_feature_is_a_clear_error() {
        if candle_core::utils::cuda_is_available() {
            return;
        }
        let err = DeviceSpec::Cuda(0).open().unwrap_err().to_string();
        assert!(err.contains("--features cuda"), "{err}");
    }
}
