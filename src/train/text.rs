//! Instruction embeddings of the frozen T5, encoded lazily: an instruction is encoded the first
//! time a batch needs it, into the on-disk embedding cache (`data.text_cache`, default
//! `RUN_DIR/text-cache`), so a run never reads every episode for its instructions and T5 runs
//! once per instruction across runs and resumes. T5 is loaded only for a batch with unseen
//! instructions and dropped again (never kept next to the DiT); a bounded set of embeddings
//! stays in memory.

use crate::models::t5::{
    encode_instructions, model_fingerprint, EmbeddingCache, EncodeOptions, T5Tokenizer,
};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

/// Embeddings kept in memory (the rest are read back from the disk cache).
const MEMO_CAP: usize = 256;
/// Instructions per T5 forward pass.
const ENCODE_BATCH: usize = 16;

pub struct TextEmbeddings {
    tokenizer: T5Tokenizer,
    model_dir: PathBuf,
    model_id: String,
    cache: EmbeddingCache,
    dtype: DType,
    device: Device,
    max_length: usize,
    memo: HashMap<String, Tensor>,
    order: VecDeque<String>,
    /// Instructions T5 (or the disk cache) has been asked for so far.
    pub looked_up: usize,
}

impl TextEmbeddings {
    pub fn new(
        tokenizer: &Path,
        model_dir: &Path,
        cache_dir: &Path,
        dtype: DType,
        device: &Device,
        max_length: usize,
    ) -> Result<Self> {
        Ok(Self {
            tokenizer: T5Tokenizer::from_path(tokenizer)?,
            model_dir: model_dir.to_path_buf(),
            model_id: model_fingerprint(model_dir)?,
            cache: EmbeddingCache::open(cache_dir)?,
            dtype,
            device: device.clone(),
            max_length,
            memo: HashMap::new(),
            order: VecDeque::new(),
            looked_up: 0,
        })
    }

    /// `[B, max_length, d_model]` embeddings of `instructions` (in order).
    pub fn embed(&mut self, instructions: &[&str]) -> Result<Tensor> {
        let mut missing: Vec<&str> = Vec::new();
        for t in instructions {
            if !self.memo.contains_key(*t) && !missing.contains(t) {
                missing.push(*t);
            }
        }
        let mut fresh: Vec<(String, Tensor)> = Vec::new();
        if !missing.is_empty() {
            self.looked_up += missing.len();
            let enc = encode_instructions(
                &self.tokenizer,
                &missing,
                &EncodeOptions {
                    model_dir: &self.model_dir,
                    dtype: self.dtype,
                    device: &self.device,
                    max_length: self.max_length,
                    batch_size: ENCODE_BATCH,
                    cache: Some(&self.cache),
                    model_id: Some(self.model_id.clone()),
                },
            )?;
            for (i, t) in missing.iter().enumerate() {
                fresh.push((t.to_string(), enc.embeddings.get(i)?));
            }
        }
        let rows = instructions
            .iter()
            .map(|t| {
                fresh
                    .iter()
                    .find(|(k, _)| k == t)
                    .map(|(_, e)| e)
                    .or_else(|| self.memo.get(*t))
                    .cloned()
                    .ok_or_else(|| Error::msg(format!("no text embedding for `{t}`")))
            })
            .collect::<Result<Vec<_>>>()?;
        for (t, e) in fresh {
            self.remember(t, e);
        }
        Ok(Tensor::stack(&rows, 0)?)
    }

    fn remember(&mut self, text: String, e: Tensor) {
        if self.order.len() >= MEMO_CAP {
            if let Some(old) = self.order.pop_front() {
                self.memo.remove(&old);
            }
        }
        self.order.push_back(text.clone());
        self.memo.insert(text, e);
    }
}
