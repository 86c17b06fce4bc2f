//! `videovla stats --data DIR --dataset NAME --output norm_stats.json`: action (and, with a
//! registry `proprio` spec, proprio) statistics of a dataset after its OXE standardisation
//! (OpenVLA `dataset_statistics.json` layout). Episodes are read without their camera features:
//! no video is decoded and no image column is read.

use super::GlobalOpts;
use anyhow::Result;
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use videovla::data::open::open_dataset;
use videovla::data::registry::Registry;
use videovla::data::rlds::ReadOptions;
use videovla::data::stats::{
    dataset_stats, read_norm_stats, write_norm_stats, NormStats, ProprioPolicy,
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
    /// Skip corrupt records (bad TFRecord framing or CRC, undecodable protobuf or parquet;
    /// logged with file and offset) instead of failing.
    #[arg(long)]
    pub skip_corrupt: bool,
    /// Only the first N episodes.
    #[arg(long)]
    pub max_episodes: Option<usize>,
}

pub fn run(g: &GlobalOpts, a: StatsArgs) -> Result<()> {
    anyhow::ensure!(
        !a.output.is_dir(),
        "--output {} is a directory; name the file to write, e.g. {}",
        a.output.display(),
        a.output.join("norm_stats.json").display()
    );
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
    let st = dataset_stats(
        &ds,
        0..n,
        order,
        ProprioPolicy::Fail,
        a.skip_corrupt,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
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
