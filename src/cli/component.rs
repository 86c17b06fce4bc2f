//! `videovla component <name>`: run one network on tensors read from a safetensors file and
//! write its outputs to another. Tensor names are a contract with external tools and tests.

use super::GlobalOpts;
use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Args, Debug)]
pub struct ComponentArgs {
    #[command(subcommand)]
    pub cmd: ComponentCmd,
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

#[derive(Subcommand, Debug)]
pub enum ComponentCmd {}

pub fn run(_g: &GlobalOpts, a: ComponentArgs) -> Result<()> {
    match a.cmd {}
}
