//! T5 v1.1 text encoder (transformers `T5EncoderModel`) and the T5 tokenizer.
//!
//! - [`T5Encoder`]: `input_ids [B, L]` -> `last_hidden_state [B, L, d_model]`, no mask.
//! - [`T5Tokenizer`]: `tokenizer.json` or `spiece.model`, `T5TokenizerFast` ids, pad/truncate to 226.
//! - [`EmbeddingCache`]: one safetensors file per (model id, instruction).
//! - [`encode_instructions`]: tokenize, look up the cache, load T5 only for the misses, encode,
//!   and drop it again before returning (T5-XXL is 4.8B parameters; never keep it next to the DiT).

pub mod cache;
pub mod config;
pub mod model;
pub mod spm;
pub mod tokenizer;

pub use cache::{model_fingerprint, CacheKey, EmbeddingCache};
pub use config::T5Config;
pub use model::T5Encoder;
pub use tokenizer::{T5Tokenizer, TokenBatch, DEFAULT_MAX_LENGTH};

use crate::Result;
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// How [`encode_instructions`] runs the encoder.
#[derive(Debug, Clone)]
pub struct EncodeOptions<'a> {
    /// `text_encoder/` directory (config.json + safetensors).
    pub model_dir: &'a Path,
    pub dtype: DType,
    pub device: &'a Device,
    pub max_length: usize,
    /// Instructions per forward pass (bounds activation memory).
    pub batch_size: usize,
    pub cache: Option<&'a EmbeddingCache>,
    /// Cache key model id; default [`model_fingerprint`] of `model_dir`.
    pub model_id: Option<String>,
}

/// Embeddings of a batch of instructions.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// `[B, max_length, d_model]` in the requested dtype.
    pub embeddings: Tensor,
    pub tokens: TokenBatch,
    /// Instructions served from the cache.
    pub cache_hits: usize,
}

/// Tokenizes and encodes `texts`; the encoder is loaded only when some text misses the cache,
/// and is dropped before this returns.
pub fn encode_instructions<S: AsRef<str>>(
    tokenizer: &T5Tokenizer,
    texts: &[S],
    opts: &EncodeOptions,
) -> Result<Encoded> {
    if texts.is_empty() {
        return Err(crate::Error::msg(
            "encode_instructions: no instructions given",
        ));
    }
    let tokens = tokenizer.encode_batch(texts, opts.max_length)?;
    let model_id = match (&opts.model_id, opts.cache) {
        (Some(id), _) => id.clone(),
        (None, Some(_)) => model_fingerprint(opts.model_dir)?,
        (None, None) => String::new(),
    };
    let key = |i: usize| CacheKey {
        model_id: &model_id,
        instruction: texts[i].as_ref(),
        max_length: opts.max_length,
        dtype: opts.dtype,
    };
    let mut rows: Vec<Option<Tensor>> = vec![None; texts.len()];
    if let Some(cache) = opts.cache {
        for (i, row) in rows.iter_mut().enumerate() {
            *row = cache.get(&key(i), opts.device)?;
        }
    }
    let cache_hits = rows.iter().filter(|r| r.is_some()).count();
    let misses: Vec<usize> = (0..texts.len()).filter(|&i| rows[i].is_none()).collect();
    if !misses.is_empty() {
        let encoder = T5Encoder::load(opts.model_dir, opts.dtype, opts.device)?;
        for chunk in misses.chunks(opts.batch_size.max(1)) {
            let sub = TokenBatch {
                ids: chunk.iter().map(|&i| tokens.ids[i].clone()).collect(),
                lengths: vec![],
                truncated: vec![],
                max_length: opts.max_length,
            };
            let out = encoder.forward(&sub.to_tensor(opts.device)?)?;
            for (j, &i) in chunk.iter().enumerate() {
                let row = out.get(j)?;
                if let Some(cache) = opts.cache {
                    cache.put(&key(i), &row)?;
                }
                rows[i] = Some(row);
            }
        }
        drop(encoder);
    }
    let rows: Vec<Tensor> = rows.into_iter().flatten().collect();
    Ok(Encoded {
        embeddings: Tensor::stack(&rows, 0)?,
        tokens,
        cache_hits,
    })
}
