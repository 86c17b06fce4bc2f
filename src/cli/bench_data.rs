//! `videovla bench data`: training windows per second from a dataset (RLDS shards or LeRobot)
//! through the full pipeline (record read + CRC, Example decode, standardisation, JPEG decode,
//! cover resize + crop, normalisation) on the bounded worker pool. One JSON line per run.

use super::GlobalOpts;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use videovla::data::loader::{Loader, LoaderConfig, MixtureEntry};
use videovla::data::open::open_dataset;
use videovla::data::registry::Registry;
use videovla::data::rlds::ReadOptions;
use videovla::data::stats::NormStats;
use videovla::data::window::WindowSpec;

#[derive(Args, Debug)]
pub struct DataBenchArgs {
    /// Dataset directory (as for `videovla stats --data`).
    #[arg(long)]
    pub data: PathBuf,
    /// Registry name or alias.
    #[arg(long)]
    pub dataset: String,
    /// Extra dataset configs (JSON, same shape as the built-in registry).
    #[arg(long)]
    pub registry: Option<PathBuf>,
    /// Optional norm_stats.json (normalisation is part of the measured work when given).
    #[arg(long)]
    pub norm_stats: Option<PathBuf>,
    /// Decoding worker threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Episode visits in flight (the loader's bounded buffer).
    #[arg(long, default_value_t = 4)]
    pub buffer: usize,
    /// Episode visits measured (after one warm-up visit per worker).
    #[arg(long, default_value_t = 16)]
    pub visits: usize,
    /// Windows per episode visit.
    #[arg(long, default_value_t = 1)]
    pub windows_per_episode: usize,
    /// Frames per window, observation included (4k+1; 49 = 13 latent frames).
    #[arg(long, default_value_t = 49)]
    pub num_frames: usize,
    /// Steps between consecutive window frames.
    #[arg(long, default_value_t = 1)]
    pub frame_stride: usize,
    /// Actions per window (K).
    #[arg(long, default_value_t = 6)]
    pub action_chunk: usize,
    /// Output frame height = width.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Skip the data CRC check (length CRCs are always checked).
    #[arg(long)]
    pub no_verify_crc: bool,
    /// Seed of the window shuffle.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run_data(_g: &GlobalOpts, a: DataBenchArgs) -> Result<()> {
    let registry = Registry::load(a.registry.as_deref())?;
    let opts = ReadOptions {
        verify_crc: !a.no_verify_crc,
        ..Default::default()
    };
    let ds = Arc::new(open_dataset(&a.data, &a.dataset, &registry, opts)?);
    let stats = match &a.norm_stats {
        Some(p) => videovla::data::stats::read_norm_stats(p)?,
        None => NormStats::new(),
    };
    let spec = WindowSpec {
        num_frames: a.num_frames,
        frame_stride: a.frame_stride,
        action_chunk: a.action_chunk,
        height: a.size,
        width: a.size,
        ..Default::default()
    };
    let warm = a.workers.max(1);
    let cfg = LoaderConfig {
        seed: a.seed,
        workers: a.workers,
        buffer: a.buffer,
        windows_per_episode: a.windows_per_episode,
        max_visits: Some(warm + a.visits),
    };
    let mut loader = Loader::new(
        vec![MixtureEntry {
            dataset: ds.clone(),
            weight: 1.0,
        }],
        stats,
        spec.clone(),
        &cfg,
    )?;
    // Warm-up: the first visits also fill the pipeline.
    for _ in 0..warm * a.windows_per_episode.max(1) {
        loader.next().transpose()?;
    }
    let t0 = Instant::now();
    let mut windows = 0usize;
    for w in loader {
        w?;
        windows += 1;
    }
    let s = t0.elapsed().as_secs_f64();
    let line = serde_json::json!({
        "bench": "data",
        "dataset": ds.name,
        "episodes": ds.num_episodes(),
        "workers": a.workers,
        "buffer": a.buffer,
        "num_frames": a.num_frames,
        "frame_stride": a.frame_stride,
        "size": a.size,
        "verify_crc": !a.no_verify_crc,
        "windows": windows,
        "seconds": s,
        "windows_per_s": windows as f64 / s,
        "frames_per_s": (windows * a.num_frames) as f64 / s,
        "window_mb": spec.window_bytes() as f64 / 1e6,
        "buffer_mb_bound": (a.buffer * a.windows_per_episode.max(1) * spec.window_bytes()) as f64 / 1e6,
    });
    println!("{line}");
    Ok(())
}
