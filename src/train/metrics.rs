//! `RUN_DIR/metrics.jsonl`: one JSON object per log step (`"kind": "train"`) and per
//! validation (`"kind": "val"`), appended and flushed as they come; a resumed run first drops
//! the lines past the checkpoint it resumes from, so the file always describes one history.

use super::tensorboard::{EventWriter, TB_DIR};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    pub kind: String,
    pub step: usize,
    /// Mean over the log interval (optimiser steps that were applied).
    pub loss: f64,
    pub video_loss: f64,
    pub action_loss: f64,
    pub lr: f64,
    /// Global gradient norm before clipping (mean over the interval).
    pub grad_norm: f64,
    pub samples_per_s: f64,
    pub elapsed_s: f64,
    /// Non-finite steps skipped so far.
    pub skipped_steps: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
    pub kind: String,
    pub step: usize,
    pub val_loss: f64,
    pub val_video_loss: f64,
    pub val_action_loss: f64,
    /// Open-loop MSE of the sampled chunk vs the ground truth (unnormalised, real steps); with
    /// `open_loop_samples` > 1, of the mean of the sampled chunks.
    pub open_loop_mse: Option<f64>,
    /// Open-loop MSE of the first sampled chunk alone (equal to `open_loop_mse` for 1 sample).
    #[serde(default)]
    pub open_loop_mse_first_sample: Option<f64>,
    /// Chunks averaged per window for `open_loop_mse`.
    #[serde(default = "one")]
    pub open_loop_samples: usize,
    /// The same for a constant prediction of the training-set mean action.
    pub mean_action_mse: Option<f64>,
    /// Per action dimension (open loop, unnormalised).
    pub open_loop_mse_per_dim: Option<Vec<f64>>,
    pub windows: usize,
}

fn one() -> usize {
    1
}

pub struct MetricsLog {
    path: PathBuf,
    /// The same records as TensorBoard scalars (`RUN_DIR/tb/`).
    tb: Mutex<EventWriter>,
}

impl MetricsLog {
    /// Opens `RUN_DIR/metrics.jsonl`; with `resume_step`, lines with a step past it are dropped.
    pub fn open(run_dir: &Path, resume_step: Option<usize>) -> Result<Self> {
        let path = run_dir.join("metrics.jsonl");
        if let (Some(s), true) = (resume_step, path.is_file()) {
            let text = crate::error::read_to_string(&path)?;
            let kept: Vec<&str> = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|x| x.as_u64()))
                        .is_some_and(|st| st as usize <= s)
                })
                .collect();
            let mut body = kept.join("\n");
            if !body.is_empty() {
                body.push('\n');
            }
            crate::util::fs::write_atomic(&path, body.as_bytes())?;
        } else if resume_step.is_none() && path.is_file() {
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        }
        let tb = EventWriter::create(&run_dir.join(TB_DIR), resume_step.map(|s| s as u64))?;
        Ok(Self {
            path,
            tb: Mutex::new(tb),
        })
    }

    pub fn append<T: Serialize>(&self, rec: &T) -> Result<()> {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .map_err(|e| Error::io(&self.path, e))?;
        let line = serde_json::to_string(rec).map_err(|e| Error::msg(e.to_string()))?;
        writeln!(f, "{line}").map_err(|e| Error::io(&self.path, e))?;
        let value = serde_json::to_value(rec).map_err(|e| Error::msg(e.to_string()))?;
        let kind = value
            .get("kind")
            .and_then(|k| k.as_str())
            .unwrap_or("metrics");
        let mut tb = self.tb.lock().unwrap_or_else(|p| p.into_inner());
        tb.record(kind, &value)
    }

    /// An image at `step` in the TensorBoard events (e.g. imagined vs real frames at validation).
    pub fn image(&self, tag: &str, step: usize, img: &image::RgbImage) -> Result<()> {
        let mut tb = self.tb.lock().unwrap_or_else(|p| p.into_inner());
        tb.image(tag, step as u64, img)?;
        tb.flush()
    }

    /// Every record so far (train, val), for the plot.
    pub fn read(&self) -> Result<(Vec<TrainRecord>, Vec<ValRecord>)> {
        read_metrics(&self.path)
    }
}

/// Parses a `metrics.jsonl`.
pub fn read_metrics(path: &Path) -> Result<(Vec<TrainRecord>, Vec<ValRecord>)> {
    let mut t = Vec::new();
    let mut v = Vec::new();
    if !path.is_file() {
        return Ok((t, v));
    }
    for (i, l) in crate::error::read_to_string(path)?.lines().enumerate() {
        let val: serde_json::Value = serde_json::from_str(l)
            .map_err(|e| Error::msg(format!("{}:{}: {e}", path.display(), i + 1)))?;
        match val.get("kind").and_then(|k| k.as_str()) {
            Some("train") => t.push(
                serde_json::from_value(val)
                    .map_err(|e| Error::msg(format!("{}:{}: {e}", path.display(), i + 1)))?,
            ),
            Some("val") => v.push(
                serde_json::from_value(val)
                    .map_err(|e| Error::msg(format!("{}:{}: {e}", path.display(), i + 1)))?,
            ),
            _ => {}
        }
    }
    Ok((t, v))
}
