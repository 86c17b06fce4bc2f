//! `videovla train` end to end on the tiny demo recipe with the TFDS-written RLDS fixture:
//! resume after a stop reproduces the uninterrupted loss sequence and weights bit for bit; a
//! crash in the middle of a checkpoint write (injected through `TrainOptions::fault`) leaves the
//! previous checkpoint loadable (by `videovla predict`) and resuming from it again reproduces
//! the uninterrupted run. Training from a `videovla preprocess` latent cache runs, resumes bit
//! for bit and refuses a recipe the cache was not built for.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use videovla::train::checkpoint::SavePoint;
use videovla::train::{TrainConfig, TrainOptions};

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
    c
}

/// Trains in this process (`resume`: continues `run`'s `latest`); with `fail_at`, the
/// checkpoint write of that step fails at that point, as a crash there would.
fn train_here(
    run: &Path,
    sets: &[String],
    resume: bool,
    fail_at: Option<(usize, SavePoint)>,
) -> videovla::Result<videovla::train::TrainSummary> {
    let recipe = TrainConfig::load("demo", sets).unwrap();
    let fault = fail_at.map(|(step, point)| {
        let f: videovla::train::checkpoint::FaultHook = Arc::new(move |s, p| {
            if (s, p) == (step, point) {
                Err(videovla::Error::msg(format!(
                    "injected failure at {p:?} of step {s}"
                )))
            } else {
                Ok(())
            }
        });
        f
    });
    let opts = TrainOptions {
        run_dir: run.to_path_buf(),
        resume,
        device: candle_core::Device::Cpu,
        progress: false,
        fault,
    };
    videovla::train::train(recipe, &[], &opts)
}

/// A run that must fail where it was told to.
fn fails_at(r: videovla::Result<videovla::train::TrainSummary>, point: SavePoint) {
    let e = r
        .expect_err("the injected failure stops the run")
        .to_string();
    assert!(e.contains(&format!("injected failure at {point:?}")), "{e}");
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
    train_here(&a, &sets(), false, None).unwrap();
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

    // B: stops right after the step-2 checkpoint, then resumes.
    let b = tmp.path().join("b");
    fails_at(
        train_here(&b, &sets(), false, Some((EVERY, SavePoint::Published))),
        SavePoint::Published,
    );
    assert_eq!(losses(&b).len(), EVERY);
    assert!(!b.join(format!("step-{STEPS}")).exists());
    train_here(&b, &[], true, None).unwrap();
    assert_eq!(losses(&b), la, "resumed loss sequence differs");
    assert!(
        weights(&b, STEPS) == weights(&a, STEPS),
        "resumed weights differ"
    );

    // C: a crash while the step-4 checkpoint is half written (weights file only).
    let cdir = tmp.path().join("c");
    fails_at(
        train_here(
            &cdir,
            &sets(),
            false,
            Some((STEPS, SavePoint::WeightsWritten)),
        ),
        SavePoint::WeightsWritten,
    );
    let temps = |d: &Path| -> Vec<_> {
        std::fs::read_dir(d)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-step-"))
            .collect()
    };
    assert_eq!(
        temps(&cdir).len(),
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
    // Resume after the crash (as the CLI): the temp dir is cleaned and the run matches A.
    ok(cmd(&resume_args(&cdir)));
    assert_eq!(
        losses(&cdir),
        la,
        "loss sequence after kill + resume differs"
    );
    assert!(weights(&cdir, STEPS) == weights(&a, STEPS));
    assert!(temps(&cdir).is_empty(), "the stale temp dir is removed");
}

/// A record logged before a crash is logged again, identically, after the resume: the train
/// record of step 3 averages steps 1..=3 even when the run resumes from the step-2 checkpoint.
#[test]
fn resume_logs_the_same_record_for_an_already_logged_step() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("r");
    let mut s = sets();
    s.extend([
        "log_every=3".into(),
        "validation.open_loop_windows=0".into(),
    ]);
    fails_at(
        train_here(&run, &s, false, Some((STEPS, SavePoint::WeightsWritten))),
        SavePoint::WeightsWritten,
    );
    let before = losses(&run);
    assert_eq!(
        before.iter().map(|x| x.0).collect::<Vec<_>>(),
        vec![3, STEPS],
        "{before:?}"
    );
    train_here(&run, &[], true, None).unwrap();
    assert_eq!(losses(&run), before, "the resumed run logs other losses");
}

/// The latent memo changes nothing but the time: with every window's video and observation
/// moments memoised (most of the 48 draws from ~46 training windows repeat one) the loss sequence
/// equals that of a run encoding every window every time.
#[test]
fn memoised_latents_reproduce_encoding_every_time() {
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |name: &str, memo: usize| {
        let run = tmp.path().join(name);
        let mut s = sets();
        s.extend([
            "max_steps=12".into(),
            "batch_size=4".into(),
            "grad_accum=1".into(),
            "checkpoint.every=12".into(),
            format!("data.memo_latents={memo}"),
        ]);
        let summary = train_here(&run, &s, false, None).unwrap();
        (losses(&run), summary.windows_undecoded)
    };
    let (memo, undecoded) = run_with("memo", 100_000);
    assert_eq!(memo.len(), 12, "{memo:?}");
    // Windows drawn again come without their frames, and the losses stay the same.
    assert!(undecoded > 0, "no memoised window was drawn again");
    let (encode, none) = run_with("encode", 0);
    assert_eq!(none, 0);
    assert_eq!(encode, memo, "the memoised run trains on other latents");
}

/// Micro-batches built ahead on the prefetch thread train exactly like batches built inside
/// the step: same losses, same weights, with accumulation and the latent memo on.
#[test]
fn prefetched_batches_train_like_batches_built_in_the_step() {
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |name: &str, prefetch: usize| {
        let run = tmp.path().join(name);
        let mut s = sets();
        s.extend([
            "max_steps=6".into(),
            "checkpoint.every=6".into(),
            "data.memo_latents=100000".into(),
            format!("data.prefetch={prefetch}"),
        ]);
        train_here(&run, &s, false, None).unwrap();
        (losses(&run), weights(&run, 6))
    };
    let (inline, w_inline) = run_with("inline", 0);
    assert_eq!(inline.len(), 6, "{inline:?}");
    for depth in [1, 3] {
        let (ahead, w_ahead) = run_with(&format!("ahead{depth}"), depth);
        assert_eq!(ahead, inline, "prefetch {depth}: other losses");
        assert!(w_ahead == w_inline, "prefetch {depth}: other weights");
    }
}

/// The recipe's `gradient_checkpointing` reaches the step: the same run with and without it
/// takes the same first loss (the forward is unchanged) and keeps within f32 rounding after.
#[test]
fn gradient_checkpointing_trains_like_the_plain_step() {
    let tmp = tempfile::tempdir().unwrap();
    let run_with = |name: &str, on: bool| {
        let run = tmp.path().join(name);
        let mut s = sets();
        s.extend([
            "max_steps=4".into(),
            "checkpoint.every=4".into(),
            format!("gradient_checkpointing={on}"),
        ]);
        train_here(&run, &s, false, None).unwrap();
        (losses(&run), weights(&run, 4))
    };
    let ((plain, w_plain), (ckpt, w_ckpt)) = (run_with("plain", false), run_with("ckpt", true));
    // The recomputed blocks sum their gradients in another order, so the weights differ in the
    // last bits: identical bytes would mean the switch never reached the step.
    assert_ne!(w_plain, w_ckpt, "gradient_checkpointing changed nothing");
    assert_eq!(plain.len(), 4, "{plain:?}");
    assert_eq!(plain[0], ckpt[0], "the first step's losses differ");
    for (a, b) in plain.iter().zip(&ckpt) {
        let rel = (a.1 - b.1).abs() / a.1.abs().max(1e-12);
        assert!(
            rel < 1e-4,
            "step {}: loss {} vs {} with checkpointing",
            a.0,
            a.1,
            b.1
        );
    }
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

/// Preprocesses the fixture windows with the demo recipe's components into `out`.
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
        // The demo recipe's VAE and T5 (the trained bundle holds both); the fixtures' robots'
        // statistics come from the layout bundle, as the recipe of `cached_sets` says.
        bundle: root().join("assets/metaworld-demo"),
        window: None,
        start_stride: 7,
        norm_stats: Some(root().join("assets/tiny-videovla/norm_stats.json")),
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
    for s in cached_sets(cache, extra).into_iter().skip(sets().len()) {
        a.push("--set".into());
        a.push(s);
    }
    a
}

/// The `--set` list of [`cached_train_args`].
fn cached_sets(cache: &Path, extra: &[&str]) -> Vec<String> {
    let mut s = sets();
    s.extend([
        format!("data.latent_cache={}", cache.display()),
        "data.norm_stats=assets/tiny-videovla/norm_stats.json".into(),
        r#"data.holdout.episodes={"fractal20220817_data": [1], "bridge_orig": []}"#.into(),
    ]);
    s.extend(extra.iter().map(|s| s.to_string()));
    s
}

#[test]
fn trains_from_the_latent_cache_and_resumes_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    preprocess(&cache);

    // A: uninterrupted, from the cache.
    let a = tmp.path().join("a");
    train_here(&a, &cached_sets(&cache, &[]), false, None).unwrap();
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
    fails_at(
        train_here(
            &b,
            &cached_sets(&cache, &[]),
            false,
            Some((EVERY, SavePoint::Published)),
        ),
        SavePoint::Published,
    );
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
