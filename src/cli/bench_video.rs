//! `videovla bench video --file F.mp4`: decoded frames per second of a whole MP4 video track
//! (demux + H.264/AV1 decode + YUV→RGB), the work a LeRobot video feature costs the loader.
//! One JSON line; `scripts/bench/bench_video.py compare` alternates it with PyAV (LeRobot's decoder).

use super::measure::median;
use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;
use videovla::util::proc::cpu_seconds;
use videovla::video::decode::{sniff_codec, VideoTrack};

#[derive(Args, Debug)]
pub struct VideoBenchArgs {
    /// MP4 file with an H.264 or AV1 video track (`scripts/bench/bench_video.py make` writes LeRobot-like ones).
    #[arg(long)]
    pub file: PathBuf,
    /// Timed full decodes (after one untimed warm-up).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
}

pub fn run_video(_g: &GlobalOpts, a: VideoBenchArgs) -> Result<()> {
    anyhow::ensure!(a.repeats >= 1, "--repeats must be >= 1");
    let codec = sniff_codec(&a.file).with_context(|| format!("reading {}", a.file.display()))?;
    let decode = || -> Result<(usize, u32, u32)> {
        let mut t = VideoTrack::open(&a.file)?;
        anyhow::ensure!(!t.is_empty(), "{}: no frames", a.file.display());
        let n = t.frames(0, t.len() - 1)?.len();
        Ok((n, t.width, t.height))
    };
    decode()?;
    let (mut times, mut cpu) = (Vec::new(), Vec::new());
    let mut shape = (0, 0, 0);
    for _ in 0..a.repeats {
        let (c0, t0) = (cpu_seconds(), Instant::now());
        shape = decode()?;
        times.push(t0.elapsed().as_secs_f64());
        cpu.push(cpu_seconds() - c0);
    }
    let s = median(&times);
    let line = serde_json::json!({
        "bench": "video",
        "impl": "videovla",
        "file": a.file.display().to_string(),
        "codec": format!("{codec:?}"),
        "av1_asm": cfg!(feature = "av1-asm"),
        "frames": shape.0,
        "width": shape.1,
        "height": shape.2,
        "seconds": s,
        "seconds_all": times,
        "cpu_seconds": median(&cpu),
        "frames_per_s": shape.0 as f64 / s,
    });
    println!("{line}");
    Ok(())
}
