//! `videovla train-vae --config RECIPE [--set k=v ...] [--run-dir DIR] [--resume RUN_DIR]`.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::train::vae::checkpoint::read_state;
use videovla::train::vae::{train_vae, VaeTrainConfig, VaeTrainOptions};

#[derive(Args, Debug)]
pub struct TrainVaeArgs {
    /// VAE training recipe: a built-in name (demo-vae) or a JSON file.
    #[arg(long, short = 'c', required_unless_present = "resume")]
    pub config: Option<String>,
    #[command(flatten)]
    pub overrides: super::SetOpts,
    /// Run directory for checkpoints (step-N/vae, latest), metrics.jsonl, loss.png and psnr.png
    /// (default: runs/<recipe name>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its `latest` checkpoint, bit for bit (`--set`
    /// then applies to the saved recipe).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "run_dir")]
    pub resume: Option<PathBuf>,
    /// Print the resolved recipe as JSON and exit.
    #[arg(long)]
    pub print_config: bool,
}

pub fn run(g: &GlobalOpts, a: TrainVaeArgs) -> Result<()> {
    let rt = g.runtime()?;
    let (recipe, run_dir, resume) = match &a.resume {
        Some(dir) => {
            let latest = videovla::train::checkpoint::latest(dir)?
                .with_context(|| format!("--resume {}: no `latest` checkpoint", dir.display()))?;
            (read_state(&latest)?.recipe, dir.clone(), true)
        }
        None => {
            let name = a.config.as_deref().expect("clap: required");
            let r = VaeTrainConfig::load(name, &a.overrides.set)
                .with_context(|| format!("loading VAE recipe `{name}`"))?;
            let dir = a.run_dir.clone().unwrap_or_else(|| {
                PathBuf::from("runs").join(r.name.clone().unwrap_or_else(|| "vae".into()))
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
    let s = train_vae(
        recipe,
        &overrides,
        &VaeTrainOptions {
            run_dir: run_dir.clone(),
            resume,
            device: rt.device.clone(),
            progress: !g.quiet,
            fault: None,
        },
    )
    .with_context(|| format!("training the VAE into {}", run_dir.display()))?;
    println!(
        "trained {} steps in {:.1} s ({:.3} steps/s; {} trainable / {} frozen VAE parameters, {} non-finite steps skipped)",
        s.steps,
        s.wall_s,
        s.steps_per_s,
        s.trainable_params,
        s.frozen_params,
        s.skipped_nonfinite
    );
    if let Some(l) = s.last_loss {
        println!("last train loss {l:.5}");
    }
    if let Some(v) = &s.first_val {
        println!(
            "held-out PSNR before training: {:.2} dB ({} clips, {} frames)",
            v.psnr, v.clips, v.frames
        );
    }
    if let Some(v) = &s.last_val {
        println!(
            "held-out PSNR at step {}: {:.2} dB ({} clips, {} frames); latent std {:.4} (scaling_factor {:.4} gives unit variance)",
            v.step,
            v.psnr,
            v.clips,
            v.frames,
            v.latent_std,
            1.0 / v.latent_std.max(1e-12)
        );
    }
    println!("vae: {}", s.vae_dir.display());
    println!("metrics: {}", run_dir.join("metrics.jsonl").display());
    println!(
        "plots: {} {}",
        run_dir.join("loss.png").display(),
        run_dir.join("psnr.png").display()
    );
    Ok(())
}
