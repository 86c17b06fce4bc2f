//! Data-parallel `videovla train` on the CPU: two ranks as threads of this process, joined by
//! a test-only reducer (a barrier and a sum; the product's collective is NCCL), train the
//! tiny demo recipe on the fixture data. Rank 0 writes the run: metrics count both ranks'
//! samples and its checkpoint records the stream advanced by the whole job; rank 1 writes
//! nothing into its run directory. The launch contract of the CLI (torchrun's variables, the
//! rendezvous file, a build without NCCL) fails with clear errors.

use candle_core::Tensor;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Barrier, Mutex};
use videovla::train::dist::GradReducer;
use videovla::train::{TrainConfig, TrainOptions};

const BIN: &str = env!("CARGO_BIN_EXE_videovla");
const STEPS: usize = 2;
const BATCH: usize = 1;
const ACCUM: usize = 2;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The demo recipe shrunk to seconds, on the committed fixture data.
fn sets(text_cache: &Path) -> Vec<String> {
    vec![
        "data.root=tests/fixtures/rlds".to_string(),
        r#"data.datasets=[{"name": "fractal20220817_data", "weight": 1.0}, {"name": "bridge_orig", "weight": 1.0}]"#.into(),
        "data.holdout.datasets=[]".into(),
        "data.holdout.fraction=0.5".into(),
        format!("data.text_cache=\"{}\"", text_cache.display()),
        format!("max_steps={STEPS}"),
        format!("checkpoint.every={STEPS}"),
        "log_every=1".into(),
        format!("batch_size={BATCH}"),
        format!("grad_accum={ACCUM}"),
        "validation.every=0".into(),
        "validation.batches=1".into(),
        "validation.open_loop_windows=2".into(),
        "config.diffusion.num_inference_steps=2".into(),
    ]
}

/// A job of ranks as threads: each deposits its tensor, all wait, each sums the deposits in
/// rank order, all wait again before the next call.
struct Threads {
    rank: usize,
    world: usize,
    slots: Arc<(Mutex<Vec<Option<Tensor>>>, Barrier)>,
}

impl GradReducer for Threads {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn all_reduce_sum(&self, t: &Tensor) -> videovla::Result<Tensor> {
        let (slots, barrier) = &*self.slots;
        slots.lock().unwrap()[self.rank] = Some(t.clone());
        barrier.wait();
        let sum = slots
            .lock()
            .unwrap()
            .iter()
            .map(|x| x.clone().expect("every rank deposited"))
            .reduce(|a, b| (a + b).unwrap())
            .expect("world >= 1");
        barrier.wait();
        Ok(sum)
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("videovla-dist-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn two_ranks_train_and_rank_zero_alone_writes_the_run() {
    let base = tmp("job");
    let text_cache = base.join("text-cache");
    let runs = [base.join("rank0"), base.join("rank1")];
    let slots = Arc::new((Mutex::new(vec![None, None]), Barrier::new(2)));
    let summaries: Vec<_> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..2)
            .map(|rank| {
                let (run, slots, sets) = (&runs[rank], slots.clone(), sets(&text_cache));
                s.spawn(move || {
                    let ranks = Threads {
                        rank,
                        world: 2,
                        slots,
                    };
                    let recipe = TrainConfig::load("demo", &sets).unwrap();
                    let opts = TrainOptions {
                        run_dir: run.clone(),
                        resume: false,
                        device: candle_core::Device::Cpu,
                        progress: false,
                        fault: None,
                    };
                    videovla::train::train_on(recipe, &[], &opts, Some(&ranks))
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap().unwrap()).collect()
    });
    for s in &summaries {
        assert_eq!(s.steps, STEPS);
        assert_eq!(s.skipped_nonfinite, 0);
    }
    assert!(
        !runs[1].exists(),
        "rank 1 wrote into its run directory: {:?}",
        std::fs::read_dir(&runs[1]).map(|d| d.count())
    );
    assert_eq!(
        summaries[1].checkpoint,
        runs[1].join(format!("step-{STEPS}"))
    );
    assert_eq!(
        summaries[0].checkpoint,
        runs[0].join(format!("step-{STEPS}"))
    );
    // The stream advanced by the job: STEPS x ACCUM micro-batches of 2 ranks x BATCH.
    let st = videovla::train::checkpoint::read_state(&summaries[0].checkpoint).unwrap();
    assert_eq!(st.samples_drawn, (STEPS * ACCUM * 2 * BATCH) as u64);
    let (train, _) =
        videovla::train::metrics::read_metrics(&runs[0].join("metrics.jsonl")).unwrap();
    assert_eq!(train.iter().map(|r| r.step).collect::<Vec<_>>(), [1, 2]);
    assert!(train
        .iter()
        .all(|r| r.loss.is_finite() && r.grad_norm > 0.0));
    std::fs::remove_dir_all(&base).unwrap();
}

fn train_cmd(env: &[(&str, &str)], extra: &[&str]) -> (bool, String) {
    let mut c = Command::new(BIN);
    c.current_dir(root())
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .env_remove("LOCAL_RANK")
        .env_remove("VIDEOVLA_RENDEZVOUS")
        .args(["-q", "train", "--config", "demo", "--run-dir"])
        .arg(tmp("cli").join("run"))
        .args(extra);
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_launch_contract_fails_clearly() {
    let (ok, err) = train_cmd(&[("RANK", "0"), ("WORLD_SIZE", "2")], &[]);
    assert!(
        !ok && err.contains("WORLD_SIZE set but LOCAL_RANK missing"),
        "{err}"
    );
    let (ok, err) = train_cmd(
        &[("RANK", "3"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "0")],
        &[],
    );
    assert!(!ok && err.contains("RANK=3 with WORLD_SIZE=2"), "{err}");
    let full = [("RANK", "1"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "1")];
    if cfg!(feature = "nccl") {
        let (ok, err) = train_cmd(&full, &[]);
        assert!(!ok && err.contains("needs --rendezvous FILE"), "{err}");
    } else {
        let (ok, err) = train_cmd(&full, &["--rendezvous", "/nonexistent/rdzv"]);
        assert!(!ok && err.contains("--features nccl"), "{err}");
    }
}
