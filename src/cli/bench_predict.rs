//! `videovla bench predict`: median time of one control step (T5 -> VAE encode -> DiT sampling ->
//! optional VAE decode) and of each stage, plus peak RSS, on random weights written by
//! `scripts/bench/bench_torch_predict.py make-bundle` (the PyTorch side loads the very same files).
//!
//! All models stay resident across control steps (loading is reported as `load_s`), so a step
//! is what a deployed policy pays per observation; the stages are the ones `videovla predict`
//! reports (`pipeline::{observations, image_latents, denoise}`).

use super::measure::median;
use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;
use videovla::config::Config;
use videovla::diffusion::SamplerOverrides;
use videovla::models::t5::{T5Encoder, T5Tokenizer};
use videovla::models::vae::{from_dit_latents, AutoencoderKLCogVideoX};
use videovla::pipeline::{self, Bundle, BundleOverrides, PredictOptions, Request};
use videovla::util::proc::{cpu_seconds, mib, peak_rss_bytes};

/// The instruction every control step encodes (same string on the PyTorch side).
const INSTRUCTION: &str = "pick up the coke can from the drawer";
/// The robot id the released script passes.
const ROBOT_ID: u32 = pipeline::RELEASED_ROBOT_ID;

#[derive(Args, Debug)]
pub struct PredictBenchArgs {
    /// Config (preset or JSON file) that defines the benchmarked model sizes and sampler.
    #[arg(long, default_value = "configs/bench-medium.json")]
    pub config: String,
    /// Random-weight bundle for that config (`scripts/bench/bench_torch_predict.py make-bundle`).
    #[arg(long, default_value = "target/bench-medium")]
    pub bundle: PathBuf,
    /// Observation image.
    #[arg(long, default_value = "assets/observation.png")]
    pub image: PathBuf,
    /// Sampler steps (default: the config's `diffusion.num_inference_steps`).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Latent frames to predict (default: the config's, from `model.sample_frames`).
    #[arg(long)]
    pub latent_frames: Option<usize>,
    /// Timed control steps (after `--warmup` untimed ones).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Untimed control steps before the timed ones.
    #[arg(long, default_value_t = 0)]
    pub warmup: usize,
    /// Worker threads (sets RAYON_NUM_THREADS before any work starts).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also decode the predicted latents (what `imagine` adds).
    #[arg(long)]
    pub decode: bool,
    /// Seed of the sampler noise and the observation posterior sample.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON line instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// Seconds per stage of one control step.
#[derive(Debug, Clone, Default, serde::Serialize)]
struct StepTimes {
    text: f64,
    vae_encode: f64,
    denoise: f64,
    vae_decode: f64,
    total: f64,
    /// User + system CPU seconds of the whole step (all threads).
    cpu: f64,
}

const STAGES: [&str; 4] = ["text", "vae_encode", "denoise", "vae_decode"];

impl StepTimes {
    fn get(&self, stage: &str) -> f64 {
        match stage {
            "text" => self.text,
            "vae_encode" => self.vae_encode,
            "denoise" => self.denoise,
            "vae_decode" => self.vae_decode,
            "cpu" => self.cpu,
            _ => self.total,
        }
    }
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

pub fn run_predict(g: &GlobalOpts, a: PredictBenchArgs) -> Result<()> {
    if let Some(n) = a.threads {
        // Read by rayon's global pool and candle's gemm on first use; nothing has run yet.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    anyhow::ensure!(a.repeats >= 1, "--repeats must be >= 1");
    let rt = g.runtime()?;
    let dev = &rt.device;
    if !a.bundle.join(videovla::bundle::CONFIG_FILE).is_file() {
        anyhow::bail!(
            "no benchmark bundle at {} (random weights for {}): create it with\n  \
             python scripts/bench/bench_torch_predict.py make-bundle --config {} \
             --release-src PATH/TO/VideoVLA --out {}",
            a.bundle.display(),
            a.config,
            a.config,
            a.bundle.display()
        );
    }
    let mut bundle = Bundle::open(&a.bundle, &BundleOverrides::default())
        .with_context(|| format!("opening bench bundle {}", a.bundle.display()))?;
    // The bundle holds the weights; --config is the truth for sizes and sampler settings.
    let want = Config::load(&a.config, &[])?;
    let have = &bundle.config;
    let same_sizes = have.model == want.model
        && (have.vae.latent_channels, have.vae.spatial_compression)
            == (want.vae.latent_channels, want.vae.spatial_compression)
        && (have.text.max_length, have.text.embed_dim)
            == (want.text.max_length, want.text.embed_dim);
    anyhow::ensure!(
        same_sizes,
        "bench bundle {} was made for another config than {} (re-run make-bundle)",
        a.bundle.display(),
        a.config
    );
    bundle.config.diffusion = want.diffusion.clone();
    bundle.config.vae.scaling_factor = want.vae.scaling_factor;
    bundle.config.name = want.name.clone();
    let cfg = &bundle.config;

    let t_load = Instant::now();
    let tokenizer = T5Tokenizer::from_path(&bundle.tokenizer)?;
    let t5 = T5Encoder::load(&bundle.text_encoder, rt.dtype, dev)
        .with_context(|| format!("loading T5 {}", bundle.text_encoder.display()))?;
    // candle's CPU backend has no bf16 conv: the VAE runs in f32 there (as `predict` does).
    let vae_dtype = if dev.is_cpu() {
        candle_core::DType::F32
    } else {
        rt.dtype
    };
    let vae = AutoencoderKLCogVideoX::load(&bundle.vae, vae_dtype, dev)
        .with_context(|| format!("loading VAE {}", bundle.vae.display()))?;
    let dit = pipeline::load_dit(&bundle, rt.dtype, dev).context("loading the DiT")?;
    let load_s = secs(t_load);

    let request = Request {
        image: pipeline::load_observation(&a.image)?,
        instruction: INSTRUCTION.to_string(),
    };
    let frames = a.latent_frames.unwrap_or(cfg.model.latent_frames());
    anyhow::ensure!(
        (1..=cfg.model.latent_frames()).contains(&frames),
        "--latent-frames {frames}: expected 1..={} (the config's latent frames)",
        cfg.model.latent_frames()
    );
    let opts = PredictOptions {
        sampler: SamplerOverrides {
            steps: a.steps,
            ..Default::default()
        },
        seed: a.seed,
        robot_id: ROBOT_ID,
        latent_frames: Some(frames),
        dtype: rt.dtype,
        device: dev.clone(),
        text_cache: None,
        decode: a.decode,
        progress: false,
        noise: None,
    };
    let steps = a.steps.unwrap_or(cfg.diffusion.num_inference_steps);
    let threads = candle_core::utils::get_num_threads();

    let mut runs: Vec<StepTimes> = Vec::with_capacity(a.repeats);
    let mut model_calls = 0;
    for i in 0..a.warmup + a.repeats {
        let mut st = StepTimes::default();
        let t_total = Instant::now();
        let c_total = cpu_seconds();

        let t0 = Instant::now();
        let ids = tokenizer
            .encode_batch(&[INSTRUCTION], cfg.text.max_length)?
            .to_tensor(dev)?;
        let text = t5.forward(&ids)?;
        st.text = secs(t0);

        let t0 = Instant::now();
        let obs = pipeline::observations(&bundle, std::slice::from_ref(&request), dev)?;
        let image = pipeline::image_latents(
            &vae,
            &obs,
            cfg.vae.scaling_factor,
            frames,
            None,
            a.seed.wrapping_add(i as u64),
        )?;
        st.vae_encode = secs(t0);

        let t0 = Instant::now();
        let run_opts = PredictOptions {
            seed: a.seed.wrapping_add(i as u64),
            ..opts.clone()
        };
        let (out, calls) = pipeline::denoise(&bundle, &dit, text, image, &run_opts)?;
        // Force completion on asynchronous devices.
        let actions = out.actions.flatten_all()?.to_vec1::<f32>()?;
        st.denoise = secs(t0);
        model_calls = calls;
        if actions.iter().any(|x| !x.is_finite()) {
            tracing::warn!("non-finite actions (random weights)");
        }

        if a.decode {
            let t0 = Instant::now();
            let z = from_dit_latents(&out.video, cfg.vae.scaling_factor)?.to_dtype(vae.dtype())?;
            let y = vae.decode(&z)?;
            let _ = y.flatten_all()?.narrow(0, 0, 1)?.to_vec1::<f32>();
            st.vae_decode = secs(t0);
        }
        st.total = secs(t_total);
        st.cpu = cpu_seconds() - c_total;
        tracing::info!(
            "control step {i}: {:.2} s (text {:.2}, vae_encode {:.2}, denoise {:.2}, vae_decode {:.2})",
            st.total,
            st.text,
            st.vae_encode,
            st.denoise,
            st.vae_decode
        );
        if i >= a.warmup {
            runs.push(st);
        }
    }

    let med = |stage: &str| median(&runs.iter().map(|r| r.get(stage)).collect::<Vec<_>>());
    let peak = mib(peak_rss_bytes());
    if a.json {
        let stages: serde_json::Map<String, serde_json::Value> = STAGES
            .iter()
            .map(|s| (s.to_string(), med(s).into()))
            .collect();
        let line = serde_json::json!({
            "impl": "videovla",
            "config": cfg.name,
            "threads": threads,
            "device": rt.spec.to_string(),
            "dtype": videovla::device::dtype_name(rt.dtype),
            "steps": steps,
            "model_calls": model_calls,
            "repeats": a.repeats,
            "decode": a.decode,
            "latent_frames": frames,
            "median_s": med("total"),
            "cpu_median_s": med("cpu"),
            "stages_median_s": stages,
            "runs_s": runs,
            "load_s": load_s,
            "peak_rss_mib": peak,
        });
        // The bench's result is its stdout (one JSON line).
        println!("{line}");
    } else {
        println!(
            "videovla bench predict: config {}, {} sampler steps ({model_calls} DiT calls), {frames} latent frames, \
             {threads} threads, {} {}",
            cfg.name.as_deref().unwrap_or(&a.config),
            steps,
            rt.spec,
            videovla::device::dtype_name(rt.dtype)
        );
        println!("load {load_s:.2} s; median of {} control steps:", a.repeats);
        for s in STAGES {
            println!("  {s:<11} {:>8.3} s", med(s));
        }
        println!("  {:<11} {:>8.3} s", "total", med("total"));
        println!("  {:<11} {:>8.3} s", "cpu", med("cpu"));
        println!("peak RSS {peak:.0} MiB");
    }
    Ok(())
}
