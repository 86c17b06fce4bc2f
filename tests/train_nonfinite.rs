//! Training that diverges (`optimizer.lr=1e30`) stops with an error naming the step, keeps the
//! last good checkpoint (never one with a non-finite weight, never one written during the
//! non-finite steps), and leaves a `metrics.jsonl` that reads back, NaN validation included,
//! so `--resume` fails for the same reason instead of on its own log.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_videovla");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(args: &[String]) -> Output {
    Command::new(BIN)
        .current_dir(root())
        .arg("-q")
        .args(args)
        .output()
        .unwrap()
}

fn train_args(dir: &Path) -> Vec<String> {
    let mut a: Vec<String> = ["train", "--config", "demo", "--run-dir"]
        .map(String::from)
        .into();
    a.push(dir.display().to_string());
    for s in [
        "data.root=tests/fixtures/rlds",
        r#"data.datasets=[{"name": "fractal20220817_data", "weight": 1.0}]"#,
        "data.holdout.datasets=[]",
        "data.holdout.fraction=0.5",
        "optimizer.lr=1e30",
        "schedule.kind=constant",
        "schedule.warmup_steps=0",
        "max_steps=8",
        "max_consecutive_nonfinite=3",
        "checkpoint.every=1",
        "checkpoint.keep_last=2",
        "log_every=1",
        "batch_size=1",
        "validation.every=100",
        "validation.batches=1",
        "validation.open_loop_windows=1",
        "validation.open_loop_samples=1",
        "config.diffusion.num_inference_steps=2",
    ] {
        a.push("--set".into());
        a.push(s.into());
    }
    a
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_keeps_a_finite_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let o = run(&train_args(&dir));
    let e = stderr(&o);
    assert!(!o.status.success(), "a diverging run succeeded:\n{e}");
    assert!(e.contains("non-finite") && e.contains("step "), "{e}");
    assert!(!e.contains("metrics.jsonl"), "{e}");

    // The log reads back, non-finite values included.
    let (t, v) = videovla::train::metrics::read_metrics(&dir.join("metrics.jsonl"))
        .unwrap_or_else(|e| panic!("metrics.jsonl does not read back: {e}"));
    assert!(!t.is_empty(), "{t:?} {v:?}");

    // Every checkpoint left holds finite weights, and none was written after a skipped step.
    let latest = videovla::train::checkpoint::latest(&dir)
        .unwrap()
        .expect("the step-1 checkpoint");
    let st = videovla::train::checkpoint::read_state(&latest).unwrap();
    assert_eq!(st.consecutive_nonfinite, 0, "{st:?}");
    for (_, step_dir) in videovla::train::checkpoint::list(&dir).unwrap() {
        let w = candle_core::safetensors::load(
            step_dir.join("model.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let bad = videovla::train::checkpoint::first_non_finite(&w).unwrap();
        assert_eq!(bad, None, "{}", step_dir.display());
    }

    // Resuming fails for the same reason, not on the run's own files.
    let o = run(&["train".into(), "--resume".into(), dir.display().to_string()]);
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert!(
        e.contains("non-finite") && !e.contains("metrics.jsonl"),
        "{e}"
    );
}

#[test]
fn validation_of_diverged_weights_stops_naming_the_step_and_the_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut args = train_args(&dir);
    for a in args.iter_mut() {
        if a == "validation.every=100" {
            *a = "validation.every=1".into();
        }
    }
    let o = run(&args);
    let e = stderr(&o);
    assert!(!o.status.success(), "a diverged validation succeeded:\n{e}");
    assert!(
        e.contains("step 1: validation") && e.contains("non-finite"),
        "{e}"
    );
}
