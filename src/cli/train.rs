//! `videovla train --config RECIPE [--set k=v ...] [--run-dir DIR] [--resume RUN_DIR]`; one
//! rank of a multi-GPU job when `RANK`, `WORLD_SIZE` and `LOCAL_RANK` are set (`--rendezvous`).

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Duration;
use videovla::device::DeviceSpec;
use videovla::train::dist::{self, DistConfig};
use videovla::train::{train_on, TrainConfig, TrainOptions};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Training recipe: a built-in name (demo, oxe-pretrain, finetune) or a JSON file.
    #[arg(long, short = 'c', required_unless_present = "resume")]
    pub config: Option<String>,
    #[command(flatten)]
    pub overrides: super::SetOpts,
    /// Run directory for checkpoints (step-N/, latest), metrics.jsonl and loss.png
    /// (default: runs/<recipe name>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its `latest` checkpoint, bit for bit (`--set`
    /// then applies to the saved recipe; changing more than max_steps breaks bit-exact
    /// continuation).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "run_dir")]
    pub resume: Option<PathBuf>,
    /// Print the resolved recipe as JSON and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Multi-GPU runs (one process per GPU, with torchrun's RANK, WORLD_SIZE and LOCAL_RANK
    /// set): a file every rank can read, where rank 0 publishes the NCCL id. It must not
    /// exist when rank 0 starts; rank 0 removes it once all ranks joined.
    #[arg(long, value_name = "FILE", env = "VIDEOVLA_RENDEZVOUS")]
    pub rendezvous: Option<PathBuf>,
    /// Seconds a rank above 0 waits for the rendezvous file.
    #[arg(long, value_name = "SECS", default_value_t = 600)]
    pub rendezvous_timeout: u64,
}

pub fn run(g: &GlobalOpts, a: TrainArgs) -> Result<()> {
    let (recipe, run_dir, resume) = match &a.resume {
        Some(dir) => {
            let latest = videovla::train::checkpoint::latest(dir)?
                .with_context(|| format!("--resume {}: no `latest` checkpoint", dir.display()))?;
            let st = videovla::train::checkpoint::read_state(&latest)?;
            (st.recipe, dir.clone(), true)
        }
        None => {
            let name = a.config.as_deref().expect("clap: required");
            let r = TrainConfig::load(name, &a.overrides.set)
                .with_context(|| format!("loading recipe `{name}`"))?;
            let dir = a.run_dir.clone().unwrap_or_else(|| {
                PathBuf::from("runs").join(r.name.clone().unwrap_or_else(|| "run".into()))
            });
            (r, dir, false)
        }
    };
    if a.print_config {
        println!("{}", recipe.to_json_pretty());
        return Ok(());
    }
    let overrides = if resume {
        a.overrides.set.clone()
    } else {
        vec![]
    };
    let job = DistConfig::from_env()?;
    let (device, ranks) = match job {
        None => (g.runtime()?.device, None),
        Some(j) => {
            dist::require_nccl(&j)?;
            let file = a.rendezvous.as_deref().with_context(|| {
                format!(
                    "RANK={} WORLD_SIZE={}: a multi-GPU run needs --rendezvous FILE (or \
                     VIDEOVLA_RENDEZVOUS), a path every rank can read",
                    j.rank, j.world_size
                )
            })?;
            let device = rank_device(g, &j)?;
            let timeout = Duration::from_secs(a.rendezvous_timeout);
            let ranks = dist::connect(&j, &device, file, timeout)?;
            (device, Some(ranks))
        }
    };
    let t0 = std::time::Instant::now();
    let s = train_on(
        recipe,
        &overrides,
        &TrainOptions {
            run_dir: run_dir.clone(),
            resume,
            device,
            progress: !g.quiet,
            fault: None,
        },
        ranks.as_deref(),
    )
    .with_context(|| format!("training into {}", run_dir.display()))?;
    if let Some(j) = job.filter(|j| j.rank > 0) {
        println!(
            "rank {} of {}: trained {} steps in {:.1} s (rank 0 reports and writes the run)",
            j.rank,
            j.world_size,
            s.steps,
            t0.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    println!(
        "trained {} steps in {:.1} s ({} trainable / {} frozen DiT parameters, {} non-finite steps skipped)",
        s.steps,
        t0.elapsed().as_secs_f64(),
        s.trainable_params,
        s.frozen_params,
        s.skipped_nonfinite
    );
    if s.windows_undecoded > 0 {
        println!(
            "{} windows drawn without decoding their frames (latents memoised)",
            s.windows_undecoded
        );
    }
    if let Some(l) = s.last_loss {
        println!("last train loss {l:.5}");
    }
    if let Some(v) = &s.last_val {
        println!(
            "validation at step {}: loss {:.5} (video {:.5}, action {:.5})",
            v.step, v.val_loss, v.val_video_loss, v.val_action_loss
        );
        if let (Some(m), Some(b)) = (v.open_loop_mse, v.mean_action_mse) {
            println!(
                "open-loop action MSE (unnormalised, {} held-out windows): {m:.6} vs mean-action baseline {b:.6} ({:.1}% of the baseline)",
                v.windows,
                100.0 * m / b.max(1e-12)
            );
        }
    }
    println!("checkpoint: {}", s.checkpoint.display());
    println!("metrics: {}", run_dir.join("metrics.jsonl").display());
    println!("plot: {}", run_dir.join("loss.png").display());
    Ok(())
}

/// A rank's device: `cuda:LOCAL_RANK` unless `--device` names a GPU (NCCL runs on CUDA only).
fn rank_device(g: &GlobalOpts, j: &DistConfig) -> Result<candle_core::Device> {
    let spec: DeviceSpec = g.device.parse()?;
    let spec = match spec {
        DeviceSpec::Cpu => DeviceSpec::Cuda(j.local_rank),
        // Bare `cuda` (= cuda:0) means "this rank's GPU"; `cuda:N` is taken as given.
        DeviceSpec::Cuda(_) if !g.device.contains(':') => DeviceSpec::Cuda(j.local_rank),
        s => s,
    };
    Ok(spec.open()?)
}
