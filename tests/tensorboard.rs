//! TensorBoard event files read back by TensorBoard itself (`EventAccumulator` of the
//! `tensorboard` package in `VIDEOVLA_TEST_PYTHON`, the CI venv): every scalar of
//! `metrics.jsonl` with its step and value, the validation image, and a resumed run's events past
//! its checkpoint discarded. Without the python the test says so and passes, except under `CI`.

use std::path::{Path, PathBuf};
use std::process::Command;
use videovla::train::metrics::{MetricsLog, TrainRecord, ValRecord};

fn python() -> Option<PathBuf> {
    match std::env::var_os("VIDEOVLA_TEST_PYTHON") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            assert!(
                std::env::var_os("CI").is_none(),
                "VIDEOVLA_TEST_PYTHON (a python with tensorboard) is required under CI; .ci/run sets it"
            );
            eprintln!("VIDEOVLA_TEST_PYTHON not set: skipping the TensorBoard read-back");
            None
        }
    }
}

/// What TensorBoard sees in `dir`: {tag: [[step, value], ...]} and {image tag: [[step, w, h]]}.
fn read_back(py: &Path, dir: &Path) -> serde_json::Value {
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "images": 0})
acc.Reload()
tags = acc.Tags()
print(json.dumps({
    "scalars": {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in tags["scalars"]},
    "images": {t: [[e.step, e.width, e.height] for e in acc.Images(t)] for t in tags["images"]},
}))
"#;
    let out = Command::new(py)
        .args(["-c", script])
        .arg(dir)
        .output()
        .expect("runs python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn train(step: usize, loss: f64) -> TrainRecord {
    TrainRecord {
        kind: "train".into(),
        step,
        loss,
        video_loss: loss * 0.75,
        action_loss: loss * 0.25,
        lr: 1e-4 * step as f64,
        grad_norm: 2.0 + step as f64,
        samples_per_s: 3.5,
        elapsed_s: step as f64,
        skipped_steps: 0,
    }
}

fn val(step: usize) -> ValRecord {
    ValRecord {
        kind: "val".into(),
        step,
        val_loss: 0.5,
        val_video_loss: 0.375,
        val_action_loss: 0.125,
        open_loop_mse: Some(0.0625),
        open_loop_mse_first_sample: Some(0.0625),
        open_loop_samples: 1,
        mean_action_mse: Some(0.25),
        open_loop_mse_per_dim: Some(vec![0.5, 0.25, 0.125, 1.0, 2.0, 4.0, 8.0]),
        windows: 3,
    }
}

fn points(v: &serde_json::Value, tag: &str) -> Vec<(u64, f64)> {
    v["scalars"][tag]
        .as_array()
        .unwrap_or_else(|| panic!("no scalar {tag} in {v}"))
        .iter()
        .map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap()))
        .collect()
}

#[test]
fn every_metrics_scalar_reads_back_and_a_resume_drops_the_abandoned_steps() {
    let Some(py) = python() else { return };
    let run = tempfile::tempdir().unwrap();
    let log = MetricsLog::open(run.path(), None).unwrap();
    for s in [10, 20, 30, 40] {
        log.append(&train(s, 1.0 / s as f64)).unwrap();
    }
    log.append(&val(20)).unwrap();
    let strip = image::RgbImage::from_fn(48, 16, |x, _| image::Rgb([x as u8 * 5, 0, 0]));
    log.image("val/imagined_vs_real", 20, &strip).unwrap();
    drop(log);

    let tb = read_back(&py, &run.path().join("tb"));
    // Every number of every metrics.jsonl line, at its step (float32 as TensorBoard keeps it).
    let (train_recs, val_recs) =
        videovla::train::metrics::read_metrics(&run.path().join("metrics.jsonl")).unwrap();
    let mut expected = 0;
    for rec in train_recs
        .iter()
        .map(|r| serde_json::to_value(r).unwrap())
        .chain(val_recs.iter().map(|r| serde_json::to_value(r).unwrap()))
    {
        let kind = rec["kind"].as_str().unwrap().to_string();
        let step = rec["step"].as_u64().unwrap();
        for (k, v) in rec.as_object().unwrap() {
            let vals: Vec<(String, f64)> = match v {
                serde_json::Value::Number(n) if k != "step" => {
                    vec![(format!("{kind}/{k}"), n.as_f64().unwrap())]
                }
                serde_json::Value::Array(a) => a
                    .iter()
                    .enumerate()
                    .map(|(i, x)| (format!("{kind}/{k}/{i}"), x.as_f64().unwrap()))
                    .collect(),
                _ => vec![],
            };
            for (tag, want) in vals {
                let got = points(&tb, &tag);
                let at: Vec<f64> = got
                    .iter()
                    .filter(|(s, _)| *s == step)
                    .map(|p| p.1)
                    .collect();
                assert_eq!(at.len(), 1, "{tag} at step {step}: {got:?}");
                assert_eq!(at[0] as f32, want as f32, "{tag} at step {step}");
                expected += 1;
            }
        }
    }
    assert!(expected >= 4 * 8 + 14, "{expected} scalars compared");
    assert_eq!(
        tb["images"]["val/imagined_vs_real"],
        serde_json::json!([[20, 48, 16]])
    );

    // Resume from step 20: TensorBoard must forget steps 30 and 40 of the first file.
    let log = MetricsLog::open(run.path(), Some(20)).unwrap();
    log.append(&train(30, 0.5)).unwrap();
    drop(log);
    let tb = read_back(&py, &run.path().join("tb"));
    assert_eq!(
        points(&tb, "train/loss"),
        vec![(10, 0.1f32 as f64), (20, 0.05f32 as f64), (30, 0.5)],
        "one history after the resume"
    );
}
