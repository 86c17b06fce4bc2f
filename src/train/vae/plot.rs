//! The VAE run's `metrics.jsonl` train records (`"kind": "vae_train"`) and its charts:
//! `loss.png` (train / held-out losses) and `psnr.png` (held-out reconstruction PSNR).

use super::eval::VaeValRecord;
use crate::train::metrics::{lossless, read_records, TrainRecord};
use crate::video::chart::{self, Series, COLORS};
use crate::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VaeTrainRecord {
    pub kind: String,
    pub step: usize,
    /// Means over the log interval (applied steps).
    #[serde(with = "lossless")]
    pub loss: f64,
    #[serde(with = "lossless")]
    pub recon_loss: f64,
    #[serde(with = "lossless")]
    pub kl: f64,
    #[serde(with = "lossless")]
    pub lr: f64,
    #[serde(with = "lossless")]
    pub grad_norm: f64,
    #[serde(with = "lossless")]
    pub clips_per_s: f64,
    #[serde(with = "lossless")]
    pub elapsed_s: f64,
    pub skipped_steps: usize,
}

impl VaeTrainRecord {
    /// From the shared interval's record (reconstruction in its video slot, KL in its action
    /// slot).
    pub fn from_interval(r: &TrainRecord) -> Self {
        Self {
            kind: "vae_train".into(),
            step: r.step,
            loss: r.loss,
            recon_loss: r.video_loss,
            kl: r.action_loss,
            lr: r.lr,
            grad_norm: r.grad_norm,
            clips_per_s: r.samples_per_s,
            elapsed_s: r.elapsed_s,
            skipped_steps: r.skipped_steps,
        }
    }
}

/// The VAE records of a `metrics.jsonl`.
pub fn read_vae_metrics(path: &Path) -> Result<(Vec<VaeTrainRecord>, Vec<VaeValRecord>)> {
    read_records(path, "vae_train", "vae_val")
}

/// `RUN_DIR/loss.png` and `RUN_DIR/psnr.png` from the run's `metrics.jsonl`.
pub fn write_vae_plots(run_dir: &Path, name: &str) -> Result<()> {
    let (t, v) = read_vae_metrics(&run_dir.join("metrics.jsonl"))?;
    let tr = |f: fn(&VaeTrainRecord) -> f64| t.iter().map(|r| (r.step as f64, f(r))).collect();
    let va = |f: fn(&VaeValRecord) -> f64| v.iter().map(|r| (r.step as f64, f(r))).collect();
    let losses = [
        Series {
            label: "train total",
            points: tr(|r| r.loss),
            color: COLORS[0],
        },
        Series {
            label: "train recon",
            points: tr(|r| r.recon_loss),
            color: COLORS[1],
        },
        Series {
            label: "train KL",
            points: tr(|r| r.kl),
            color: COLORS[2],
        },
        Series {
            label: "held-out recon",
            points: va(|r| r.val_recon_loss),
            color: COLORS[3],
        },
    ];
    let title = format!("videovla train-vae: {name}");
    chart::write(&run_dir.join("loss.png"), &title, "optimizer step", &losses)?;
    let psnr = [Series {
        label: "held-out PSNR (dB)",
        points: va(|r| r.psnr),
        color: COLORS[4],
    }];
    chart::write(&run_dir.join("psnr.png"), &title, "optimizer step", &psnr)
}
