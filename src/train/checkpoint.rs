//! Training checkpoints: `RUN_DIR/step-N/` holds a complete videovla bundle (`config.json`,
//! `model.safetensors`, `norm_stats.json`; the VAE / T5 / tokenizer are pointers to their
//! absolute locations in `config.json`), plus `optimizer.safetensors` and `trainer_state.json`.
//!
//! Crash safety: a checkpoint is written into `RUN_DIR/.tmp-step-N-PID/`, every file and the
//! directory fsync'd, then renamed to `step-N`; `RUN_DIR/latest` (one line, `step-N`) is replaced
//! the same way afterwards. A crash at any point leaves `latest` naming a complete checkpoint;
//! leftover temp directories are removed by the next run.

use super::config::TrainConfig;
use crate::util::fs::{sync_dir, sync_file, write_atomic, write_atomic_with, write_safetensors};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const LATEST: &str = "latest";
pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "trainer_state.json";
const TMP_PREFIX: &str = ".tmp-step-";
/// Test hook: while writing the checkpoint of this step, pause (after the weights file) and
/// touch `RUN_DIR/.paused-in-checkpoint`, so a test can `kill -9` the process mid-write.
pub const PAUSE_ENV: &str = "VIDEOVLA_TRAIN_PAUSE_IN_CHECKPOINT";
pub const PAUSE_MARKER: &str = ".paused-in-checkpoint";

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
    pub model: &'a std::collections::HashMap<String, candle_core::Tensor>,
    pub optimizer: &'a super::optim::AdamW,
    pub norm_stats: &'a crate::data::stats::NormStats,
    pub state: &'a TrainerState,
}

/// Writes `RUN_DIR/step-N/` atomically, points `latest` at it and prunes old checkpoints.
pub fn save(run_dir: &Path, d: &CheckpointData, keep_last: usize) -> Result<PathBuf> {
    let step = d.state.step;
    let tmp = run_dir.join(format!("{TMP_PREFIX}{step}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let model = tmp.join(MODEL_FILE);
    write_safetensors(&model, d.model)?;
    if std::env::var(PAUSE_ENV)
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        == Some(step)
    {
        let marker = run_dir.join(PAUSE_MARKER);
        std::fs::write(&marker, b"").map_err(|e| Error::io(&marker, e))?;
        tracing::warn!("{PAUSE_ENV}={step}: pausing inside the checkpoint write");
        std::thread::sleep(std::time::Duration::from_secs(600));
    }
    let opt = tmp.join(OPTIMIZER_FILE);
    write_atomic_with(&opt, |p| d.optimizer.save(p))?;
    let files = [
        (crate::bundle::CONFIG_FILE, d.config_json.clone()),
        (
            crate::bundle::NORM_STATS_FILE,
            serde_json::to_string_pretty(d.norm_stats).map_err(|e| Error::msg(e.to_string()))?
                + "\n",
        ),
        (
            STATE_FILE,
            serde_json::to_string_pretty(d.state).map_err(|e| Error::msg(e.to_string()))? + "\n",
        ),
    ];
    for (name, text) in files {
        let p = tmp.join(name);
        std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
        sync_file(&p)?;
    }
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
        if name.starts_with(TMP_PREFIX) || name == PAUSE_MARKER {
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
}
