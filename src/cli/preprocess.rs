//! `videovla preprocess --config FILE`: encodes training windows once with the frozen VAE and T5
//! into a latent cache (safetensors shards + index.json; see `videovla::data::latent_cache`).
//! Resumable: a rerun with the same config skips completed shards. `--verify` checks a cache.

use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::data::latent_cache::verify;
use videovla::data::preprocess::{run as run_preprocess, PreprocessConfig, RunOptions};

#[derive(Args, Debug)]
pub struct PreprocessArgs {
    /// Preprocess config (JSON): datasets, bundle, output, window, start_stride, shard_size,
    /// norm_stats (see the README data section).
    #[arg(long, short = 'c')]
    pub config: Option<PathBuf>,
    /// Cache directory (overrides the config's `output`; with --verify alone, the cache to check).
    #[arg(long, short = 'o')]
    pub output: Option<PathBuf>,
    /// Check an existing cache instead of encoding: every shard's size and sha256 against the
    /// index, tensor names/shapes, sample and instruction counts.
    #[arg(long)]
    pub verify: bool,
    /// Start over when the output directory holds a cache of another config or data.
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run(g: &GlobalOpts, a: PreprocessArgs) -> Result<()> {
    let cfg = match &a.config {
        Some(p) => {
            let mut c = PreprocessConfig::load(p)
                .with_context(|| format!("reading preprocess config {}", p.display()))?;
            if let Some(o) = &a.output {
                c.output = o.clone();
            }
            Some(c)
        }
        None => None,
    };
    if a.verify {
        let dir = match (&a.output, &cfg) {
            (Some(o), _) => o.clone(),
            (None, Some(c)) => c.output.clone(),
            (None, None) => bail!("--verify needs --output DIR or --config FILE"),
        };
        let r = verify(&dir).with_context(|| format!("verifying {}", dir.display()))?;
        println!(
            "{}: OK: {} samples in {} shards, {} text shards, {} bytes",
            dir.display(),
            r.samples,
            r.shards,
            r.text_shards,
            r.bytes
        );
        return Ok(());
    }
    let Some(cfg) = cfg else {
        bail!("preprocess needs --config FILE (or --verify --output DIR)");
    };
    let rt = g.runtime()?;
    let opts = RunOptions {
        device: rt.device.clone(),
        dtype: rt.dtype,
        progress: !g.quiet,
        overwrite: a.overwrite,
    };
    let r = run_preprocess(&cfg, &opts)
        .with_context(|| format!("preprocessing into {}", cfg.output.display()))?;
    println!(
        "{}: {} samples, {} instructions; shards written {} (skipped {}), text shards written {} \
         (skipped {})",
        cfg.output.display(),
        r.samples,
        r.instructions,
        r.shards_written,
        r.shards_skipped,
        r.text_shards_written,
        r.text_shards_skipped
    );
    Ok(())
}
