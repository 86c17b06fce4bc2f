//! `videovla schedule`: print a sampler's per-step table (timesteps, ᾱ, CFG scales,
//! coefficients) so it can be compared with any reference implementation.

use super::{ConfigOpts, GlobalOpts};
use anyhow::{Context, Result};
use clap::Args;
use videovla::diffusion::build_sampler;

#[derive(Args, Debug)]
pub struct ScheduleArgs {
    #[command(flatten)]
    pub config: ConfigOpts,
    #[command(flatten)]
    pub sampler: super::policy_opts::SamplerOpts,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(_g: &GlobalOpts, a: ScheduleArgs) -> Result<()> {
    let cfg = a.config.load()?;
    let o = a.sampler.overrides()?;
    let sampler = build_sampler(&cfg.diffusion, &o).context("building the sampler")?;
    let plan = sampler.plan()?;
    let g = sampler.guidance();
    if a.json {
        let doc = serde_json::json!({
            "sampler": plan.sampler,
            "steps": plan.steps.len(),
            "cfg": g.mode,
            "cfg_scale": g.scale,
            "cfg_exp": g.exp,
            "timesteps": plan.steps.iter().map(|s| s.timestep).collect::<Vec<_>>(),
            "alphas_cumprod": plan.steps.iter().map(|s| s.alpha_cumprod).collect::<Vec<_>>(),
            "cfg_scales": plan.steps.iter().map(|s| s.cfg_scale).collect::<Vec<_>>(),
            "coefficients": plan.steps.iter().map(|s| &s.coefficients).collect::<Vec<_>>(),
            "draws_per_step": plan.draws_per_step,
        });
        println!("{}", serde_json::to_string(&doc)?);
        return Ok(());
    }
    println!(
        "{} | {} steps | cfg {} (scale {}, exp {})",
        plan.sampler,
        plan.steps.len(),
        g.mode,
        g.scale,
        g.exp
    );
    println!(
        "{:>4} {:>5} {:>14} {:>10}  coefficients",
        "i", "t", "alpha_cumprod", "cfg"
    );
    for (i, s) in plan.steps.iter().enumerate() {
        let c: Vec<String> = s
            .coefficients
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        println!(
            "{i:>4} {:>5} {:>14.8} {:>10.6}  {}",
            s.timestep,
            s.alpha_cumprod,
            s.cfg_scale,
            c.join(" ")
        );
    }
    Ok(())
}
