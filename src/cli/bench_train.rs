//! `videovla bench train`: samples/s and peak RSS of one training step of the DiT — the
//! released objective's noising (`TrainingObjective`), forward, loss, backward and an AdamW step
//! over every parameter, through the trainer's own `train::step` — at a config's sizes
//! (default `configs/bench-medium.json`), with random weights.
//! With `--set 'model.lora={"rank":R,"alpha":R}'` it times a LoRA step (adapters only).
//! `scripts/bench/bench_torch.py train` times the same step of the released engine
//! (`SATVideoDiffusionEngine_withact.forward` + `loss.backward()` + `torch.optim.AdamW`), and
//! `scripts/bench/bench_torch.py compare-train` alternates the two.

use super::measure::median;
use super::GlobalOpts;
use anyhow::Result;
use candle_core::{DType, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use clap::Args;
use std::time::Instant;
use videovla::config::Config;
use videovla::diffusion::{NoiseSource, Prediction, TrainingObjective};
use videovla::models::transformer::{expected_shapes, DitInputs, GradSink, Transformer};
use videovla::train::config::TrainConfig;
use videovla::train::optim::{AdamW, AdamWParams};
use videovla::train::step::{step as train_step, MicroLoss, StepOptions, StepOutcome};
use videovla::util::proc::{cpu_seconds, mib, peak_rss_bytes, reset_peak_rss, rss_bytes};

/// The paper's optimiser settings (lr 1e-5, weight decay 1e-4; torch's default betas/eps).
const LR: f64 = 1e-5;
const WEIGHT_DECAY: f64 = 1e-4;
const ADAM_BETAS: (f64, f64) = (0.9, 0.999);
const ADAM_EPS: f64 = 1e-8;
/// The robot id the released script passes.
const ROBOT_ID: u32 = videovla::pipeline::RELEASED_ROBOT_ID;

#[derive(Args, Debug)]
pub struct TrainBenchArgs {
    /// Config (preset or JSON file) that defines the benchmarked DiT, or a training recipe
    /// (`demo`, `configs/demo.json`, ...), whose `config` is then benchmarked.
    #[arg(long, default_value = "configs/bench-medium.json")]
    pub config: String,
    #[command(flatten)]
    pub overrides: super::SetOpts,
    /// Samples per training step.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Timed training steps (after `--warmup` untimed ones).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Untimed training steps before the timed ones.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Worker threads (sets RAYON_NUM_THREADS before any work starts).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the weights, inputs and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Activation checkpointing per transformer block (the recipe's `gradient_checkpointing`).
    #[arg(long)]
    pub gradient_checkpointing: bool,
    /// Print one JSON line instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

pub fn run_train(g: &GlobalOpts, a: TrainBenchArgs) -> Result<()> {
    if let Some(n) = a.threads {
        // Read by rayon's global pool and candle's gemm on first use; nothing has run yet.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    anyhow::ensure!(
        a.repeats >= 1 && a.batch >= 1,
        "--repeats and --batch must be >= 1"
    );
    let rt = g.runtime()?;
    let cfg = load_model_config(&a.config, &a.overrides.set)?;
    let m = &cfg.model;
    anyhow::ensure!(
        m.has_actions(),
        "bench train needs a model with action tokens"
    );
    let dev = &rt.device;

    // f32 master weights as trainable vars (the trainer's full fine-tune). With `model.lora` set
    // only the adapters train and the base weights are frozen zeros in the compute dtype (what
    // a LoRA step holds and computes; the values do not change its time or memory).
    let t_load = Instant::now();
    let lora = m.lora.is_some();
    let vm = VarMap::new();
    let mut frozen = std::collections::HashMap::new();
    {
        let mut data = vm.data().lock().expect("fresh VarMap");
        for (name, shape) in expected_shapes(m) {
            if lora && !videovla::models::transformer::lora::is_lora_key(&name) {
                frozen.insert(name, Tensor::zeros(shape.as_slice(), rt.dtype, dev)?);
                continue;
            }
            let t = videovla::train::params::fresh_tensor(&name, &shape, a.seed, dev)?;
            let v = Var::from_tensor(&t)?;
            frozen.insert(name.clone(), v.as_tensor().clone());
            data.insert(name, v);
        }
    }
    let model = Transformer::new(m, VarBuilder::from_tensors(frozen, rt.dtype, dev))?;
    let mut vars: Vec<(String, Var)> = vm
        .data()
        .lock()
        .expect("VarMap")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|x, y| x.0.cmp(&y.0));
    let n_params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let mut opt = AdamW::new(
        vars,
        AdamWParams {
            beta1: ADAM_BETAS.0,
            beta2: ADAM_BETAS.1,
            eps: ADAM_EPS,
            weight_decay: WEIGHT_DECAY,
        },
    )?;
    let load_s = t_load.elapsed().as_secs_f64();

    // One fixed batch: clean latents, the image condition (frame 0 + zeros), text, actions.
    let b = a.batch;
    let f = m.latent_frames();
    let (c, h, w) = (m.out_channels, m.sample_height, m.sample_width);
    let mut src = NoiseSource::seeded(a.seed);
    let f32dev = |shape: &[usize], src: &mut NoiseSource| -> Result<Tensor> {
        Ok(src.draw(
            shape,
            videovla::diffusion::Quantize::None,
            dev,
            "bench input",
        )?)
    };
    let x0 = f32dev(&[b, f, c, h, w], &mut src)?;
    let first = f32dev(&[b, 1, c, h, w], &mut src)?;
    let concat = Tensor::cat(
        &[
            &first,
            &Tensor::zeros((b, f - 1, c, h, w), DType::F32, dev)?,
        ],
        1,
    )?;
    let text = f32dev(&[b, m.max_text_seq_length, m.text_embed_dim], &mut src)?;
    let actions = f32dev(&[b, m.num_action_tokens, m.action_dim], &mut src)?;
    let ids = Tensor::new(vec![ROBOT_ID; b].as_slice(), dev)?;
    let obj = TrainingObjective::from_config(&cfg.diffusion)?;

    // One trainer step (train::step: loss, backward, accumulation, clipping, AdamW) at
    // grad_accum 1 and no clipping, the released step. Returns (loss, [forward + loss,
    // backward, optimizer] seconds).
    let opts = StepOptions {
        lr: LR,
        grad_accum: 1,
        clip: None,
    };
    let mut step = |src: &mut NoiseSource| -> Result<(f64, [f64; 3])> {
        let out = train_step(&mut opt, &opts, |_| {
            let nb = obj.noise(&x0, &actions, src)?;
            let t: Vec<f32> = nb.video_timesteps.iter().map(|&t| t as f32).collect();
            let t = Tensor::new(t.as_slice(), dev)?;
            let mut inp = DitInputs::new(&nb.video, &text, &t);
            inp.image_latents = Some(&concat);
            inp.actions = Some(&nb.actions);
            inp.robot_ids = Some(&ids);
            let sink = a.gradient_checkpointing.then(GradSink::new);
            let out = match &sink {
                Some(sink) => model.forward_checkpointed(&inp, sink)?,
                None => model.forward(&inp)?,
            };
            let action = out
                .action
                .ok_or_else(|| videovla::Error::msg("model has no action head"))?;
            let pred = Prediction {
                video: out.video.to_dtype(DType::F32)?,
                actions: action.to_dtype(DType::F32)?,
            };
            let loss = obj.loss(&nb, &pred, &x0, &actions)?;
            // The parts are not reported: skip their device syncs.
            let mut l = MicroLoss::new(loss.total, f64::NAN, f64::NAN);
            l.sink = sink;
            Ok(l)
        })?;
        match out {
            StepOutcome::Applied(s) => Ok((s.loss, s.phase_s)),
            StepOutcome::NonFinite { what } => anyhow::bail!("bench train step: non-finite {what}"),
        }
    };

    reset_peak_rss(); // this case reports its own peak
    let rss_before = mib(rss_bytes());
    for _ in 0..a.warmup {
        step(&mut src)?;
    }
    let mut times = Vec::with_capacity(a.repeats);
    let mut cpu = Vec::with_capacity(a.repeats);
    let mut losses = Vec::with_capacity(a.repeats);
    let mut phases = Vec::with_capacity(a.repeats);
    for _ in 0..a.repeats {
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let (l, ph) = step(&mut src)?;
        losses.push(l);
        phases.push(ph);
        times.push(t0.elapsed().as_secs_f64());
        cpu.push(cpu_seconds() - c0);
    }
    let peak = mib(peak_rss_bytes());
    let med = median(&times);
    let tokens = m.max_text_seq_length + m.num_video_tokens() + m.num_action_tokens;
    if a.json {
        let line = serde_json::json!({
            "impl": "candle",
            "case": format!("train_b{b}"),
            "batch": b,
            "tokens": tokens,
            "params": n_params,
            "threads": candle_core::utils::get_num_threads(),
            "device": rt.spec.to_string(),
            "dtype": videovla::device::dtype_name(rt.dtype),
            "times_s": times,
            "median_s": med,
            "samples_per_s": b as f64 / med,
            "cpu_s": cpu,
            "losses": losses,
            "forward_s": phases.iter().map(|p| p[0]).collect::<Vec<_>>(),
            "backward_s": phases.iter().map(|p| p[1]).collect::<Vec<_>>(),
            "optimizer_s": phases.iter().map(|p| p[2]).collect::<Vec<_>>(),
            "load_s": load_s,
            "rss_before_mib": rss_before,
            "peak_rss_mib": peak,
        });
        // The bench's result is its stdout (one JSON line).
        println!("{line}");
    } else {
        println!(
            "train step ({} params, batch {b}, {tokens} tokens): median {med:.2} s = {:.3} samples/s \
             (times {times:.2?}, cpu {cpu:.1?} s; forward/backward/AdamW {phases:.2?} s), peak RSS {peak:.0} MiB",
            n_params,
            b as f64 / med
        );
    }
    Ok(())
}

/// A model config, or the `config` of a training recipe (overrides then address the recipe).
fn load_model_config(name: &str, set: &[String]) -> Result<Config> {
    match Config::load(name, set) {
        Ok(c) => Ok(c),
        Err(as_model) => match TrainConfig::load(name, set) {
            Ok(recipe) => Ok(recipe.config),
            Err(as_recipe) => Err(anyhow::anyhow!(
                "config {name} is neither a model config ({as_model}) nor a training recipe ({as_recipe})"
            )),
        },
    }
}
