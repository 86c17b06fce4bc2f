//! Training checkpoints: `RUN_DIR/step-N/` holds a complete videovla bundle (`config.json`,
//! `model.safetensors`, `norm_stats.json`; the VAE / T5 / tokenizer are pointers to their
//! absolute locations in `config.json`), plus `optimizer.safetensors` and `trainer_state.json`.
//!
//! Crash safety: a checkpoint is written into `RUN_DIR/.tmp-step-N-PID/`, every file and the
//! directory fsync'd, then renamed to `step-N`; `RUN_DIR/latest` (one line, `step-N`) is replaced
//! the same way afterwards. A crash at any point leaves `latest` naming a complete checkpoint;
//! leftover temp directories are removed by the next run. Weights with a non-finite value are
//! never written.

use super::config::TrainConfig;
use super::metrics::Interval;
use crate::bundle::CONFIG_FILE;
use crate::util::fs::{sync_dir, sync_file, write_atomic, write_atomic_with, write_safetensors};
use crate::{Error, Result};
use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub const LATEST: &str = "latest";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "trainer_state.json";
const TMP_PREFIX: &str = ".tmp-step-";

/// Points of a checkpoint write at which a [`FaultHook`] is called.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SavePoint {
    /// The weights file is written inside the temp directory; nothing is published yet.
    WeightsWritten,
    /// The checkpoint is complete and `latest` names it.
    Published,
}

/// Fault injection for crash tests: called with (step, point) during each checkpoint write;
/// an error stops the write (and the run) right there, leaving the files as a crash would.
pub type FaultHook = Arc<dyn Fn(usize, SavePoint) -> Result<()> + Send + Sync>;

/// Everything besides weights and optimiser moments needed to continue bit-for-bit.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerState {
    /// Optimiser steps done (applied or skipped).
    pub step: usize,
    /// Training samples drawn so far (the data stream position: sample k is drawn from a
    /// generator seeded by (seed, k), so this is the whole loader state).
    pub samples_drawn: u64,
    /// Every random draw of step s comes from generators seeded by (seed, s); the seed is
    /// recorded here for inspection.
    pub seed: u64,
    pub consecutive_nonfinite: usize,
    pub skipped_nonfinite: usize,
    pub elapsed_s: f64,
    /// Sums of the train record being accumulated (absent in older checkpoints).
    #[serde(default)]
    pub interval: Interval,
    /// The recipe the run was started with (after `--set`).
    pub recipe: TrainConfig,
}

pub fn step_dir_name(step: usize) -> String {
    format!("step-{step}")
}

/// What a checkpoint write needs.
pub struct CheckpointData<'a> {
    /// videovla `config.json` text (component sources absolute).
    pub config_json: String,
    pub model: &'a HashMap<String, Tensor>,
    pub optimizer: &'a super::optim::AdamW,
    pub norm_stats: &'a crate::data::stats::NormStats,
    pub state: &'a TrainerState,
}

/// The first (by name) tensor holding a NaN or an infinity.
pub fn first_non_finite(tensors: &HashMap<String, Tensor>) -> Result<Option<String>> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for n in names {
        // 0 · x is 0 for finite x and NaN otherwise; the sum is NaN iff one product is.
        let t = tensors[n].to_dtype(DType::F32)?;
        let s = (t * 0.0)?.sum_all()?.to_scalar::<f32>()?;
        if !s.is_finite() {
            return Ok(Some(n.clone()));
        }
    }
    Ok(None)
}

/// Writes `RUN_DIR/step-N/` atomically, points `latest` at it and prunes old checkpoints;
/// refuses weights with a non-finite value (the previous checkpoint stays `latest`).
pub fn save(
    run_dir: &Path,
    d: &CheckpointData,
    keep_last: usize,
    fault: Option<&FaultHook>,
) -> Result<PathBuf> {
    let step = d.state.step;
    if let Some(name) = first_non_finite(d.model)? {
        let kept = latest(run_dir)?.map_or("no checkpoint".into(), |p| p.display().to_string());
        return Err(Error::msg(format!(
            "step {step}: weight `{name}` is not finite, so no checkpoint is written (the \
             latest stays {kept}); lower optimizer.lr"
        )));
    }
    publish(run_dir, step, keep_last, fault, |tmp, fault| {
        write_safetensors(&tmp.join(MODEL_FILE), d.model)?;
        fault(SavePoint::WeightsWritten)?;
        write_atomic_with(&tmp.join(OPTIMIZER_FILE), |p| d.optimizer.save(p))?;
        let stats =
            serde_json::to_string_pretty(d.norm_stats).map_err(|e| Error::msg(e.to_string()))?;
        let state = serde_json::to_string_pretty(d.state).map_err(|e| Error::msg(e.to_string()))?;
        write_files(
            tmp,
            &[
                (CONFIG_FILE, d.config_json.clone()),
                (crate::bundle::NORM_STATS_FILE, stats + "\n"),
                (STATE_FILE, state + "\n"),
            ],
        )
    })
}

/// Writes and fsyncs text files into `dir`.
pub fn write_files(dir: &Path, files: &[(&str, String)]) -> Result<()> {
    for (name, text) in files {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
        sync_file(&p)?;
    }
    Ok(())
}

/// The crash-safe publication of checkpoint `step` shared by the trainers: `write` fills a
/// fresh temp directory (calling the fault hook it is given once the weights are written),
/// which is fsync'd and renamed to `RUN_DIR/step-N`; then `latest` names it and old
/// checkpoints are pruned. `write` must leave [`STATE_FILE`] in it (what `latest` checks).
pub fn publish(
    run_dir: &Path,
    step: usize,
    keep_last: usize,
    fault: Option<&FaultHook>,
    write: impl FnOnce(&Path, &dyn Fn(SavePoint) -> Result<()>) -> Result<()>,
) -> Result<PathBuf> {
    let fault = |p: SavePoint| fault.map_or(Ok(()), |f| f(step, p));
    let tmp = run_dir.join(format!("{TMP_PREFIX}{step}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    write(&tmp, &fault)?;
    sync_dir(&tmp);
    let dst = run_dir.join(step_dir_name(step));
    if dst.exists() {
        std::fs::remove_dir_all(&dst).map_err(|e| Error::io(&dst, e))?;
    }
    std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
    sync_dir(run_dir);
    write_atomic(
        &run_dir.join(LATEST),
        format!("{}\n", step_dir_name(step)).as_bytes(),
    )?;
    prune(run_dir, keep_last)?;
    fault(SavePoint::Published)?;
    Ok(dst)
}

/// `step-N` directories of a run, sorted by N.
pub fn list(run_dir: &Path) -> Result<Vec<(usize, PathBuf)>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(run_dir).map_err(|e| Error::io(run_dir, e))? {
        let e = e.map_err(|e| Error::io(run_dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(n) = name.strip_prefix("step-").and_then(|s| s.parse().ok()) {
            if e.path().is_dir() {
                v.push((n, e.path()));
            }
        }
    }
    v.sort();
    Ok(v)
}

/// Keeps the newest `keep_last` checkpoints (0 = all) and the one `latest` names.
pub fn prune(run_dir: &Path, keep_last: usize) -> Result<()> {
    if keep_last == 0 {
        return Ok(());
    }
    let latest = latest(run_dir)?;
    let all = list(run_dir)?;
    let n = all.len();
    for (i, (_, p)) in all.into_iter().enumerate() {
        if i + keep_last < n && Some(&p) != latest.as_ref() {
            std::fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    Ok(())
}

/// Removes temp directories left by a crashed checkpoint write.
pub fn remove_stale_temps(run_dir: &Path) -> Result<()> {
    if !run_dir.is_dir() {
        return Ok(());
    }
    for e in std::fs::read_dir(run_dir).map_err(|e| Error::io(run_dir, e))? {
        let e = e.map_err(|e| Error::io(run_dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(TMP_PREFIX) {
            tracing::info!("removing the incomplete checkpoint {}", e.path().display());
            let p = e.path();
            if p.is_dir() {
                std::fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
            } else {
                std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
            }
        }
    }
    Ok(())
}

/// Config fields naming a component a checkpoint was trained with (`section`, `key`), and the
/// directory or file name its copy takes in an exported bundle. Paths in them may be relative
/// to the checkpoint directory.
pub const COMPONENT_SOURCES: &[(&str, &str, &str)] = &[
    ("vae", "source", "vae"),
    ("text", "source", "text_encoder"),
    ("text", "tokenizer", "tokenizer"),
];

/// A checkpoint directory as given, or a run directory's latest step (`latest` -> `step-N`).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    if path.join(CONFIG_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    match latest(path)? {
        Some(p) if p.join(CONFIG_FILE).is_file() => Ok(p),
        _ => Err(Error::checkpoint(
            path,
            format!("not a videovla checkpoint directory (no {CONFIG_FILE}, no `latest` step)"),
        )),
    }
}

/// The checkpoint `RUN_DIR/latest` names (None if there is none yet).
pub fn latest(run_dir: &Path) -> Result<Option<PathBuf>> {
    let p = run_dir.join(LATEST);
    if !p.is_file() {
        return Ok(None);
    }
    let name = crate::error::read_to_string(&p)?.trim().to_string();
    let dir = run_dir.join(&name);
    if !dir.join(STATE_FILE).is_file() {
        return Err(Error::checkpoint(
            &p,
            format!("names `{name}`, which is not a complete checkpoint ({STATE_FILE} missing)"),
        ));
    }
    Ok(Some(dir))
}

pub fn read_state(step_dir: &Path) -> Result<TrainerState> {
    crate::error::read_json(&step_dir.join(STATE_FILE))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prune_keeps_newest() {
        let d = tempfile::tempdir().unwrap();
        for s in [1, 2, 3, 10] {
            std::fs::create_dir_all(d.path().join(step_dir_name(s))).unwrap();
            std::fs::write(d.path().join(step_dir_name(s)).join(STATE_FILE), "{}").unwrap();
        }
        std::fs::write(d.path().join(LATEST), "step-10\n").unwrap();
        std::fs::create_dir_all(d.path().join(".tmp-step-11-1")).unwrap();
        prune(d.path(), 2).unwrap();
        let left: Vec<usize> = list(d.path()).unwrap().into_iter().map(|x| x.0).collect();
        assert_eq!(left, vec![3, 10]);
        remove_stale_temps(d.path()).unwrap();
        assert!(!d.path().join(".tmp-step-11-1").exists());
        assert_eq!(latest(d.path()).unwrap(), Some(d.path().join("step-10")));
    }

    #[test]
    fn non_finite_tensors_are_found() {
        let dev = candle_core::Device::Cpu;
        let mut t = HashMap::new();
        t.insert("a".to_string(), Tensor::new(&[1f32, 1e30], &dev).unwrap());
        assert_eq!(first_non_finite(&t).unwrap(), None);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            t.insert("b".to_string(), Tensor::new(&[0f32, bad], &dev).unwrap());
            assert_eq!(first_non_finite(&t).unwrap().as_deref(), Some("b"), "{bad}");
        }
    }

    #[test]
    fn non_finite_weights_are_not_checkpointed() {
        use crate::train::optim::{AdamW, AdamWParams};
        let d = tempfile::tempdir().unwrap();
        let dev = candle_core::Device::Cpu;
        let opt = AdamW::new(
            vec![],
            AdamWParams {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                weight_decay: 0.0,
            },
        )
        .unwrap();
        let mut state = TrainerState {
            step: 1,
            samples_drawn: 0,
            seed: 0,
            consecutive_nonfinite: 0,
            skipped_nonfinite: 0,
            elapsed_s: 0.0,
            interval: Interval::default(),
            recipe: TrainConfig::load("demo", &[]).unwrap(),
        };
        let stats = crate::data::stats::NormStats::new();
        let mut model = HashMap::new();
        model.insert("w".to_string(), Tensor::new(&[1f32, 2.0], &dev).unwrap());
        let save_at = |model: &HashMap<String, Tensor>, state: &TrainerState| {
            let data = CheckpointData {
                config_json: "{}".into(),
                model,
                optimizer: &opt,
                norm_stats: &stats,
                state,
            };
            save(d.path(), &data, 0, None)
        };
        save_at(&model, &state).unwrap();
        state.step = 2;
        model.insert(
            "w".to_string(),
            Tensor::new(&[1f32, f32::NAN], &dev).unwrap(),
        );
        let e = save_at(&model, &state).unwrap_err().to_string();
        assert!(e.contains("step 2") && e.contains("`w`"), "{e}");
        assert_eq!(latest(d.path()).unwrap(), Some(d.path().join("step-1")));
        assert!(!d.path().join("step-2").exists());
    }
}
