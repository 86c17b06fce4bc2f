//! `videovla merge-lora`: fold a LoRA fine-tune's adapters into the base weights
//! (W' = W + (alpha/r)·B·A) and write a plain checkpoint that `predict`/`serve` load like any other.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct MergeLoraArgs {
    /// Checkpoint with LoRA adapters: a `step-N` directory (config.json with `model.lora` +
    /// model.safetensors) or a run directory (its `latest` step is used).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output checkpoint directory (written to a temporary directory beside it, then renamed).
    #[arg(long, short = 'o')]
    pub output: PathBuf,
    /// Replace an existing output directory.
    #[arg(long)]
    pub force: bool,
    /// Adapter file to merge into a plain `--checkpoint` instead: diffusers
    /// `pytorch_lora_weights.safetensors` or PEFT `adapter_model.safetensors` (rank and targets
    /// are read from its keys).
    #[arg(long)]
    pub lora: Option<PathBuf>,
    /// lora_alpha of the `--lora` file (default: its rank, i.e. scale 1, as diffusers assumes for
    /// files without alphas).
    #[arg(long, requires = "lora")]
    pub lora_alpha: Option<f64>,
}

pub fn run(_g: &GlobalOpts, a: MergeLoraArgs) -> Result<()> {
    let ext = a
        .lora
        .clone()
        .map(|file| videovla::train::merge::ExternalLora {
            file,
            alpha: a.lora_alpha,
        });
    let s = videovla::train::merge::merge_lora_checkpoint(
        &a.checkpoint,
        &a.output,
        a.force,
        ext.as_ref(),
    )
    .with_context(|| format!("merge-lora {}", a.checkpoint.display()))?;
    tracing::info!(
        "merged {} LoRA modules (rank {}, alpha {}, scale {}) from {} into {} ({} tensors)",
        s.modules,
        s.rank,
        s.alpha,
        s.alpha / s.rank as f64,
        s.source.display(),
        s.output.display(),
        s.tensors
    );
    println!("{}", s.output.display());
    Ok(())
}
