//! `RUN_DIR/loss.png`: the run's training and validation curves from its `metrics.jsonl`
//! (drawn by `video::chart`).

use super::metrics::{MetricsLog, TrainRecord, ValRecord};
use crate::video::chart::{self, Series, COLORS};
use crate::Result;
use std::path::Path;

/// `RUN_DIR/loss.png` from the run's `metrics.jsonl`.
pub fn write_run_plot(run_dir: &Path, log: &MetricsLog, name: &str) -> Result<()> {
    let (t, v) = log.read()?;
    let train = |f: fn(&TrainRecord) -> f64| t.iter().map(|r| (r.step as f64, f(r))).collect();
    let val = |f: fn(&ValRecord) -> Option<f64>| {
        v.iter()
            .filter_map(|r| f(r).map(|m| (r.step as f64, m)))
            .collect()
    };
    let series = [
        Series {
            label: "train total",
            points: train(|r| r.loss),
            color: COLORS[0],
        },
        Series {
            label: "train video",
            points: train(|r| r.video_loss),
            color: COLORS[1],
        },
        Series {
            label: "train action",
            points: train(|r| r.action_loss),
            color: COLORS[2],
        },
        Series {
            label: "val total",
            points: val(|r| Some(r.val_loss)),
            color: COLORS[3],
        },
        Series {
            label: "open-loop MSE",
            points: val(|r| r.open_loop_mse),
            color: COLORS[4],
        },
        Series {
            label: "mean-act MSE",
            points: val(|r| r.mean_action_mse),
            color: COLORS[5],
        },
    ];
    chart::write(
        &run_dir.join("loss.png"),
        &format!("videovla train: {name}"),
        "optimizer step",
        &series,
    )
}
