//! `videovla tokenize`: T5 token ids exactly as the text encoder is fed (padded/truncated).

use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use videovla::models::t5::tokenizer::decode_utf8;
use videovla::models::t5::{T5Tokenizer, DEFAULT_MAX_LENGTH};

#[derive(Args, Debug)]
pub struct TokenizeArgs {
    /// A `spiece.model`, a `tokenizer.json`, or a directory holding either.
    #[arg(long)]
    pub tokenizer: PathBuf,
    /// Pad / truncate every text to this many tokens (`</s>` stays last).
    #[arg(long, default_value_t = DEFAULT_MAX_LENGTH)]
    pub max_length: usize,
    /// Print `{"input_ids": [[...], ...]}` (one list per text) instead of one line per text.
    #[arg(long)]
    pub json: bool,
    /// Read more instructions from a UTF-8 file, one per line.
    #[arg(long)]
    pub file: Option<PathBuf>,
    /// Also write the tokenizer (e.g. one converted from spiece.model) as a tokenizer.json.
    #[arg(long, value_name = "PATH")]
    pub save_tokenizer_json: Option<PathBuf>,
    /// The instructions (UTF-8).
    pub texts: Vec<OsString>,
}

/// Instructions from the command line and `--file`, validated as UTF-8 with a precise error.
pub fn collect_texts(args: &[OsString], file: Option<&Path>) -> Result<Vec<String>> {
    let mut out = Vec::with_capacity(args.len());
    for (i, a) in args.iter().enumerate() {
        out.push(decode_utf8(
            &os_bytes(a),
            &format!("instruction #{}", i + 1),
        )?);
    }
    if let Some(f) = file {
        let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
        let mut lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
        if lines.last().is_some_and(|l| l.is_empty()) {
            lines.pop();
        }
        for (n, line) in lines.iter().enumerate() {
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            out.push(decode_utf8(
                line,
                &format!("line {} of {}", n + 1, f.display()),
            )?);
        }
    }
    if out.is_empty() {
        bail!("no instructions: pass them as arguments or with --file");
    }
    for (i, t) in out.iter().enumerate() {
        if t.trim().is_empty() {
            // Encoded like transformers does; VideoVLA's unconditional branch uses zeros instead.
            tracing::info!(
                "instruction #{} is empty: it becomes `</s>` + padding",
                i + 1
            );
        }
    }
    Ok(out)
}

#[cfg(unix)]
fn os_bytes(s: &std::ffi::OsStr) -> Vec<u8> {
    use std::os::unix::ffi::OsStrExt;
    s.as_bytes().to_vec()
}

#[cfg(not(unix))]
fn os_bytes(s: &std::ffi::OsStr) -> Vec<u8> {
    // Non-Unix OS strings are not bytes; an unpaired surrogate becomes U+FFFD and is reported.
    match s.to_str() {
        Some(t) => t.as_bytes().to_vec(),
        None => vec![0xff],
    }
}

pub fn run(_g: &GlobalOpts, a: TokenizeArgs) -> Result<()> {
    let texts = collect_texts(&a.texts, a.file.as_deref())?;
    let tok = T5Tokenizer::from_path(&a.tokenizer)
        .with_context(|| format!("loading tokenizer {}", a.tokenizer.display()))?;
    if let Some(p) = &a.save_tokenizer_json {
        tok.save(p)?;
        tracing::info!("wrote {}", p.display());
    }
    let batch = tok.encode_batch(&texts, a.max_length)?;
    if a.json {
        println!("{}", serde_json::json!({ "input_ids": batch.ids }));
    } else {
        for ids in &batch.ids {
            let line: Vec<String> = ids.iter().map(u32::to_string).collect();
            println!("{}", line.join(" "));
        }
    }
    Ok(())
}
