//! The T5 tokenizer as transformers 5.23 `T5TokenizerFast` builds it, from a `tokenizer.json` or
//! straight from a SentencePiece `spiece.model` (converted here, no Python at run time).
//!
//! transformers' `T5Tokenizer.__init__` always rebuilds the same pipeline from the vocabulary
//! and the precompiled charsmap, whichever file it was given, so we do the same:
//! - model: `Unigram(pieces [+ <extra_id_99> .. <extra_id_0> for a .model], unk_id=2)`;
//! - normalizer: `Precompiled(charsmap)` when the model has one (NFKC-like SentencePiece rules);
//! - pre-tokenizer: `Sequence[WhitespaceSplit, Metaspace("▁", prepend_scheme=always, split)]`;
//! - post-processor: `$A </s>`; special tokens `<pad> </s> <unk> <extra_id_*>`.
//!
//! Padding and truncation follow CogVideoX `_get_t5_prompt_embeds`
//! (`padding="max_length", max_length=226, truncation=True`): the text is cut so that `</s>`
//! still ends the sequence, then padded with id 0.

use super::spm::{SpmModel, MODEL_TYPE_UNIGRAM};
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::unigram::Unigram;
use tokenizers::normalizers::{NormalizerWrapper, Precompiled};
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::whitespace::WhitespaceSplit;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::processors::PostProcessorWrapper;
use tokenizers::AddedToken;

/// CogVideoX / VideoVLA pad or truncate every instruction to this many tokens.
pub const DEFAULT_MAX_LENGTH: usize = 226;
/// `T5Tokenizer(extra_ids=100)`: sentinel tokens appended to a SentencePiece vocabulary.
pub const T5_EXTRA_IDS: usize = 100;
/// `T5Tokenizer.__init__` hard-codes `Unigram(..., unk_id=2)`.
pub const T5_UNK_ID: usize = 2;
pub const TOKENIZER_JSON: &str = "tokenizer.json";
pub const SPIECE_MODEL: &str = "spiece.model";
const PAD: &str = "<pad>";
const EOS: &str = "</s>";
const UNK: &str = "<unk>";
/// SentencePiece's whitespace marker (U+2581).
const METASPACE: char = '\u{2581}';

/// Token ids of a batch, each exactly `max_length` long.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenBatch {
    pub ids: Vec<Vec<u32>>,
    /// Tokens before padding (including `</s>`, after truncation).
    pub lengths: Vec<usize>,
    /// Tokens cut from each text by truncation (0 when it fit).
    pub truncated: Vec<usize>,
    pub max_length: usize,
}

impl TokenBatch {
    /// `input_ids` as the encoder takes them: int64 `[B, max_length]`.
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor> {
        let flat: Vec<i64> = self.ids.iter().flatten().map(|&i| i64::from(i)).collect();
        Ok(Tensor::from_vec(
            flat,
            (self.ids.len(), self.max_length),
            device,
        )?)
    }
}

/// Where the tokenizer came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenizerSource {
    TokenizerJson(PathBuf),
    SentencePiece(PathBuf),
}

/// A T5 tokenizer with `T5TokenizerFast` semantics.
#[derive(Clone)]
pub struct T5Tokenizer {
    inner: tokenizers::Tokenizer,
    pad_id: u32,
    eos_id: u32,
    source: TokenizerSource,
}

impl std::fmt::Debug for T5Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("T5Tokenizer")
            .field("source", &self.source)
            .field("vocab_size", &self.vocab_size())
            .finish()
    }
}

fn tok_err(what: impl std::fmt::Display, e: tokenizers::Error) -> Error {
    Error::msg(format!("{what}: {e}"))
}

/// The pipeline of transformers `T5Tokenizer.__init__` around a vocabulary.
fn build(
    vocab: Vec<(String, f64)>,
    charsmap: Option<Precompiled>,
) -> Result<tokenizers::Tokenizer> {
    let n = vocab.len();
    let eos_id = vocab
        .iter()
        .position(|(p, _)| p == EOS)
        .ok_or_else(|| Error::msg(format!("T5 vocabulary has no `{EOS}` piece")))?;
    if vocab.iter().position(|(p, _)| p == PAD) != Some(0) {
        return Err(Error::msg(format!(
            "T5 vocabulary must have `{PAD}` at id 0 (CogVideoX pads with id 0)"
        )));
    }
    if n <= T5_UNK_ID || vocab[T5_UNK_ID].0 != UNK {
        tracing::warn!(
            "tokenizer: piece {T5_UNK_ID} is not `{UNK}`; using it as unk anyway, as transformers does"
        );
    }
    let model = Unigram::from(vocab, Some(T5_UNK_ID), false)
        .map_err(|e| tok_err(format!("Unigram model from {n} pieces"), e))?;
    let mut tok = tokenizers::Tokenizer::new(model);
    if let Some(p) = charsmap {
        tok.with_normalizer(Some(NormalizerWrapper::Precompiled(p)))
            .map_err(|e| tok_err("normalizer", e))?;
    }
    tok.with_pre_tokenizer(Some(PreTokenizerWrapper::Sequence(Sequence::new(vec![
        PreTokenizerWrapper::WhitespaceSplit(WhitespaceSplit),
        PreTokenizerWrapper::Metaspace(Metaspace::new(METASPACE, PrependScheme::Always, true)),
    ]))));
    tok.with_decoder(Some(DecoderWrapper::Metaspace(Metaspace::new(
        METASPACE,
        PrependScheme::Always,
        true,
    ))));
    let template = TemplateProcessing::builder()
        .try_single(format!("$A {EOS}"))
        .and_then(|b| b.try_pair(format!("$A {EOS} $B {EOS}")))
        .map_err(|e| Error::msg(format!("post-processor template: {e}")))?
        .special_tokens(vec![(EOS, eos_id as u32)])
        .build()
        .map_err(|e| Error::msg(format!("post-processor: {e}")))?;
    tok.with_post_processor(Some(PostProcessorWrapper::Template(template)));
    let specials: Vec<AddedToken> = [PAD, EOS, UNK]
        .iter()
        .map(|s| s.to_string())
        .chain((0..T5_EXTRA_IDS).map(|i| format!("<extra_id_{i}>")))
        .map(|s| AddedToken::from(s, true))
        .collect();
    tok.add_special_tokens(specials)
        .map_err(|e| tok_err("special tokens", e))?;
    Ok(tok)
}

impl T5Tokenizer {
    /// A `spiece.model`, a `tokenizer.json`, or a directory holding either (`tokenizer.json`
    /// preferred, as `from_pretrained` does).
    pub fn from_path(path: &Path) -> Result<Self> {
        let file = Self::resolve(path)?;
        if file.extension().is_some_and(|e| e == "json") {
            Self::from_tokenizer_json(&file)
        } else {
            Self::from_spm_file(&file)
        }
    }

    /// The file [`from_path`](Self::from_path) would read.
    pub fn resolve(path: &Path) -> Result<PathBuf> {
        if path.is_file() {
            return Ok(path.to_path_buf());
        }
        if path.is_dir() {
            for n in [TOKENIZER_JSON, SPIECE_MODEL] {
                if path.join(n).is_file() {
                    return Ok(path.join(n));
                }
            }
            return Err(Error::checkpoint(
                path,
                format!(
                    "no tokenizer: expected {TOKENIZER_JSON} or {SPIECE_MODEL} in this directory"
                ),
            ));
        }
        Err(Error::checkpoint(
            path,
            "no such tokenizer file or directory",
        ))
    }

    /// Tokenizer locations tried next to a `text_encoder/` directory: the directory itself, a
    /// sibling `tokenizer/` (diffusers pipeline layout) and a `tokenizer/` inside it.
    pub fn find_near(model_dir: &Path) -> Option<PathBuf> {
        let mut cands = vec![model_dir.to_path_buf(), model_dir.join("tokenizer")];
        if let Some(parent) = model_dir.parent() {
            cands.insert(1, parent.join("tokenizer"));
        }
        cands.into_iter().find_map(|d| {
            [TOKENIZER_JSON, SPIECE_MODEL]
                .iter()
                .map(|n| d.join(n))
                .find(|p| p.is_file())
        })
    }

    /// Converts a SentencePiece unigram model (what CogVideoX's `tokenizer/` ships).
    pub fn from_spm_file(path: &Path) -> Result<Self> {
        let spm = SpmModel::from_file(path)?;
        Self::from_spm(&spm, path).map_err(|e| match e {
            Error::Msg(m) => Error::checkpoint(path, m),
            e => e,
        })
    }

    /// transformers `SentencePieceExtractor` + `T5Converter.convert_from_spm` + `T5Tokenizer`.
    pub fn from_spm(spm: &SpmModel, origin: &Path) -> Result<Self> {
        if spm.model_type != MODEL_TYPE_UNIGRAM {
            return Err(Error::msg(format!(
                "SentencePiece model_type {} is not unigram (1); T5 uses a unigram model",
                spm.model_type
            )));
        }
        let mut vocab: Vec<(String, f64)> = spm
            .pieces
            .iter()
            .map(|p| (p.piece.clone(), f64::from(p.score)))
            .collect();
        vocab.extend(
            (0..T5_EXTRA_IDS)
                .rev()
                .map(|i| (format!("<extra_id_{i}>"), 0.0)),
        );
        let charsmap = if spm.precompiled_charsmap.is_empty() {
            None
        } else {
            Some(Precompiled::from(&spm.precompiled_charsmap).map_err(|e| {
                Error::msg(format!(
                    "precompiled_charsmap of `{}`: {e}",
                    spm.normalizer_name
                ))
            })?)
        };
        Self::finish(
            build(vocab, charsmap)?,
            TokenizerSource::SentencePiece(origin.into()),
        )
    }

    /// Reads a `tokenizer.json` the way transformers 5 `T5TokenizerFast.from_pretrained` does:
    /// its Unigram vocabulary and Precompiled charsmap, inside the standard T5 pipeline.
    pub fn from_tokenizer_json(path: &Path) -> Result<Self> {
        let bad = |why: String| Error::checkpoint(path, format!("not a T5 tokenizer.json: {why}"));
        let v: serde_json::Value = crate::error::read_json(path)?;
        let model = v.get("model").ok_or_else(|| bad("no `model`".into()))?;
        let ty = model.get("type").and_then(|t| t.as_str()).unwrap_or("?");
        if ty != "Unigram" {
            return Err(bad(format!("model type `{ty}`, expected `Unigram`")));
        }
        let vocab = model
            .get("vocab")
            .and_then(|v| v.as_array())
            .ok_or_else(|| bad("model has no `vocab` list".into()))?
            .iter()
            .enumerate()
            .map(|(i, e)| {
                match (
                    e.get(0).and_then(|p| p.as_str()),
                    e.get(1).and_then(|s| s.as_f64()),
                ) {
                    (Some(p), Some(s)) => Ok((p.to_string(), s)),
                    _ => Err(bad(format!("vocab entry {i} is not [piece, score]: {e}"))),
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let charsmap = match find_precompiled(v.get("normalizer")) {
            Some(n) => match serde_json::from_value::<NormalizerWrapper>(n.clone()) {
                Ok(NormalizerWrapper::Precompiled(p)) => Some(p),
                Ok(_) => None,
                Err(e) => return Err(bad(format!("Precompiled normalizer: {e}"))),
            },
            None => None,
        };
        let tok = build(vocab, charsmap).map_err(|e| match e {
            Error::Msg(m) => bad(m),
            e => e,
        })?;
        Self::finish(tok, TokenizerSource::TokenizerJson(path.into()))
    }

    /// Loads a `tokenizer.json` exactly as serialized (its own normalizer, pre-tokenizer and
    /// post-processor), with padding and truncation switched off.
    pub fn from_tokenizer_json_verbatim(path: &Path) -> Result<Self> {
        let mut tok = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| Error::checkpoint(path, format!("tokenizer.json: {e}")))?;
        tok.with_padding(None);
        tok.with_truncation(None)
            .map_err(|e| tok_err("truncation", e))?;
        Self::finish(tok, TokenizerSource::TokenizerJson(path.into()))
    }

    fn finish(inner: tokenizers::Tokenizer, source: TokenizerSource) -> Result<Self> {
        let id = |s: &str| {
            inner
                .token_to_id(s)
                .ok_or_else(|| Error::msg(format!("tokenizer has no `{s}` token")))
        };
        let t = Self {
            pad_id: id(PAD)?,
            eos_id: id(EOS)?,
            inner,
            source,
        };
        // The encoder contract: every sequence ends with </s>.
        if t.tokenize("")? != vec![t.eos_id] {
            return Err(Error::msg(
                "tokenizer does not append `</s>` (its post-processor differs from T5's `$A </s>`)",
            ));
        }
        Ok(t)
    }

    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    pub fn eos_id(&self) -> u32 {
        self.eos_id
    }

    pub fn source(&self) -> &TokenizerSource {
        &self.source
    }

    /// Vocabulary size including the added special tokens (`len(tokenizer)`).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The underlying `tokenizers` pipeline (e.g. to `save` it as a `tokenizer.json`).
    pub fn inner(&self) -> &tokenizers::Tokenizer {
        &self.inner
    }

    /// Writes the pipeline as a `tokenizer.json`.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.inner
            .save(path, false)
            .map_err(|e| Error::checkpoint(path, format!("writing tokenizer.json: {e}")))
    }

    /// Ids of one text with `</s>`, neither padded nor truncated.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| tok_err(format!("tokenizing {:?}", preview(text)), e))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Pads / truncates every text to `max_length` tokens (`</s>` kept last when cutting) and
    /// warns with the number of tokens cut.
    pub fn encode_batch<S: AsRef<str>>(
        &self,
        texts: &[S],
        max_length: usize,
    ) -> Result<TokenBatch> {
        if max_length == 0 {
            return Err(Error::field(
                "max_length",
                0,
                "must be >= 1 (room for </s>)",
            ));
        }
        let mut batch = TokenBatch {
            ids: Vec::with_capacity(texts.len()),
            lengths: Vec::with_capacity(texts.len()),
            truncated: Vec::with_capacity(texts.len()),
            max_length,
        };
        for (i, text) in texts.iter().enumerate() {
            let text = text.as_ref();
            if text.trim().is_empty() {
                tracing::debug!("instruction {i} is empty: it encodes as `</s>` + padding");
            }
            let mut ids = self.tokenize(text)?;
            let mut cut = 0;
            if ids.len() > max_length {
                cut = ids.len() - max_length;
                ids.truncate(max_length - 1);
                ids.push(self.eos_id);
                tracing::warn!(
                    "instruction {i} ({:?}) has {} tokens, more than max_length {max_length}: {cut} tokens were cut",
                    preview(text),
                    max_length + cut
                );
            }
            batch.lengths.push(ids.len());
            ids.resize(max_length, self.pad_id);
            batch.ids.push(ids);
            batch.truncated.push(cut);
        }
        Ok(batch)
    }
}

/// The first words of a text, for messages.
fn preview(text: &str) -> String {
    const N: usize = 40;
    match text.char_indices().nth(N) {
        Some((i, _)) => format!("{}...", &text[..i]),
        None => text.to_string(),
    }
}

/// Decodes instruction bytes, naming the text and byte offset when they are not UTF-8.
pub fn decode_utf8(bytes: &[u8], what: &str) -> Result<String> {
    String::from_utf8(bytes.to_vec()).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        Error::msg(format!(
            "{what} is not valid UTF-8 (invalid byte 0x{:02x} at offset {at}, after {:?}); \
             instructions must be UTF-8 text",
            bytes[at],
            String::from_utf8_lossy(&bytes[..at])
        ))
    })
}

/// The Precompiled normalizer object in a tokenizer.json `normalizer` (alone or in a Sequence).
fn find_precompiled(n: Option<&serde_json::Value>) -> Option<&serde_json::Value> {
    let n = n?;
    match n.get("type").and_then(|t| t.as_str()) {
        Some("Precompiled") => Some(n),
        Some("Sequence") => n
            .get("normalizers")?
            .as_array()?
            .iter()
            .find_map(|x| find_precompiled(Some(x))),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> T5Tokenizer {
        let vocab: Vec<(String, f64)> = [
            ("<pad>", 0.0),
            ("</s>", 0.0),
            ("<unk>", 0.0),
            ("▁", -2.0),
            ("▁a", -1.0),
            ("b", -1.5),
            ("▁ab", -0.5),
        ]
        .iter()
        .map(|(p, s)| (p.to_string(), *s))
        .collect();
        let mut v = vocab;
        v.extend(
            (0..T5_EXTRA_IDS)
                .rev()
                .map(|i| (format!("<extra_id_{i}>"), 0.0)),
        );
        T5Tokenizer::finish(
            build(v, None).unwrap(),
            TokenizerSource::SentencePiece("toy".into()),
        )
        .unwrap()
    }

    #[test]
    fn pads_truncates_and_keeps_eos() {
        let t = toy();
        let b = t.encode_batch(&["ab", "", "a a a a a"], 4).unwrap();
        assert_eq!(b.ids[0], vec![6, 1, 0, 0]);
        assert_eq!(b.ids[1], vec![1, 0, 0, 0]);
        assert_eq!(b.ids[2], vec![4, 4, 4, 1]);
        assert_eq!(b.truncated, vec![0, 0, 2]);
        assert_eq!(b.lengths, vec![2, 1, 4]);
        assert_eq!(
            t.encode_batch(&["  ab   "], 4).unwrap().ids[0],
            vec![6, 1, 0, 0]
        );
        assert!(t.encode_batch(&["a"], 0).is_err());
        let x = b.to_tensor(&Device::Cpu).unwrap();
        assert_eq!(x.dims(), &[3, 4]);
        assert_eq!(x.dtype(), candle_core::DType::I64);
    }

    #[test]
    fn specials_and_utf8() {
        let t = toy();
        assert_eq!(
            t.tokenize("<extra_id_0>").unwrap(),
            vec![t.vocab_size() as u32 - 1, 1]
        );
        let e = decode_utf8(b"ab\xffc", "instruction 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("offset 2") && e.contains("0xff"), "{e}");
        assert_eq!(decode_utf8("é".as_bytes(), "x").unwrap(), "é");
    }

    #[test]
    fn rejects_non_t5_vocab() {
        let v = vec![("a".to_string(), 0.0), ("</s>".to_string(), 0.0)];
        assert!(build(v, None).is_err());
    }
}
