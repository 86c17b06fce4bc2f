//! `videovla export`: a training checkpoint as a self-contained bundle (weights, norm stats and
//! copies of its VAE, T5 and tokenizer under relative paths), for sharing or committing.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A training checkpoint: a `step-N` directory or a run directory (its `latest` step).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output bundle directory (written to a temporary directory beside it, then renamed).
    #[arg(long, short = 'o')]
    pub output: PathBuf,
    /// Replace an existing output directory.
    #[arg(long)]
    pub force: bool,
}

pub fn run(_g: &GlobalOpts, a: ExportArgs) -> Result<()> {
    let s = videovla::train::export::export_bundle(&a.checkpoint, &a.output, a.force)
        .with_context(|| format!("export {}", a.checkpoint.display()))?;
    for (field, rel) in &s.copied {
        tracing::info!("{field}: copied in as {rel}");
    }
    for (field, source) in &s.kept {
        tracing::warn!("{field}: `{source}` is not a local path; the bundle still refers to it");
    }
    tracing::info!(
        "exported {} to {} ({})",
        s.source.display(),
        s.output.display(),
        videovla::util::text::human_bytes(s.bytes)
    );
    println!("{}", s.output.display());
    Ok(())
}
