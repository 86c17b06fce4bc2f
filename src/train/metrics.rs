//! `RUN_DIR/metrics.jsonl`: one JSON object per log step (`"kind": "train"`) and per
//! validation (`"kind": "val"`), appended and flushed as they come; a resumed run first drops
//! the lines past the checkpoint it resumes from, so the file always describes one history.
//! Non-finite values are written as the strings `"NaN"`, `"inf"`, `"-inf"` (JSON has no such
//! numbers) and read back as themselves; `null` (older files) reads as NaN. Also the loops' shared
//! progress bar.

use super::step::StepStats;
use super::tensorboard::{EventWriter, TB_DIR};
use crate::{Error, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// A JSON value standing for an f64.
#[derive(Deserialize)]
#[serde(untagged)]
enum Raw {
    Num(f64),
    Text(String),
    Null,
}

fn non_finite_name(x: f64) -> &'static str {
    if x.is_nan() {
        "NaN"
    } else if x > 0.0 {
        "inf"
    } else {
        "-inf"
    }
}

impl Raw {
    fn value<E: serde::de::Error>(self) -> std::result::Result<f64, E> {
        match self {
            Raw::Num(x) => Ok(x),
            Raw::Null => Ok(f64::NAN),
            Raw::Text(t) => match t.as_str() {
                "NaN" | "nan" => Ok(f64::NAN),
                "inf" | "Infinity" => Ok(f64::INFINITY),
                "-inf" | "-Infinity" => Ok(f64::NEG_INFINITY),
                _ => Err(E::custom(format!(
                    "expected a number, \"NaN\", \"inf\" or \"-inf\", found \"{t}\""
                ))),
            },
        }
    }
}

/// f64 fields that may be non-finite.
pub(crate) mod lossless {
    use super::*;

    pub fn serialize<S: Serializer>(x: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
        if x.is_finite() {
            s.serialize_f64(*x)
        } else {
            s.serialize_str(non_finite_name(*x))
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
        Raw::deserialize(d)?.value()
    }
}

/// `Option<f64>` fields (null is None).
mod lossless_opt {
    use super::*;

    pub fn serialize<S: Serializer>(x: &Option<f64>, s: S) -> std::result::Result<S::Ok, S::Error> {
        match x {
            Some(x) => lossless::serialize(x, s),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> std::result::Result<Option<f64>, D::Error> {
        match Raw::deserialize(d)? {
            Raw::Null => Ok(None),
            r => r.value().map(Some),
        }
    }
}

/// `Option<Vec<f64>>` fields.
mod lossless_vec {
    use super::*;

    #[derive(Serialize)]
    struct Out(#[serde(with = "lossless")] f64);

    pub fn serialize<S: Serializer>(
        x: &Option<Vec<f64>>,
        s: S,
    ) -> std::result::Result<S::Ok, S::Error> {
        match x {
            Some(v) => s.collect_seq(v.iter().map(|x| Out(*x))),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> std::result::Result<Option<Vec<f64>>, D::Error> {
        match Option::<Vec<Raw>>::deserialize(d)? {
            Some(v) => v
                .into_iter()
                .map(Raw::value)
                .collect::<std::result::Result<_, _>>()
                .map(Some),
            None => Ok(None),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    pub kind: String,
    pub step: usize,
    /// Mean over the log interval (optimiser steps that were applied).
    #[serde(with = "lossless")]
    pub loss: f64,
    #[serde(with = "lossless")]
    pub video_loss: f64,
    #[serde(with = "lossless")]
    pub action_loss: f64,
    #[serde(with = "lossless")]
    pub lr: f64,
    /// Global gradient norm before clipping (mean over the interval).
    #[serde(with = "lossless")]
    pub grad_norm: f64,
    #[serde(with = "lossless")]
    pub samples_per_s: f64,
    #[serde(with = "lossless")]
    pub elapsed_s: f64,
    /// Non-finite steps skipped so far.
    pub skipped_steps: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
    pub kind: String,
    pub step: usize,
    #[serde(with = "lossless")]
    pub val_loss: f64,
    #[serde(with = "lossless")]
    pub val_video_loss: f64,
    #[serde(with = "lossless")]
    pub val_action_loss: f64,
    /// Open-loop MSE of the sampled chunk vs the ground truth (unnormalised, real steps); with
    /// `open_loop_samples` > 1, of the mean of the sampled chunks.
    #[serde(default, with = "lossless_opt")]
    pub open_loop_mse: Option<f64>,
    /// Open-loop MSE of the first sampled chunk alone (equal to `open_loop_mse` for 1 sample).
    #[serde(default, with = "lossless_opt")]
    pub open_loop_mse_first_sample: Option<f64>,
    /// Chunks averaged per window for `open_loop_mse`.
    #[serde(default = "one")]
    pub open_loop_samples: usize,
    /// The same for a constant prediction of the training-set mean action.
    #[serde(default, with = "lossless_opt")]
    pub mean_action_mse: Option<f64>,
    /// Per action dimension (open loop, unnormalised).
    #[serde(default, with = "lossless_vec")]
    pub open_loop_mse_per_dim: Option<Vec<f64>>,
    pub windows: usize,
}

fn one() -> usize {
    1
}

/// Sums over the applied steps since the last train record: part of the trainer state, so a
/// resumed run logs the record the uninterrupted run logged.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Interval {
    pub loss: f64,
    pub video_loss: f64,
    pub action_loss: f64,
    pub grad_norm: f64,
    /// Applied steps summed.
    pub steps: usize,
}

impl Interval {
    pub fn add(&mut self, s: &StepStats) {
        self.loss += s.loss;
        self.video_loss += s.video_loss;
        self.action_loss += s.action_loss;
        self.grad_norm += s.grad_norm;
        self.steps += 1;
    }

    /// The record of optimiser step `step` (means over the applied steps; NaN when every step
    /// of the interval was skipped), resetting the sums.
    pub fn take(&mut self, step: usize, lr: f64, skipped_steps: usize) -> TrainRecord {
        let n = if self.steps == 0 {
            f64::NAN
        } else {
            self.steps as f64
        };
        let rec = TrainRecord {
            kind: "train".into(),
            step,
            loss: self.loss / n,
            video_loss: self.video_loss / n,
            action_loss: self.action_loss / n,
            lr,
            grad_norm: self.grad_norm / n,
            samples_per_s: 0.0,
            elapsed_s: 0.0,
            skipped_steps,
        };
        *self = Self::default();
        rec
    }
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
    read_records(path, "train", "val")
}

/// The records of two kinds (`"kind"` of each line) of a `metrics.jsonl`, in file order; other
/// kinds are skipped and a missing file holds none.
pub fn read_records<T: DeserializeOwned, V: DeserializeOwned>(
    path: &Path,
    train_kind: &str,
    val_kind: &str,
) -> Result<(Vec<T>, Vec<V>)> {
    let (mut t, mut v) = (Vec::new(), Vec::new());
    if !path.is_file() {
        return Ok((t, v));
    }
    let bad =
        |i: usize, e: serde_json::Error| Error::msg(format!("{}:{}: {e}", path.display(), i + 1));
    for (i, l) in crate::error::read_to_string(path)?.lines().enumerate() {
        let val: serde_json::Value = serde_json::from_str(l).map_err(|e| bad(i, e))?;
        match val.get("kind").and_then(|k| k.as_str()) {
            Some(k) if k == train_kind => {
                t.push(serde_json::from_value(val).map_err(|e| bad(i, e))?)
            }
            Some(k) if k == val_kind => v.push(serde_json::from_value(val).map_err(|e| bad(i, e))?),
            _ => {}
        }
    }
    Ok((t, v))
}

/// Samples per second over each logging interval.
pub struct Throughput {
    since: std::time::Instant,
    samples: usize,
}

impl Throughput {
    pub fn start() -> Self {
        Self {
            since: std::time::Instant::now(),
            samples: 0,
        }
    }

    pub fn add(&mut self, samples: usize) {
        self.samples += samples;
    }

    /// The rate since the previous call (or the start); the next interval starts now.
    pub fn take_rate(&mut self) -> f64 {
        let rate = self.samples as f64 / self.since.elapsed().as_secs_f64().max(1e-9);
        *self = Self::start();
        rate
    }
}

/// The training loops' progress bar (hidden when `show` is false), at step `pos` of `len`.
pub fn progress_bar(show: bool, len: usize, pos: usize) -> indicatif::ProgressBar {
    let bar = if show {
        indicatif::ProgressBar::new(len as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    bar.set_position(pos as u64);
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    fn val(x: f64) -> ValRecord {
        ValRecord {
            kind: "val".into(),
            step: 3,
            val_loss: x,
            val_video_loss: f64::INFINITY,
            val_action_loss: f64::NEG_INFINITY,
            open_loop_mse: Some(x),
            open_loop_mse_first_sample: None,
            open_loop_samples: 1,
            mean_action_mse: Some(0.5),
            open_loop_mse_per_dim: Some(vec![1.0, x, f64::INFINITY]),
            windows: 2,
        }
    }

    #[test]
    fn non_finite_values_round_trip_through_the_log() {
        let d = tempfile::tempdir().unwrap();
        let log = MetricsLog::open(d.path(), None).unwrap();
        let mut i = Interval::default();
        i.add(&StepStats {
            loss: f64::NAN,
            video_loss: 1.0,
            action_loss: 2.0,
            grad_norm: f64::INFINITY,
            phase_s: [0.0; 3],
        });
        let t = i.take(3, 1e30, 0);
        log.append(&t).unwrap();
        log.append(&val(f64::NAN)).unwrap();
        let text = std::fs::read_to_string(d.path().join("metrics.jsonl")).unwrap();
        assert!(
            text.contains(r#""loss":"NaN""#) && text.contains(r#""val_video_loss":"inf""#),
            "{text}"
        );
        let (tr, vr) = log.read().unwrap();
        assert!(
            tr[0].loss.is_nan() && tr[0].grad_norm == f64::INFINITY,
            "{tr:?}"
        );
        assert_eq!((tr[0].video_loss, tr[0].step), (1.0, 3));
        let v = &vr[0];
        assert!(
            v.val_loss.is_nan() && v.open_loop_mse.unwrap().is_nan(),
            "{v:?}"
        );
        assert_eq!(v.val_action_loss, f64::NEG_INFINITY);
        assert_eq!(v.open_loop_mse_first_sample, None);
        let per = v.open_loop_mse_per_dim.as_ref().unwrap();
        assert!(
            per[0] == 1.0 && per[1].is_nan() && per[2] == f64::INFINITY,
            "{per:?}"
        );
        // Lines written as `null` by older versions still read (as NaN).
        std::fs::write(
            d.path().join("metrics.jsonl"),
            text.replacen("\"NaN\"", "null", 1),
        )
        .unwrap();
        assert!(log.read().unwrap().0[0].loss.is_nan());
    }

    #[test]
    fn interval_means_and_resets() {
        let mut i = Interval::default();
        for l in [1.0, 3.0] {
            i.add(&StepStats {
                loss: l,
                video_loss: l,
                action_loss: 0.0,
                grad_norm: 2.0,
                phase_s: [0.0; 3],
            });
        }
        let r = i.take(2, 0.1, 1);
        assert_eq!((r.loss, r.grad_norm, r.skipped_steps), (2.0, 2.0, 1));
        assert_eq!(i, Interval::default());
        // An interval of skipped steps only has no mean loss (not 0).
        let r = i.take(3, 0.1, 2);
        assert!(r.loss.is_nan() && r.grad_norm.is_nan(), "{r:?}");
    }
}
