//! `videovla convert`: turn a released SAT checkpoint (or a diffusers CogVideoX transformer, with
//! fresh action parameters) into a videovla checkpoint directory.

use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::bundle::{CONFIG_FILE, NORM_STATS_FILE};
use videovla::config::Config;
use videovla::models::transformer::load::{read_state_dict, validate_and_fill};
use videovla::models::transformer::LoadOptions;

/// Weights file name inside a videovla checkpoint directory.
const WEIGHTS_FILE: &str = "model.safetensors";

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// Source: a released SAT checkpoint (.pt or SAT directory), a diffusers transformer
    /// directory, or a safetensors file in our layout.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory (created; must not already hold a checkpoint unless --force).
    #[arg(long, short = 'o')]
    pub output: PathBuf,
    /// Config preset or file describing the model (default: videovla-5b).
    #[arg(long, default_value = "videovla-5b")]
    pub config: String,
    #[command(flatten)]
    pub overrides: super::SetOpts,
    /// Text encoder source recorded in the new config.json (path relative to the output or hub id).
    #[arg(long)]
    pub text_encoder: Option<String>,
    /// Tokenizer source recorded in config.json.
    #[arg(long)]
    pub tokenizer: Option<String>,
    /// VAE source recorded in config.json.
    #[arg(long)]
    pub vae: Option<String>,
    /// norm_stats.json to copy into the checkpoint.
    #[arg(long)]
    pub norm_stats: Option<PathBuf>,
    /// Initialise missing action parameters (e.g. from a CogVideoX-5b-I2V backbone) instead of failing.
    #[arg(long)]
    pub init_actions: bool,
    /// Overwrite an existing checkpoint in --output.
    #[arg(long)]
    pub force: bool,
}

pub fn run(_g: &GlobalOpts, a: ConvertArgs) -> Result<()> {
    let mut cfg = Config::load(&a.config, &a.overrides.set)?;
    if let Some(s) = &a.text_encoder {
        cfg.text.source = Some(s.clone());
    }
    if let Some(s) = &a.tokenizer {
        cfg.text.tokenizer = Some(s.clone());
    }
    if let Some(s) = &a.vae {
        cfg.vae.source = Some(s.clone());
    }
    if a.output.join(WEIGHTS_FILE).exists() && !a.force {
        bail!(
            "{} already holds a checkpoint; pass --force to overwrite",
            a.output.display()
        );
    }
    let dev = candle_core::Device::Cpu;
    let opts = LoadOptions {
        config: Some(cfg.model.clone()),
        allow_missing: if a.init_actions {
            vec!["action".into()]
        } else {
            vec![]
        },
        ..Default::default()
    };
    let mut sd = read_state_dict(&a.checkpoint, &opts, &dev)
        .with_context(|| format!("reading {}", a.checkpoint.display()))?;
    validate_and_fill(&mut sd, &opts.allow_missing, &dev)?;
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("creating {}", a.output.display()))?;

    let weights = a.output.join(WEIGHTS_FILE);
    videovla::util::fs::write_safetensors(&weights, &sd.tensors)
        .with_context(|| format!("writing {}", weights.display()))?;
    videovla::util::fs::write_atomic(
        &a.output.join(CONFIG_FILE),
        format!("{}\n", cfg.to_json_pretty()).as_bytes(),
    )?;
    if let Some(ns) = &a.norm_stats {
        // Read and written, not `fs::copy`d: the copy gets this crate's file mode, not the source's.
        let bytes = std::fs::read(ns).with_context(|| format!("reading {}", ns.display()))?;
        videovla::util::fs::write_atomic(&a.output.join(NORM_STATS_FILE), &bytes)?;
    }
    let params: usize = sd.tensors.values().map(|t| t.elem_count()).sum();
    println!(
        "wrote {} ({} tensors, {} parameters) and {}",
        weights.display(),
        sd.tensors.len(),
        params,
        CONFIG_FILE
    );
    if !sd.skipped.is_empty() {
        println!(
            "skipped {} source tensors outside the DiT (e.g. `{}`)",
            sd.skipped.len(),
            sd.skipped[0]
        );
    }
    Ok(())
}
