//! `videovla component transformer` (diffusers semantics) and `videovla component dit` (ours,
//! with the action modality).
//!
//! transformer: inputs `hidden_states` [B,F,C_in,H,W], `encoder_hidden_states` [B,L,D_text],
//! `timestep` [B], optional `rope_cos`/`rope_sin` [F*H/p*W/p, head_dim]; output `sample`
//! [B,F,C_out,H,W].
//!
//! dit: inputs `noisy_latents` [B,F,C,H,W], optional `image_latents` [B,F,C,H,W] (channel
//! concat), `encoder_hidden_states` [B,L,D_text], `timestep` [B], `noisy_actions` [B,K,A],
//! optional `robot_ids` [B], optional `rope_cos`/`rope_sin`; outputs `video_pred`
//! [B,F,C_out,H,W] and `action_pred` [B,K,A] (v-predictions).

use super::{ComponentIo, GlobalOpts};
use anyhow::{Context, Result};
use candle_core::Tensor;
use clap::Args;
use std::collections::HashMap;
use std::path::PathBuf;
use videovla::models::transformer::{load, DitInputs, LoadOptions, RopeTables, Transformer};

#[derive(Args, Debug)]
pub struct TransformerArgs {
    #[command(flatten)]
    pub io: ComponentIo,
}

#[derive(Args, Debug)]
pub struct DitArgs {
    #[command(flatten)]
    pub io: ComponentIo,
    /// Released config as JSON (`model.network_config.params`) for a SAT checkpoint.
    #[arg(long)]
    pub sat_config: Option<PathBuf>,
    /// Parameter-name prefixes that may be missing and are freshly initialised (e.g. `action`).
    #[arg(long, value_delimiter = ',')]
    pub allow_missing: Vec<String>,
}

fn read_inputs(p: &std::path::Path, dev: &candle_core::Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(p, dev)
        .with_context(|| format!("reading inputs {}", p.display()))
}

fn need<'a>(m: &'a HashMap<String, Tensor>, k: &str, file: &std::path::Path) -> Result<&'a Tensor> {
    m.get(k)
        .with_context(|| format!("{}: input tensor `{k}` is missing", file.display()))
}

fn rope_from(
    m: &HashMap<String, Tensor>,
    dit: &Transformer,
    x: &Tensor,
) -> Result<Option<RopeTables>> {
    match (m.get("rope_cos"), m.get("rope_sin")) {
        (Some(c), Some(s)) => {
            let (_, f, _, h, w) = x.dims5()?;
            let p = dit.config().patch_size;
            Ok(Some(RopeTables::from_tensors(c, s, (f, h / p, w / p))?))
        }
        (None, None) => Ok(None),
        _ => anyhow::bail!("give both `rope_cos` and `rope_sin` or neither"),
    }
}

fn write(out: &std::path::Path, t: HashMap<String, Tensor>) -> Result<()> {
    videovla::util::fs::write_safetensors(out, &t)
        .with_context(|| format!("writing {}", out.display()))
}

pub fn run_transformer(g: &GlobalOpts, a: TransformerArgs) -> Result<()> {
    let rt = g.runtime()?;
    let dit = load(&a.io.model, &LoadOptions::default(), rt.dtype, &rt.device)
        .with_context(|| format!("loading transformer {}", a.io.model.display()))?;
    let m = read_inputs(&a.io.input, &rt.device)?;
    let x = need(&m, "hidden_states", &a.io.input)?;
    let rope = rope_from(&m, &dit, x)?;
    let mut inp = DitInputs::new(
        x,
        need(&m, "encoder_hidden_states", &a.io.input)?,
        need(&m, "timestep", &a.io.input)?,
    );
    inp.rope = rope.as_ref();
    let out = dit.forward(&inp)?;
    write(
        &a.io.output,
        HashMap::from([("sample".to_string(), out.video)]),
    )
}

pub fn run_dit(g: &GlobalOpts, a: DitArgs) -> Result<()> {
    let rt = g.runtime()?;
    let opts = LoadOptions {
        sat_config: a.sat_config.clone(),
        allow_missing: a.allow_missing.clone(),
        ..Default::default()
    };
    let dit = load(&a.io.model, &opts, rt.dtype, &rt.device)
        .with_context(|| format!("loading transformer {}", a.io.model.display()))?;
    let m = read_inputs(&a.io.input, &rt.device)?;
    let x = need(&m, "noisy_latents", &a.io.input)?;
    let rope = rope_from(&m, &dit, x)?;
    let mut inp = DitInputs::new(
        x,
        need(&m, "encoder_hidden_states", &a.io.input)?,
        need(&m, "timestep", &a.io.input)?,
    );
    inp.image_latents = m.get("image_latents");
    inp.actions = m.get("noisy_actions");
    inp.robot_ids = m.get("robot_ids");
    inp.rope = rope.as_ref();
    let out = dit.forward(&inp)?;
    let mut t = HashMap::from([("video_pred".to_string(), out.video)]);
    if let Some(a) = out.action {
        t.insert("action_pred".to_string(), a);
    }
    write(&a.io.output, t)
}
