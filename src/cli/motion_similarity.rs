//! `videovla motion-similarity --imagined a.mp4 --executed b.mp4`: the paper's
//! imagination–execution motion similarity (`videovla::eval::motion`).

use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::eval::{motion_similarity, MotionParams};

#[derive(Args, Debug)]
pub struct MotionSimilarityArgs {
    /// The imagined video (`imagine`'s imagined.mp4, or a directory of PNG/JPEG frames).
    #[arg(long)]
    pub imagined: PathBuf,
    /// The executed video (the real or simulated rollout, MP4 or a frame directory).
    #[arg(long)]
    pub executed: PathBuf,
    /// Print one JSON object (similarity, track counts, matched pairs) instead of a summary.
    #[arg(long)]
    pub json: bool,
    /// Working resolution: frames are resized to cover SIZE x SIZE and centre-cropped.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Resample both videos to this many frames (default: the shorter video's frame count).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Foreground threshold: a track must move at least this many working pixels from its start.
    #[arg(long, default_value_t = 2.0)]
    pub min_motion: f32,
    /// Drop matched pairs whose start points are farther apart than this fraction of the side.
    #[arg(long)]
    pub max_match_distance: Option<f32>,
    /// Most corners detected on the first frame of each video.
    #[arg(long, default_value_t = 400)]
    pub max_corners: usize,
}

/// Largest `--size` (working pixels per side; the model sees 256).
pub const MAX_SIZE: usize = 2048;
/// Largest `--frames` (the release imagines 49).
pub const MAX_FRAMES: usize = 1024;
/// Largest `--frames` x `--size`^2 (working pixels held for tracking, ~4 bytes each).
const MAX_WORK_PIXELS: usize = 1 << 28;

/// Sizes checked before any video is read, so a typo cannot exhaust memory.
fn check_sizes(a: &MotionSimilarityArgs) -> Result<()> {
    if !(32..=MAX_SIZE).contains(&a.size) {
        bail!("--size {}: expected 32..={MAX_SIZE} working pixels", a.size);
    }
    if let Some(f) = a.frames {
        if !(2..=MAX_FRAMES).contains(&f) {
            bail!("--frames {f}: expected 2..={MAX_FRAMES}");
        }
        if f * a.size * a.size > MAX_WORK_PIXELS {
            bail!(
                "--frames {f} at --size {}: {} working pixels, the limit is {MAX_WORK_PIXELS}; lower one of them",
                a.size,
                f * a.size * a.size
            );
        }
    }
    if a.max_corners > 100_000 {
        bail!("--max-corners {}: expected at most 100000", a.max_corners);
    }
    Ok(())
}

pub fn run(_g: &GlobalOpts, a: MotionSimilarityArgs) -> Result<()> {
    check_sizes(&a)?;
    let load = |p: &PathBuf, what: &str| {
        videovla::video::load_frames(p)
            .with_context(|| format!("reading the {what} video {}", p.display()))
    };
    let imagined = load(&a.imagined, "imagined")?;
    let executed = load(&a.executed, "executed")?;
    let mut p = MotionParams {
        size: a.size,
        frames: a.frames,
        min_motion: a.min_motion,
        max_match_distance: a.max_match_distance,
        ..Default::default()
    };
    p.corners.max_corners = a.max_corners.max(1);
    let t0 = std::time::Instant::now();
    let r = motion_similarity(&imagined, &executed, &p).context("motion similarity")?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    if a.json {
        let mut v = serde_json::to_value(&r)?;
        v["imagined"] = a.imagined.display().to_string().into();
        v["executed"] = a.executed.display().to_string().into();
        v["elapsed_ms"] = ms.into();
        println!("{v}");
        return Ok(());
    }
    match r.similarity {
        Some(s) => println!("motion similarity: {s:.4}"),
        None => {
            println!("motion similarity: undefined (no moving foreground in one of the videos)")
        }
    }
    println!(
        "  frames {} at {}x{}; corners {} / {}; tracked {} / {}; foreground {} / {} (imagined / executed); matched {} pairs; {:.0} ms",
        r.frames,
        r.size,
        r.size,
        r.corners_imagined,
        r.corners_executed,
        r.tracked_imagined,
        r.tracked_executed,
        r.foreground_imagined,
        r.foreground_executed,
        r.matched,
        ms
    );
    Ok(())
}
