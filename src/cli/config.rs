//! `videovla config`: resolve and validate a config, print it as JSON.

use super::{ConfigOpts, GlobalOpts};
use anyhow::{Context, Result};
use clap::Args;

#[derive(Args, Debug)]
pub struct ConfigArgs {
    #[command(flatten)]
    pub config: ConfigOpts,
    /// Also write the resolved config to this file.
    #[arg(long, short = 'o')]
    pub output: Option<std::path::PathBuf>,
}

pub fn run(_g: &GlobalOpts, a: ConfigArgs) -> Result<()> {
    let cfg = a.config.load()?;
    let json = cfg.to_json_pretty();
    if let Some(out) = &a.output {
        std::fs::write(out, format!("{json}\n"))
            .with_context(|| format!("writing {}", out.display()))?;
    }
    println!("{json}");
    Ok(())
}
