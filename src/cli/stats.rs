//! `videovla stats --data DIR --dataset NAME --output norm_stats.json`: action (and, with a
//! registry `proprio` spec, proprio) statistics of a dataset after its OXE standardisation
//! (OpenVLA `dataset_statistics.json` layout). Episodes are read without their camera features:
//! no video is decoded and no image column is read.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use videovla::data::open::open_dataset;
use videovla::data::proprio::ProprioRows;
use videovla::data::registry::Registry;
use videovla::data::rlds::ReadOptions;
use videovla::data::source::Frames;
use videovla::data::stats::{
    compute_proprio_stats, compute_stats, read_norm_stats, write_norm_stats, NormStats,
};
use videovla::data::tfrecord::OnCorrupt;
use videovla::data::transforms::ActionOrder;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum OrderArg {
    /// [xyz, rpy, gripper] (OpenVLA/Octo; default).
    TranslationFirst,
    /// [rpy, xyz, gripper] (the paper's wording).
    RotationFirst,
}

#[derive(Args, Debug)]
pub struct StatsArgs {
    /// Dataset directory: a TFDS version dir, its parent, a data dir holding <name>/<version>,
    /// or a LeRobot root (meta/info.json).
    #[arg(long)]
    pub data: PathBuf,
    /// Registry name or alias (fractal20220817_data, bridge_orig, bridge, lerobot, or yours).
    #[arg(long)]
    pub dataset: String,
    /// Where to write the statistics (merged into an existing file of the same layout).
    #[arg(long, default_value = "norm_stats.json")]
    pub output: PathBuf,
    /// Extra dataset configs (JSON, same shape as the built-in registry).
    #[arg(long)]
    pub registry: Option<PathBuf>,
    /// Order of the 7 action dims: translation-first [xyz, rpy, gripper] (OpenVLA) or
    /// rotation-first [rpy, xyz, gripper] (as the paper writes it).
    #[arg(long, value_enum, default_value = "translation-first")]
    pub action_order: OrderArg,
    /// Skip corrupt TFRecords (logged with shard and offset) instead of failing.
    #[arg(long)]
    pub skip_corrupt: bool,
    /// Only the first N episodes.
    #[arg(long)]
    pub max_episodes: Option<usize>,
}

pub fn run(g: &GlobalOpts, a: StatsArgs) -> Result<()> {
    let registry = Registry::load(a.registry.as_deref())?;
    let opts = ReadOptions {
        verify_crc: true,
        on_corrupt: if a.skip_corrupt {
            OnCorrupt::Skip
        } else {
            OnCorrupt::Fail
        },
    };
    let ds = open_dataset(&a.data, &a.dataset, &registry, opts)?;
    let order = match a.action_order {
        OrderArg::TranslationFirst => ActionOrder::TranslationFirst,
        OrderArg::RotationFirst => ActionOrder::RotationFirst,
    };
    let n = a
        .max_episodes
        .map_or(ds.num_episodes(), |m| m.min(ds.num_episodes()));
    let bar = if g.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(n as u64)
    };
    let mut episodes = Vec::with_capacity(n);
    let mut proprio: Vec<ProprioRows> = Vec::new();
    for i in 0..n {
        let (raw, std) = ds.episode_with(i, Frames::None)?;
        if let Some(rows) = ds.proprio(i, &raw, &std)? {
            if let Some(first) = proprio.first().map(|r| r.dim) {
                anyhow::ensure!(
                    rows.dim == first,
                    "dataset `{}` episode {i}: proprio has {} dims per step, episode 0 has {first}",
                    ds.name,
                    rows.dim
                );
            }
            proprio.push(rows);
        }
        episodes.push(
            std.actions
                .into_iter()
                .map(|mut x| {
                    order.apply(&mut x);
                    x
                })
                .collect::<Vec<_>>(),
        );
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut st = compute_stats(&episodes, order)?;
    if ds.config.proprio.is_some() {
        st.proprio =
            Some(compute_proprio_stats(&proprio).with_context(|| format!("{}: proprio", ds.name))?);
    }
    let mut all: NormStats = if a.output.is_file() {
        read_norm_stats(&a.output)?
    } else {
        NormStats::new()
    };
    tracing::info!(
        "{}: {} trajectories, {} transitions, proprio {} -> {}",
        ds.name,
        st.num_trajectories,
        st.num_transitions,
        st.proprio
            .as_ref()
            .map_or("none".to_string(), |p| format!("{} dims", p.mean.len())),
        a.output.display()
    );
    all.insert(ds.name.clone(), st);
    write_norm_stats(&a.output, &all)?;
    Ok(())
}
