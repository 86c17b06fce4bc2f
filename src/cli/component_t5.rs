//! `videovla component t5`: `input_ids` int64 `[B, L]` -> `last_hidden_state [B, L, d_model]`.

use super::{ComponentIo, GlobalOpts};
use anyhow::{anyhow, Context, Result};
use clap::Args;
use std::collections::HashMap;
use videovla::models::t5::T5Encoder;

#[derive(Args, Debug)]
pub struct T5Args {
    #[command(flatten)]
    pub io: ComponentIo,
}

pub fn run(g: &GlobalOpts, a: T5Args) -> Result<()> {
    let rt = g.runtime()?;
    let io = &a.io;
    let mut inputs = candle_core::safetensors::load(&io.input, &candle_core::Device::Cpu)
        .with_context(|| format!("reading {}", io.input.display()))?;
    let ids = inputs.remove("input_ids").ok_or_else(|| {
        let mut found: Vec<&String> = inputs.keys().collect();
        found.sort();
        anyhow!(
            "{}: no `input_ids` tensor (int64 [batch, seq_len]); found {found:?}",
            io.input.display()
        )
    })?;
    let encoder = T5Encoder::load(&io.model, rt.dtype, &rt.device)
        .with_context(|| format!("loading T5 encoder {}", io.model.display()))?;
    let t0 = std::time::Instant::now();
    let out = encoder
        .forward(&ids)
        .with_context(|| format!("{}: input_ids {:?}", io.input.display(), ids.dims()))?;
    drop(encoder);
    tracing::info!(
        "T5 encoder: {:?} -> {:?} {:?} in {:.2?}",
        ids.dims(),
        out.dims(),
        out.dtype(),
        t0.elapsed()
    );
    videovla::util::fs::write_safetensors(&io.output, &HashMap::from([("last_hidden_state", out)]))
        .with_context(|| format!("writing {}", io.output.display()))?;
    Ok(())
}
