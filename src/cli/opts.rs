//! Option groups shared by several subcommands, flattened into their arguments.

use anyhow::Result;
use clap::Args;
use videovla::device::{parse_dtype, DeviceSpec};

/// Options every subcommand accepts.
#[derive(Args, Debug, Clone)]
pub struct GlobalOpts {
    /// Compute device: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, global = true, default_value = "cpu", env = "VIDEOVLA_DEVICE")]
    pub device: String,
    /// Weight/compute dtype: f32, bf16 or f16 (default: f32 on CPU, bf16 on CUDA).
    #[arg(long, global = true)]
    pub dtype: Option<String>,
    /// More log output (-v debug, -vv trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Only errors; no progress bars.
    #[arg(short, long, global = true)]
    pub quiet: bool,
}

/// A resolved device and dtype.
pub struct Runtime {
    pub spec: DeviceSpec,
    pub device: candle_core::Device,
    pub dtype: candle_core::DType,
}

impl GlobalOpts {
    /// Opens the requested device and picks the dtype.
    pub fn runtime(&self) -> Result<Runtime> {
        let spec: DeviceSpec = self.device.parse()?;
        let dtype = match &self.dtype {
            Some(d) => parse_dtype(d)?,
            None => spec.default_dtype(),
        };
        let device = spec.open()?;
        Ok(Runtime {
            spec,
            device,
            dtype,
        })
    }
}

/// `--set KEY=VALUE` overrides of config (or recipe) fields, applied in order.
#[derive(Args, Debug, Clone, Default)]
pub struct SetOpts {
    /// Override a config field (for `train`: a recipe field), e.g. `--set model.num_layers=4`
    /// or `--set max_steps=200` (repeatable; value parsed as JSON).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// `--config NAME|PATH` plus `--set key=value` overrides.
#[derive(Args, Debug, Clone)]
pub struct ConfigOpts {
    /// A preset name (tiny, videovla-5b), a JSON file, or a checkpoint directory with config.json.
    #[arg(long, short = 'c', default_value = "videovla-5b")]
    pub config: String,
    #[command(flatten)]
    pub overrides: SetOpts,
}

impl ConfigOpts {
    pub fn load(&self) -> Result<videovla::config::Config> {
        Ok(videovla::config::Config::load(
            &self.config,
            &self.overrides.set,
        )?)
    }
}

/// Shared `--model DIR --input IN.safetensors --output OUT.safetensors`.
#[derive(Args, Debug, Clone)]
pub struct ComponentIo {
    /// Component directory (config.json + weights) or a checkpoint file.
    #[arg(long)]
    pub model: std::path::PathBuf,
    /// Input tensors (safetensors).
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// Where to write the output tensors (safetensors).
    #[arg(long)]
    pub output: std::path::PathBuf,
}
