//! `videovla bench <what>`: timings and peak memory of one component, printed as one JSON line
//! per case so `scripts/bench/bench_torch.py compare` can alternate them with the PyTorch reference.

use super::measure::median;
use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::time::Instant;
use videovla::models::vae::{gaussian_noise, AutoencoderKLCogVideoX};
use videovla::util::proc::{cpu_seconds, mib, peak_rss_bytes, reset_peak_rss, rss_bytes};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub cmd: BenchCmd,
}

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// VAE decode of N latent frames at a square latent size (what the policy does per step).
    Vae(VaeBenchArgs),
    /// Training windows/s from a robot dataset (RLDS shards or LeRobot) on the loader pool.
    Data(super::bench_data::DataBenchArgs),
    /// One control step (T5, VAE encode, DiT sampling, optional decode) on a random-weight bundle.
    Predict(super::bench_predict::PredictBenchArgs),
    /// One DiT training step (noising, forward, loss, backward, AdamW): samples/s and peak RSS.
    Train(super::bench_train::TrainBenchArgs),
    /// An all-zero bundle with a config's real shapes (sparse files) for `bench predict`.
    MakeBundle(super::bench_bundle::MakeBundleArgs),
    /// Decoded frames/s of a whole MP4 video track (H.264 or AV1), as LeRobot video features cost.
    Video(super::bench_video::VideoBenchArgs),
}

#[derive(Args, Debug)]
pub struct VaeBenchArgs {
    /// diffusers `vae/` directory (`scripts/bench/bench_torch.py make-model` writes the mid-size one).
    #[arg(long)]
    pub model: PathBuf,
    /// Latent frame counts to decode, one case each.
    #[arg(long, value_delimiter = ',', default_value = "4,13")]
    pub latents: Vec<usize>,
    /// Latent height = width.
    #[arg(long, default_value_t = 32)]
    pub size: usize,
    /// Timed runs per case (after `--warmup` untimed ones).
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Untimed runs before the timed ones (warm caches and allocator).
    #[arg(long, default_value_t = 0)]
    pub warmup: usize,
    /// Worker threads (sets RAYON_NUM_THREADS before any work starts).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the random latents.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(g: &GlobalOpts, a: BenchArgs) -> Result<()> {
    match a.cmd {
        BenchCmd::Vae(x) => run_vae(g, x),
        BenchCmd::Data(x) => super::bench_data::run_data(g, x),
        BenchCmd::Predict(x) => super::bench_predict::run_predict(g, x),
        BenchCmd::Train(x) => super::bench_train::run_train(g, x),
        BenchCmd::MakeBundle(x) => super::bench_bundle::run(g, x),
        BenchCmd::Video(x) => super::bench_video::run_video(g, x),
    }
}

fn run_vae(g: &GlobalOpts, a: VaeBenchArgs) -> Result<()> {
    if let Some(n) = a.threads {
        // Read by rayon's global pool and candle's gemm on first use; nothing has run yet.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    anyhow::ensure!(a.repeats >= 1, "--repeats must be >= 1");
    let rt = g.runtime()?;
    let t_load = Instant::now();
    let vae = AutoencoderKLCogVideoX::load(&a.model, rt.dtype, &rt.device)
        .with_context(|| format!("loading VAE {}", a.model.display()))?;
    let load_s = t_load.elapsed().as_secs_f64();
    let threads = candle_core::utils::get_num_threads();
    for &t in &a.latents {
        let shape = [1, vae.cfg.latent_channels, t, a.size, a.size];
        let z = gaussian_noise(&shape, a.seed)?;
        reset_peak_rss();
        let rss_before = mib(rss_bytes());
        for _ in 0..a.warmup {
            vae.decode(&z)?;
        }
        let mut times = Vec::with_capacity(a.repeats);
        let mut cpu = Vec::with_capacity(a.repeats);
        let mut out_shape = Vec::new();
        for _ in 0..a.repeats {
            let c0 = cpu_seconds();
            let t0 = Instant::now();
            let y = vae.decode(&z)?;
            // Force completion on asynchronous devices.
            let _ = y.flatten_all()?.narrow(0, 0, 1)?.to_vec1::<f32>().ok();
            times.push(t0.elapsed().as_secs_f64());
            cpu.push(cpu_seconds() - c0);
            out_shape = y.dims().to_vec();
        }
        let peak = mib(peak_rss_bytes());
        let med = median(&times);
        tracing::info!(
            "vae decode {t} latents {0}x{0}: median {med:.2} s, peak RSS {peak:.0} MiB",
            a.size
        );
        let line = serde_json::json!({
            "impl": "candle",
            "case": format!("decode_t{t}_{}x{}", a.size, a.size),
            "latents": t,
            "size": a.size,
            "out_shape": out_shape,
            "threads": threads,
            "device": rt.spec.to_string(),
            "dtype": videovla::device::dtype_name(rt.dtype),
            "times_s": times,
            "median_s": med,
            "cpu_s": cpu,
            "load_s": load_s,
            "rss_before_mib": rss_before,
            "peak_rss_mib": peak,
        });
        // The bench's result is its stdout (one JSON line per case).
        println!("{line}");
    }
    Ok(())
}
