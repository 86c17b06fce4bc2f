//! A dataset opened through the registry: raw episodes from RLDS or LeRobot, standardised by
//! the dataset's transform, and their proprio rows.
//!
//! Reads choose which camera features come along ([`Frames`]): training windows need only the
//! registry's `image_key` (a LeRobot episode then decodes that one video, not every camera),
//! statistics and instruction scans need none (no video decoded, no image column read).

use super::lerobot::{FrameSelect, LeRobotDataset};
use super::proprio::ProprioRows;
use super::registry::{DataFormat, DatasetConfig, Registry};
use super::rlds::{Episode, ReadOptions, RldsDataset, Values};
use super::transforms::{standardize, StdEpisode, TransformSpec};
use crate::Result;
use std::path::Path;

/// Which image/video features an episode read keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frames {
    /// Numeric and text keys only: nothing decoded (RLDS image bytes are dropped after parsing).
    None,
    /// Only the registry's `image_key` (what [`super::window::make_windows`] reads).
    Primary,
    /// Every camera.
    All,
}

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

    /// Raw episode `i` with the camera features `frames` selects.
    pub fn raw_episode_with(&self, i: usize, frames: Frames) -> Result<Episode> {
        let key = self.config.image_key.as_str();
        match &self.source {
            Source::Rlds(d) => {
                // TFRecord examples are parsed whole; images stay encoded bytes, so dropping
                // the unselected ones only saves memory (episode caches, worker buffers).
                let mut ep = d.episode(i)?;
                if frames != Frames::All {
                    ep.steps.retain(|k, v| {
                        !matches!(v, Values::Images(_)) || (frames == Frames::Primary && k == key)
                    });
                }
                Ok(ep)
            }
            Source::Lerobot(d) => {
                let sel = match frames {
                    Frames::None => FrameSelect::None,
                    Frames::Primary => FrameSelect::Only(key),
                    Frames::All => FrameSelect::All,
                };
                d.episode_with(i, &self.config.instruction_key, sel)
            }
        }
    }

    /// Raw episode `i` (primary camera only) and its standardised actions.
    pub fn episode(&self, i: usize) -> Result<(Episode, StdEpisode)> {
        self.episode_with(i, Frames::Primary)
    }

    /// [`episode`](Self::episode) with the camera features `frames` selects.
    pub fn episode_with(&self, i: usize, frames: Frames) -> Result<(Episode, StdEpisode)> {
        let raw = self.raw_episode_with(i, frames)?;
        let std = standardize(&raw, &self.transform)
            .map_err(|e| crate::Error::msg(format!("{} episode {i}: {e}", self.name)))?;
        Ok((raw, std))
    }

    /// The proprio rows of episode `i` (one per standardised action: at `std.source_steps`),
    /// or `None` when the registry entry has no `proprio` spec. Errors name the dataset and
    /// the episode.
    pub fn proprio(
        &self,
        i: usize,
        raw: &Episode,
        std: &StdEpisode,
    ) -> Result<Option<ProprioRows>> {
        let Some(spec) = &self.config.proprio else {
            return Ok(None);
        };
        spec.rows(raw, &std.source_steps).map(Some).map_err(|e| {
            crate::Error::msg(format!(
                "dataset `{}` episode {i}: {e} (registry `proprio`: {}; remove the field from \
                 the dataset's registry entry for no proprio statistics)",
                self.name,
                serde_json::to_string(spec).unwrap_or_default()
            ))
        })
    }
}
