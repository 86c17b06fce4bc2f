//! `videovla encode-text`: instructions -> T5 embeddings `[B, max_length, d_model]`, as the
//! diffusion transformer consumes them, optionally through the on-disk embedding cache.

use super::tokenize::collect_texts;
use super::GlobalOpts;
use anyhow::{anyhow, Context, Result};
use clap::Args;
use std::collections::HashMap;
use std::ffi::OsString;
use std::path::PathBuf;
use videovla::models::t5::{
    encode_instructions, EmbeddingCache, EncodeOptions, T5Tokenizer, DEFAULT_MAX_LENGTH,
};

#[derive(Args, Debug)]
pub struct EncodeTextArgs {
    /// T5 encoder directory (`text_encoder/`: config.json + safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// `spiece.model`, `tokenizer.json` or a directory with either (default: next to --model:
    /// the directory itself, `../tokenizer/`, `./tokenizer/`).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Pad / truncate to this many tokens.
    #[arg(long, default_value_t = DEFAULT_MAX_LENGTH)]
    pub max_length: usize,
    /// Output safetensors: `last_hidden_state [B, L, D]` and `input_ids` int64 `[B, L]`.
    #[arg(long)]
    pub output: PathBuf,
    /// Read more instructions from a UTF-8 file, one per line.
    #[arg(long)]
    pub file: Option<PathBuf>,
    /// Embedding cache directory (one file per instruction; created if missing).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Model id for cache keys (default: a fingerprint of config.json and the weight files).
    #[arg(long)]
    pub model_id: Option<String>,
    /// Instructions per encoder forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// The instructions (UTF-8).
    pub texts: Vec<OsString>,
}

pub fn run(g: &GlobalOpts, a: EncodeTextArgs) -> Result<()> {
    let texts = collect_texts(&a.texts, a.file.as_deref())?;
    let rt = g.runtime()?;
    let tok_path = match &a.tokenizer {
        Some(p) => p.clone(),
        None => T5Tokenizer::find_near(&a.model).ok_or_else(|| {
            anyhow!(
                "no tokenizer found next to {} (tried it, ../tokenizer/ and ./tokenizer/ for \
                 tokenizer.json or spiece.model); pass --tokenizer",
                a.model.display()
            )
        })?,
    };
    let tok = T5Tokenizer::from_path(&tok_path)
        .with_context(|| format!("loading tokenizer {}", tok_path.display()))?;
    tracing::debug!("tokenizer: {}", tok_path.display());
    let cache = a.cache.as_deref().map(EmbeddingCache::open).transpose()?;
    let opts = EncodeOptions {
        model_dir: &a.model,
        dtype: rt.dtype,
        device: &rt.device,
        max_length: a.max_length,
        batch_size: a.batch_size,
        cache: cache.as_ref(),
        model_id: a.model_id.clone(),
    };
    let t0 = std::time::Instant::now();
    let enc = encode_instructions(&tok, &texts, &opts)
        .with_context(|| format!("encoding with {}", a.model.display()))?;
    tracing::info!(
        "encoded {} instruction(s) -> {:?} {:?} in {:.2?} ({} from cache)",
        texts.len(),
        enc.embeddings.dims(),
        enc.embeddings.dtype(),
        t0.elapsed(),
        enc.cache_hits
    );
    let ids = enc.tokens.to_tensor(&candle_core::Device::Cpu)?;
    let emb = enc.embeddings.to_device(&candle_core::Device::Cpu)?;
    let meta = HashMap::from([
        ("instructions".to_string(), serde_json::to_string(&texts)?),
        (
            "truncated_tokens".to_string(),
            serde_json::to_string(&enc.tokens.truncated)?,
        ),
        ("cache_hits".to_string(), enc.cache_hits.to_string()),
    ]);
    videovla::util::fs::write_atomic_with(&a.output, |tmp| {
        safetensors::serialize_to_file(
            [("last_hidden_state", &emb), ("input_ids", &ids)],
            Some(meta),
            tmp,
        )
        .map_err(|e| videovla::Error::msg(format!("safetensors: {e}")))
    })
    .with_context(|| format!("writing {}", a.output.display()))?;
    Ok(())
}
