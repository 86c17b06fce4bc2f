//! `videovla imagine`: predict, then decode the imagined future and write it out: an H.264
//! `imagined.mp4`, every frame as PNG, a contact sheet with the instruction and actions, and
//! (with `--compare`) the real execution side by side.

use super::policy_opts::{CheckpointOpts, SampleOpts};
use super::predict::{
    actions_out, load_requests, log_peak_rss, predict_options, printable, read_requests,
    ACTION_NAMES,
};
use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use image::RgbImage;
use std::path::{Path, PathBuf};
use videovla::models::transformer::Objective;
use videovla::pipeline::predict;
use videovla::video::{
    contact_sheet, frames_from_tensor, load_frames, save_png, side_by_side, write_mp4, write_pngs,
    ContactSheet,
};

/// Highest `--fps` the MP4 writer takes.
const MAX_FPS: f64 = 240.0;

#[derive(Args, Debug)]
pub struct ImagineArgs {
    #[command(flatten)]
    pub checkpoint: CheckpointOpts,
    /// Observation image (PNG/JPEG).
    #[arg(long)]
    pub image: PathBuf,
    /// Language instruction.
    #[arg(long)]
    pub instruction: String,
    /// Output directory (created): imagined.mp4, frames/, contact_sheet.png, actions.json.
    #[arg(long, short = 'o', default_value = "imagined")]
    pub output: PathBuf,
    /// Frame rate of the MP4 (the release writes 8).
    #[arg(long, default_value_t = 8.0)]
    pub fps: f64,
    /// Contact sheet: every k-th imagined frame.
    #[arg(long, default_value_t = 4)]
    pub every: usize,
    /// The real execution (an MP4 or a directory of frames) to put side by side in compare.mp4.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Dataset whose norm stats unnormalise the actions.
    #[arg(long)]
    pub unnorm_key: Option<String>,
    #[command(flatten)]
    pub sample: SampleOpts,
}

fn resize_to(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.dimensions() == (w, h) {
        img.clone()
    } else {
        image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle)
    }
}

/// The `--compare` frames, read before any work so a bad path fails fast.
fn read_compare(real_src: &Path) -> Result<Vec<RgbImage>> {
    let real = load_frames(real_src)
        .with_context(|| format!("reading --compare {}", real_src.display()))?;
    if real.is_empty() {
        bail!("--compare {}: no frames", real_src.display());
    }
    Ok(real)
}

fn write_compare(
    out: &Path,
    imagined: &[RgbImage],
    real: &[RgbImage],
    fps: f64,
) -> Result<PathBuf> {
    let (w, h) = imagined[0].dimensions();
    // Pair frame i of the imagination with frame i of the execution (the last real frame repeats).
    let frames: Vec<RgbImage> = imagined
        .iter()
        .enumerate()
        .map(|(i, f)| side_by_side(f, &resize_to(&real[i.min(real.len() - 1)], w, h)))
        .collect();
    let p = out.join("compare.mp4");
    write_mp4(&p, &frames, fps)?;
    Ok(p)
}

pub fn run(g: &GlobalOpts, a: ImagineArgs) -> Result<()> {
    if a.every == 0 {
        bail!("--every must be at least 1");
    }
    // Checked before any work, so a bad option leaves no half-written output directory.
    if !(a.fps > 0.0 && a.fps <= MAX_FPS) {
        bail!("--fps {}: expected a frame rate in (0, {MAX_FPS}]", a.fps);
    }
    let real = a.compare.as_deref().map(read_compare).transpose()?;
    let pairs = read_requests(
        std::slice::from_ref(&a.image),
        std::slice::from_ref(&a.instruction),
        None,
    )?;
    let bundle = a.checkpoint.open()?;
    if bundle.config.model.objective == Objective::ActionOnly {
        bail!(
            "{} is an `objective: action_only` checkpoint: it predicts actions only, there is no imagined video to decode (use `videovla predict`)",
            a.checkpoint.checkpoint.display()
        );
    }
    let requests = load_requests(&pairs)?;
    let opts = predict_options(g, &a.sample, a.checkpoint.text_cache.clone(), true)?;
    let out = predict(&bundle, &requests, &opts)?;
    let (actions, unnorm) = actions_out(&bundle, &out.raw_actions, a.unnorm_key.as_deref())?;
    let video = out
        .video
        .as_ref()
        .context("the pipeline returned no decoded video")?;
    let frames = frames_from_tensor(&video.get(0)?)?;

    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("creating {}", a.output.display()))?;
    let mp4 = a.output.join("imagined.mp4");
    write_mp4(&mp4, &frames, a.fps)?;
    let pngs = write_pngs(&frames, &a.output.join("frames"))?;

    let obs = &requests[0].image;
    let (fw, fh) = frames[0].dimensions();
    let obs_img = RgbImage::from_raw(obs.width as u32, obs.height as u32, obs.data.clone())
        .context("observation buffer")?;
    let obs_img = resize_to(&obs_img, fw, fh);
    let mut caption = vec![format!("instruction: {}", printable(&a.instruction))];
    caption.push(format!(
        "actions ({}):",
        unnorm
            .as_deref()
            .map_or("raw".to_string(), |k| format!("unnormalised, {k}"))
    ));
    caption.push(format!(
        "     {}",
        ACTION_NAMES
            .iter()
            .map(|n| format!("{n:>8}"))
            .collect::<String>()
    ));
    for (k, row) in actions[0].iter().enumerate() {
        caption.push(format!(
            "{k:>3}  {}",
            row.iter().map(|x| format!("{x:>8.3}")).collect::<String>()
        ));
    }
    let sheet = contact_sheet(&ContactSheet {
        observation: &obs_img,
        frames: &frames,
        every: a.every,
        caption: &caption,
    });
    let sheet_path = a.output.join("contact_sheet.png");
    save_png(&sheet, &sheet_path)?;

    let compare = match &real {
        Some(real) => Some(write_compare(&a.output, &frames, real, a.fps)?),
        None => None,
    };
    let mut summary = serde_json::json!({
        "instruction": a.instruction,
        "image": a.image.display().to_string(),
        "actions": actions[0],
        "raw_actions": out.raw_actions.get(0)?.to_vec2::<f32>()?,
        "unnorm_key": unnorm,
        "frames": frames.len(),
        "fps": a.fps,
        "timing_ms": out.timing,
        "seed": a.sample.seed,
    });
    if let (Some(ag), Some(m)) = (&out.agreement, summary.as_object_mut()) {
        m.insert("samples".into(), ag.samples.into());
        m.insert("confidence".into(), ag.confidence[0].into());
        m.insert("action_spread".into(), ag.action_spread[0].into());
        m.insert("latent_spread".into(), ag.latent_spread[0].into());
    }
    let json_path = a.output.join("actions.json");
    videovla::util::fs::write_atomic(
        &json_path,
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;

    println!(
        "imagined {} frames {}x{} -> {}",
        frames.len(),
        fw,
        fh,
        mp4.display()
    );
    println!(
        "frames:        {} PNGs in {}",
        pngs.len(),
        a.output.join("frames").display()
    );
    println!("contact sheet: {}", sheet_path.display());
    if let Some(c) = compare {
        println!("comparison:    {}", c.display());
    }
    println!("actions:       {}", json_path.display());
    if let Some(ag) = &out.agreement {
        println!(
            "confidence:    {:.3} over {} samples (action spread {:.4}, imagined-latent spread {:.4})",
            ag.confidence[0], ag.samples, ag.action_spread[0], ag.latent_spread[0]
        );
    }
    let t = &out.timing;
    println!(
        "timing: text {:.0} ms, vae encode {:.0} ms, denoise {:.0} ms, vae decode {:.0} ms, total {:.0} ms",
        t.text, t.vae_encode, t.denoise, t.vae_decode, t.total
    );
    log_peak_rss();
    Ok(())
}
