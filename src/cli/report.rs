//! `videovla report EVAL_DIR`: one static HTML page for a closed-loop evaluation
//! (`videovla::eval::report`): success table with intervals and baselines, success chart, and
//! per episode the observation, the imagined future and the executed rollout.

use super::GlobalOpts;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::eval::report::{read_results, write_report, Column};

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// The evaluation directory (results.json, videos/, and imagined/ and observations/ if made).
    pub eval_dir: PathBuf,
    /// The page to write (default: EVAL_DIR/report.html); media are linked by relative path.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Another evaluation shown beside the policy in the table, as NAME=DIR (repeatable),
    /// e.g. `--baseline expert=eval-expert --baseline mean=eval-mean`.
    #[arg(long, value_name = "NAME=DIR")]
    pub baseline: Vec<String>,
}

pub fn run(_g: &GlobalOpts, a: ReportArgs) -> Result<()> {
    let mut baselines = Vec::new();
    for b in &a.baseline {
        let Some((name, dir)) = b
            .split_once('=')
            .filter(|(n, d)| !n.is_empty() && !d.is_empty())
        else {
            bail!("--baseline expects NAME=DIR (e.g. expert=eval-expert), found `{b}`");
        };
        let results =
            read_results(dir.as_ref()).with_context(|| format!("reading the baseline `{name}`"))?;
        baselines.push(Column {
            name: name.to_string(),
            results,
        });
    }
    let page = a
        .output
        .clone()
        .unwrap_or_else(|| a.eval_dir.join("report.html"));
    let s = write_report(&a.eval_dir, &page, baselines)
        .with_context(|| format!("writing the report of {}", a.eval_dir.display()))?;
    for m in &s.missing {
        tracing::warn!("named by results.json but missing: {}", m.display());
    }
    println!(
        "{} ({} episodes, {} videos; chart {})",
        s.page.display(),
        s.episodes,
        s.videos,
        s.chart.display()
    );
    Ok(())
}
