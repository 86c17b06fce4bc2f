//! `videovla predict`: observation image(s) + instruction(s) -> the predicted action chunk.

use super::policy_opts::{CheckpointOpts, SampleOpts};
use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::pipeline::{
    load_observation, predict, Bundle, PredictOptions, PredictOutput, Request,
};

/// Human-readable names of the 7 action dimensions (OXE convention as stored in the stats).
pub const ACTION_NAMES: [&str; 7] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"];

#[derive(Args, Debug)]
pub struct PredictArgs {
    #[command(flatten)]
    pub checkpoint: CheckpointOpts,
    /// Observation image (PNG/JPEG); repeat together with --instruction for a batch.
    #[arg(long, required_unless_present = "requests")]
    pub image: Vec<PathBuf>,
    /// Language instruction; one per --image.
    #[arg(long, required_unless_present = "requests")]
    pub instruction: Vec<String>,
    /// JSON Lines file of requests: {"image": PATH, "instruction": TEXT} per line.
    #[arg(long, conflicts_with_all = ["image", "instruction"])]
    pub requests: Option<PathBuf>,
    /// Dataset whose norm stats unnormalise the actions (a key of the checkpoint's norm_stats.json).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// How many of the K predicted actions are meant to be executed before re-planning (paper: 3).
    #[arg(long, default_value_t = 3)]
    pub execute_first: usize,
    #[command(flatten)]
    pub sample: SampleOpts,
    /// Print JSON (one object per request) instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Reads the (image, instruction) pairs from flags or a JSONL file.
pub fn read_requests(
    images: &[PathBuf],
    instructions: &[String],
    file: Option<&PathBuf>,
) -> Result<Vec<(PathBuf, String)>> {
    let pairs: Vec<(PathBuf, String)> = match file {
        Some(f) => {
            let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
            let text = utf8_text(&bytes).with_context(|| f.display().to_string())?;
            let base = f.parent().map(PathBuf::from).unwrap_or_default();
            text.lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty())
                .map(|(i, l)| {
                    let v: serde_json::Value = serde_json::from_str(l)
                        .with_context(|| format!("{} line {}: not JSON", f.display(), i + 1))?;
                    let field = |k: &str| {
                        string_field(&v, k)
                            .with_context(|| format!("{} line {}", f.display(), i + 1))
                    };
                    let img = field("image")?;
                    let ins = field("instruction")?;
                    let p = PathBuf::from(img);
                    Ok((
                        if p.is_absolute() { p } else { base.join(p) },
                        ins.to_string(),
                    ))
                })
                .collect::<Result<_>>()?
        }
        None => {
            if images.len() != instructions.len() {
                bail!(
                    "got {} --image and {} --instruction: give one instruction per image",
                    images.len(),
                    instructions.len()
                );
            }
            images
                .iter()
                .cloned()
                .zip(instructions.iter().cloned())
                .collect()
        }
    };
    if pairs.is_empty() {
        bail!("no requests: pass --image and --instruction, or --requests FILE.jsonl");
    }
    for (img, ins) in &pairs {
        if ins.trim().is_empty() {
            bail!("the instruction for {} is empty: VideoVLA is conditioned on the instruction; pass one", img.display());
        }
        videovla::serve::protocol::check_instruction("instruction", ins)
            .with_context(|| format!("the instruction for {}", img.display()))?;
    }
    Ok(pairs)
}

/// The text of a file, or an error naming the line and byte offset of the first invalid UTF-8.
fn utf8_text(bytes: &[u8]) -> Result<&str> {
    std::str::from_utf8(bytes).map_err(|e| {
        let at = e.valid_up_to();
        let line = bytes[..at].iter().filter(|&&b| b == b'\n').count() + 1;
        anyhow::anyhow!("line {line} (byte offset {at}): not valid UTF-8")
    })
}

/// A string field of a request object: "missing" only when absent, else what was found.
fn string_field<'a>(v: &'a serde_json::Value, key: &str) -> Result<&'a str> {
    match v.get(key) {
        None | Some(serde_json::Value::Null) => bail!("missing \"{key}\""),
        Some(serde_json::Value::String(s)) => Ok(s),
        Some(other) => bail!("\"{key}\" must be a string, found {other}"),
    }
}

/// Text safe to print on a terminal: control characters (ANSI escapes, carriage returns)
/// are shown escaped instead of acting on the terminal.
pub fn printable(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_control() {
                c.escape_default().to_string()
            } else {
                c.to_string()
            }
        })
        .collect()
}

/// Loads the observation images.
pub fn load_requests(pairs: &[(PathBuf, String)]) -> Result<Vec<Request>> {
    pairs
        .iter()
        .map(|(p, ins)| {
            Ok(Request {
                image: load_observation(p)?,
                instruction: ins.clone(),
            })
        })
        .collect()
}

/// Action chunks of a batch, `[B][K][D]`.
pub type Chunks = Vec<Vec<Vec<f32>>>;

/// Unnormalised actions and the norm-stats key that was applied (None: raw actions).
pub fn actions_out(
    bundle: &Bundle,
    raw: &candle_core::Tensor,
    key: Option<&str>,
) -> Result<(Chunks, Option<String>)> {
    let raw: Chunks = raw.to_vec3()?;
    let Some(path) = &bundle.norm_stats else {
        if let Some(k) = key {
            bail!(
                "--unnorm-key `{k}`: {} has no norm_stats.json, so the actions cannot be unnormalised (drop --unnorm-key for the raw, normalised actions)",
                bundle.root.display()
            );
        }
        tracing::warn!("checkpoint has no norm_stats.json: printing the raw (normalised) actions");
        return Ok((raw.clone(), None));
    };
    let stats = videovla::pipeline::norm::NormStatsFile::load(path)?;
    let (name, s) = stats.select(key)?;
    let out = raw
        .iter()
        .map(|chunk| videovla::pipeline::norm::unnormalize_chunk(s, chunk))
        .collect::<videovla::Result<Chunks>>()?;
    Ok((out, Some(name.to_string())))
}

pub fn print_result(
    pairs: &[(PathBuf, String)],
    out: &PredictOutput,
    actions: &[Vec<Vec<f32>>],
    unnorm: Option<&str>,
    a: &PredictArgs,
    bundle: &Bundle,
) -> Result<()> {
    let raw: Vec<Vec<Vec<f32>>> = out.raw_actions.to_vec3()?;
    for (i, (img, ins)) in pairs.iter().enumerate() {
        if a.json {
            let mut v = serde_json::json!({
                "image": img.display().to_string(),
                "instruction": ins,
                "actions": actions[i],
                "raw_actions": raw[i],
                "unnorm_key": unnorm,
                "execute_first": a.execute_first.min(actions[i].len()),
                "timing_ms": out.timing,
                "seed": a.sample.seed,
                "robot_id": a.sample.robot_id,
                "config": {
                    "sampler": a.sample.sampler.sampler.unwrap_or(bundle.config.diffusion.sampler),
                    "steps": a.sample.sampler.steps.unwrap_or(bundle.config.diffusion.num_inference_steps),
                    "cfg": a.sample.sampler.cfg.unwrap_or(bundle.config.diffusion.cfg),
                    "cfg_scale": a.sample.sampler.cfg_scale.unwrap_or(bundle.config.diffusion.cfg_scale),
                    "model_calls": out.model_calls,
                },
            });
            if let (Some(ag), Some(m)) = (&out.agreement, v.as_object_mut()) {
                m.insert("samples".into(), ag.samples.into());
                m.insert("confidence".into(), ag.confidence[i].into());
                m.insert("action_spread".into(), ag.action_spread[i].into());
                m.insert("latent_spread".into(), ag.latent_spread[i].into());
            }
            println!("{}", serde_json::to_string(&v)?);
            continue;
        }
        println!(
            "{}  \"{}\"",
            printable(&img.display().to_string()),
            printable(ins)
        );
        let names: Vec<String> = (0..actions[i][0].len())
            .map(|d| {
                ACTION_NAMES
                    .get(d)
                    .map_or(format!("a{d}"), |s| s.to_string())
            })
            .collect();
        println!(
            "  step {}",
            names.iter().map(|n| format!("{n:>9}")).collect::<String>()
        );
        for (k, row) in actions[i].iter().enumerate() {
            let mark = if k < a.execute_first { '*' } else { ' ' };
            println!(
                "  {k:>3}{mark} {}",
                row.iter().map(|x| format!("{x:>9.4}")).collect::<String>()
            );
        }
        let stats = match unnorm {
            Some(k) => format!("unnormalised with `{k}` stats"),
            None => "raw model output (no norm stats)".into(),
        };
        println!(
            "  (* = executed: first {} of {}; {stats})",
            a.execute_first.min(actions[i].len()),
            actions[i].len()
        );
        if let Some(ag) = &out.agreement {
            println!(
                "  confidence {:.3} over {} samples (action spread {:.4}, imagined-latent spread {:.4}; kept sample {})",
                ag.confidence[i], ag.samples, ag.action_spread[i], ag.latent_spread[i], ag.chosen[i]
            );
        }
    }
    if !a.json {
        let t = &out.timing;
        println!(
            "timing: text {:.0} ms, vae encode {:.0} ms, denoise {:.0} ms ({} model calls), total {:.0} ms",
            t.text, t.vae_encode, t.denoise, out.model_calls, t.total
        );
    }
    Ok(())
}

pub fn predict_options(
    g: &GlobalOpts,
    s: &SampleOpts,
    text_cache: Option<PathBuf>,
    decode: bool,
) -> Result<PredictOptions> {
    let rt = g.runtime()?;
    Ok(PredictOptions {
        sampler: s.overrides()?,
        seed: s.seed,
        robot_id: s.robot_id,
        latent_frames: s.future_latents,
        dtype: rt.dtype,
        device: rt.device,
        text_cache,
        decode,
        progress: !g.quiet,
        noise: None,
        samples: s.samples,
    })
}

pub fn log_peak_rss() {
    if let Some(b) = videovla::util::proc::peak_rss_bytes() {
        tracing::info!("peak RSS {}", videovla::util::human_bytes(b));
    }
}

pub fn run(g: &GlobalOpts, a: PredictArgs) -> Result<()> {
    let pairs = read_requests(&a.image, &a.instruction, a.requests.as_ref())?;
    let bundle = a.checkpoint.open()?;
    let k = bundle.config.model.num_action_tokens;
    if a.execute_first == 0 || a.execute_first > k {
        bail!(
            "--execute-first {}: the checkpoint predicts {k} actions per chunk; pass 1..={k}",
            a.execute_first
        );
    }
    let requests = load_requests(&pairs)?;
    let opts = predict_options(g, &a.sample, a.checkpoint.text_cache.clone(), false)?;
    let out = predict(&bundle, &requests, &opts)?;
    let (actions, unnorm) = actions_out(&bundle, &out.raw_actions, a.unnorm_key.as_deref())?;
    print_result(&pairs, &out, &actions, unnorm.as_deref(), &a, &bundle)?;
    log_peak_rss();
    Ok(())
}
