//! `videovla train` end to end on the tiny demo recipe with the TFDS-written RLDS fixture:
//! resume after an exit reproduces the uninterrupted loss sequence and weights bit for bit; a
//! `kill -9` in the middle of a checkpoint write leaves the previous checkpoint loadable (by
//! `videovla predict`) and resuming from it again reproduces the uninterrupted run. Training
//! from a `videovla preprocess` latent cache runs, resumes bit for bit and refuses a recipe the
//! cache was not built for.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_videovla");
const STEPS: usize = 4;
const EVERY: usize = 2;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The demo recipe shrunk to seconds, on the committed fixture data.
fn sets() -> Vec<String> {
    [
        "data.root=tests/fixtures/rlds".to_string(),
        r#"data.datasets=[{"name": "fractal20220817_data", "weight": 1.0}, {"name": "bridge_orig", "weight": 1.0}]"#.into(),
        "data.holdout.datasets=[]".into(),
        "data.holdout.fraction=0.5".into(),
        format!("max_steps={STEPS}"),
        format!("checkpoint.every={EVERY}"),
        "checkpoint.keep_last=0".into(),
        "log_every=1".into(),
        "batch_size=2".into(),
        "grad_accum=2".into(),
        "validation.every=0".into(),
        "validation.batches=1".into(),
        "validation.open_loop_windows=2".into(),
        "config.diffusion.num_inference_steps=2".into(),
    ]
    .into()
}

fn cmd(args: &[String]) -> Command {
    let mut c = Command::new(BIN);
    c.current_dir(root()).arg("-q").args(args);
    c.env_remove(videovla::train::checkpoint::PAUSE_ENV)
        .env_remove(videovla::train::trainer::EXIT_ENV);
    c
}

fn train_args(run: &Path) -> Vec<String> {
    let mut a = vec![
        "train".to_string(),
        "--config".into(),
        "demo".into(),
        "--run-dir".into(),
        run.display().to_string(),
    ];
    for s in sets() {
        a.push("--set".into());
        a.push(s);
    }
    a
}

fn resume_args(run: &Path) -> Vec<String> {
    vec!["train".into(), "--resume".into(), run.display().to_string()]
}

fn ok(mut c: Command) {
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed:\n{}\n{}",
        c,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// (step, loss) of every train record.
fn losses(run: &Path) -> Vec<(usize, f64, f64, f64)> {
    let (t, _) = videovla::train::metrics::read_metrics(&run.join("metrics.jsonl")).unwrap();
    t.iter()
        .map(|r| (r.step, r.loss, r.video_loss, r.action_loss))
        .collect()
}

fn weights(run: &Path, step: usize) -> Vec<u8> {
    std::fs::read(run.join(format!("step-{step}")).join("model.safetensors")).unwrap()
}

#[test]
fn resume_and_kill_during_checkpoint_reproduce_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    // A: uninterrupted.
    let a = tmp.path().join("a");
    ok(cmd(&train_args(&a)));
    let la = losses(&a);
    assert_eq!(la.len(), STEPS, "{la:?}");
    assert!(la.iter().all(|x| x.1.is_finite() && x.1 > 0.0), "{la:?}");
    assert!(a.join("loss.png").is_file());
    let (_, val) = videovla::train::metrics::read_metrics(&a.join("metrics.jsonl")).unwrap();
    let v = val.last().expect("a validation record");
    assert!(
        v.open_loop_mse.is_some() && v.mean_action_mse.unwrap() > 0.0,
        "{v:?}"
    );

    // B: exits right after the step-2 checkpoint, then resumes.
    let b = tmp.path().join("b");
    let mut c = cmd(&train_args(&b));
    c.env(videovla::train::trainer::EXIT_ENV, EVERY.to_string());
    ok(c);
    assert_eq!(losses(&b).len(), EVERY);
    assert!(!b.join(format!("step-{STEPS}")).exists());
    ok(cmd(&resume_args(&b)));
    assert_eq!(losses(&b), la, "resumed loss sequence differs");
    assert!(
        weights(&b, STEPS) == weights(&a, STEPS),
        "resumed weights differ"
    );

    // C: SIGKILL while the step-4 checkpoint is half written.
    let cdir = tmp.path().join("c");
    let mut c = cmd(&train_args(&cdir));
    c.env(videovla::train::checkpoint::PAUSE_ENV, STEPS.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    let mut child = c.spawn().unwrap();
    let marker = cdir.join(videovla::train::checkpoint::PAUSE_MARKER);
    let t0 = Instant::now();
    while !marker.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "never reached the checkpoint write"
        );
        if let Some(st) = child.try_wait().unwrap() {
            panic!("trainer exited early: {st}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let temps: Vec<_> = std::fs::read_dir(&cdir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-step-"))
        .collect();
    assert_eq!(
        temps.len(),
        1,
        "the interrupted write is left as a temp dir"
    );
    let latest = videovla::train::checkpoint::latest(&cdir).unwrap().unwrap();
    assert_eq!(latest, cdir.join(format!("step-{EVERY}")));
    assert!(!cdir.join(format!("step-{STEPS}")).exists());
    // The previous checkpoint is a working bundle: predict runs on it.
    let out = Command::new(BIN)
        .current_dir(root())
        .args(["-q", "predict", "--checkpoint"])
        .arg(&latest)
        .args([
            "--image",
            "assets/observation.png",
            "--instruction",
            "pick up the coke can",
            "--unnorm-key",
            "fractal20220817_data",
            "--steps",
            "2",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "predict on the surviving checkpoint: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::Deserializer::from_slice(&out.stdout)
        .into_iter()
        .next()
        .expect("a JSON object")
        .unwrap();
    assert_eq!(v["actions"].as_array().unwrap().len(), 6, "{v}");
    // Resume after the kill: the temp dir is cleaned and the run matches A.
    ok(cmd(&resume_args(&cdir)));
    assert_eq!(
        losses(&cdir),
        la,
        "loss sequence after kill + resume differs"
    );
    assert!(weights(&cdir, STEPS) == weights(&a, STEPS));
    assert!(!cdir
        .join(videovla::train::checkpoint::PAUSE_MARKER)
        .exists());
}

#[test]
fn refusals_are_clear() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("r");
    let mut a = train_args(&run);
    a.extend(["--set".into(), "precision=bf16".into()]);
    let out = cmd(&a).output().unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("precision") && e.contains("cuda"), "{e}");
    let out = cmd(&resume_args(&tmp.path().join("nothing")))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let mut a = train_args(&run);
    a.extend(["--set".into(), "trainable.patterns=[\"nothing*\"]".into()]);
    let out = cmd(&a).output().unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("trainable.patterns"),
        "{e}"
    );
}

/// Preprocesses the fixture windows with the tiny bundle (as tests/data_preprocess.rs) into `out`.
fn preprocess(out: &Path) {
    use videovla::data::preprocess::{run, PreprocessConfig, PreprocessDataset, RunOptions};
    let data = root().join("tests/fixtures/rlds");
    let cfg = PreprocessConfig {
        datasets: vec![
            PreprocessDataset {
                name: "fractal20220817_data".into(),
                path: data.clone(),
                max_episodes: Some(2),
            },
            PreprocessDataset {
                name: "bridge_orig".into(),
                path: data,
                max_episodes: Some(1),
            },
        ],
        registry: None,
        bundle: root().join("assets/tiny-videovla"),
        window: None,
        start_stride: 7,
        norm_stats: None,
        output: out.to_path_buf(),
        shard_size: 3,
        text_shard_size: 2,
        text_batch_size: 2,
    };
    run(&cfg, &RunOptions::default()).unwrap();
}

/// The recipe of [`train_args`] reading its training windows from `cache` (fractal episode 1
/// held out for the on-the-fly validation; the bundle's norm stats, which the cache used).
fn cached_train_args(run: &Path, cache: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = train_args(run);
    for s in [
        format!("data.latent_cache={}", cache.display()),
        "data.norm_stats=assets/tiny-videovla/norm_stats.json".into(),
        r#"data.holdout.episodes={"fractal20220817_data": [1], "bridge_orig": []}"#.into(),
    ]
    .into_iter()
    .chain(extra.iter().map(|s| s.to_string()))
    {
        a.push("--set".into());
        a.push(s);
    }
    a
}

#[test]
fn trains_from_the_latent_cache_and_resumes_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    preprocess(&cache);

    // A: uninterrupted, from the cache.
    let a = tmp.path().join("a");
    ok(cmd(&cached_train_args(&a, &cache, &[])));
    let la = losses(&a);
    assert_eq!(la.len(), STEPS, "{la:?}");
    assert!(la.iter().all(|x| x.1.is_finite() && x.1 > 0.0), "{la:?}");
    assert!(
        la.windows(2).any(|w| w[0].1 != w[1].1),
        "the loss never changes: {la:?}"
    );
    // Validation (held-out fractal episode 1) is encoded on the fly.
    let (_, val) = videovla::train::metrics::read_metrics(&a.join("metrics.jsonl")).unwrap();
    assert!(
        val.last().is_some_and(|v| v.val_loss.is_finite()),
        "{val:?}"
    );

    // B: exits after the step-2 checkpoint, resumes (the recipe, cache path included, comes
    // from the checkpoint): same losses and weights bit for bit.
    let b = tmp.path().join("b");
    let mut c = cmd(&cached_train_args(&b, &cache, &[]));
    c.env(videovla::train::trainer::EXIT_ENV, EVERY.to_string());
    ok(c);
    assert_eq!(losses(&b).len(), EVERY);
    ok(cmd(&resume_args(&b)));
    assert_eq!(losses(&b), la, "resumed loss sequence differs");
    assert!(
        weights(&b, STEPS) == weights(&a, STEPS),
        "resumed weights differ"
    );

    // A recipe the cache was not built for is refused, naming the field and both values.
    let out = cmd(&cached_train_args(
        &tmp.path().join("m"),
        &cache,
        &["config.model.sample_frames=5"],
    ))
    .output()
    .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("config.model.sample_frames") && e.contains("is 5"),
        "{e}"
    );
    assert!(e.contains("but 9 in the cache"), "{e}");
    let out = cmd(&cached_train_args(
        &tmp.path().join("n"),
        &cache,
        &["data.norm_stats=null"],
    ))
    .output()
    .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("data.norm_stats") && e.contains("norm-stats hash"),
        "{e}"
    );
}
