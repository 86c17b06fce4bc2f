//! A dataset opened through the registry: raw episodes from RLDS or LeRobot, standardised by
//! the dataset's transform.

use super::lerobot::LeRobotDataset;
use super::registry::{DataFormat, DatasetConfig, Registry};
use super::rlds::{Episode, ReadOptions, RldsDataset};
use super::transforms::{standardize, StdEpisode, TransformSpec};
use crate::Result;
use std::path::Path;

pub enum Source {
    Rlds(RldsDataset),
    Lerobot(LeRobotDataset),
}

/// A dataset with its registry entry resolved.
pub struct OpenedDataset {
    /// Registry name (aliases resolved).
    pub name: String,
    pub config: DatasetConfig,
    pub transform: TransformSpec,
    pub source: Source,
    /// Control rate in Hz (registry value, else the dataset's own).
    pub fps: Option<f64>,
}

impl OpenedDataset {
    /// Opens `dir` as dataset `name` of `registry`.
    pub fn open(dir: &Path, name: &str, registry: &Registry, opts: ReadOptions) -> Result<Self> {
        let (key, cfg) = registry.get(name)?;
        let transform = cfg.transform_spec()?;
        let (source, own_fps) = match cfg.format {
            DataFormat::Rlds => {
                // A data dir may hold the dataset under its name or an alias (bridge_dataset).
                let sub = std::iter::once(key)
                    .chain(cfg.aliases.iter().map(String::as_str))
                    .find(|n| dir.join(n).is_dir())
                    .unwrap_or(key);
                (
                    Source::Rlds(RldsDataset::open(dir, Some(sub), &cfg.split, opts)?),
                    None,
                )
            }
            DataFormat::Lerobot => {
                let d = LeRobotDataset::open(dir)?;
                let fps = Some(d.info.fps);
                (Source::Lerobot(d), fps)
            }
        };
        Ok(Self {
            name: key.to_string(),
            fps: cfg.fps.or(own_fps),
            config: cfg.clone(),
            transform,
            source,
        })
    }

    pub fn num_episodes(&self) -> usize {
        match &self.source {
            Source::Rlds(d) => d.num_episodes(),
            Source::Lerobot(d) => d.num_episodes(),
        }
    }

    pub fn raw_episode(&self, i: usize) -> Result<Episode> {
        match &self.source {
            Source::Rlds(d) => d.episode(i),
            Source::Lerobot(d) => d.episode(i, &self.config.instruction_key),
        }
    }

    /// Raw episode `i` and its standardised actions.
    pub fn episode(&self, i: usize) -> Result<(Episode, StdEpisode)> {
        let raw = self.raw_episode(i)?;
        let std = standardize(&raw, &self.transform)
            .map_err(|e| crate::Error::msg(format!("{} episode {i}: {e}", self.name)))?;
        Ok((raw, std))
    }
}
