//! `videovla export`: a training checkpoint (`RUN_DIR/step-N`, or a run directory's `latest`)
//! as a self-contained bundle that can be copied, committed or uploaded: the DiT weights, the
//! norm stats, and copies of the VAE, T5 and tokenizer it was trained with, the config pointing
//! at them by relative paths (`vae`, `text_encoder`, `tokenizer/…`). Optimizer moments and trainer
//! state stay behind. Written to a temporary directory beside the output, fsynced, then renamed.

use crate::bundle::{CONFIG_FILE, NORM_STATS_FILE};
use crate::train::checkpoint::{resolve_checkpoint, COMPONENT_SOURCES};
use crate::util::fs::{copy_dir_synced, copy_file_synced, sync_dir, sync_file};
use crate::{Error, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Weight-shard indexes copied beside the shards they list.
const INDEX_FILES: &[&str] = &["model.safetensors.index.json"];

/// What [`export_bundle`] did.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    /// The checkpoint directory read (after following a run directory's `latest`).
    pub source: PathBuf,
    pub output: PathBuf,
    /// `(config field, relative path in the bundle)` of every component copied in.
    pub copied: Vec<(String, String)>,
    /// Config fields left as they were: sources that are no local path (hub ids).
    pub kept: Vec<(String, String)>,
    /// Bytes written.
    pub bytes: u64,
}

/// Exports checkpoint `src` to the bundle directory `dst` (must not exist unless `overwrite`).
pub fn export_bundle(src: &Path, dst: &Path, overwrite: bool) -> Result<ExportSummary> {
    let src = resolve_checkpoint(src)?;
    let cfg_path = src.join(CONFIG_FILE);
    let mut doc: Value = crate::error::read_json(&cfg_path)?;
    if dst.exists() {
        if !overwrite {
            return Err(Error::checkpoint(
                dst,
                "output exists (pass --force to replace it)",
            ));
        }
        if std::fs::canonicalize(dst).ok() == std::fs::canonicalize(&src).ok() {
            return Err(Error::checkpoint(dst, "output is the checkpoint itself"));
        }
    }
    let (parent, tmp) = crate::util::fs::staging_dir_beside(dst, "export")?;
    let mut summary = ExportSummary {
        source: src.clone(),
        output: dst.to_path_buf(),
        copied: Vec::new(),
        kept: Vec::new(),
        bytes: 0,
    };
    let mut write = |s: &mut ExportSummary| -> Result<()> {
        for (sec, key, target) in COMPONENT_SOURCES {
            let field = format!("{sec}.{key}");
            let Some(Value::String(source)) = doc.get(*sec).and_then(|v| v.get(*key)).cloned()
            else {
                continue;
            };
            let Some(path) = local_path(&source, &src) else {
                s.kept.push((field, source));
                continue;
            };
            let rel = if path.is_dir() {
                s.bytes += copy_dir_synced(&path, &tmp.join(target))?;
                target.to_string()
            } else {
                let file = path
                    .file_name()
                    .ok_or_else(|| Error::checkpoint(&path, "component is not a file name"))?;
                let dir = tmp.join(target);
                std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
                s.bytes += copy_file_synced(&path, &dir.join(file))?;
                format!("{target}/{}", file.to_string_lossy())
            };
            doc[*sec][*key] = Value::from(rel.clone());
            s.copied.push((field, rel));
        }
        let mut files = crate::checkpoint::weight_files(&src)?;
        files.extend(
            INDEX_FILES
                .iter()
                .map(|n| src.join(n))
                .filter(|p| p.is_file()),
        );
        let ns = src.join(NORM_STATS_FILE);
        if ns.is_file() {
            files.push(ns);
        }
        for f in files {
            let name = f
                .file_name()
                .ok_or_else(|| Error::checkpoint(&f, "not a file name"))?;
            s.bytes += copy_file_synced(&f, &tmp.join(name))?;
        }
        let c = tmp.join(CONFIG_FILE);
        let text = serde_json::to_string_pretty(&doc).map_err(|e| Error::msg(e.to_string()))?;
        std::fs::write(&c, text + "\n").map_err(|e| Error::io(&c, e))?;
        sync_file(&c)?;
        sync_dir(&tmp);
        if dst.exists() {
            std::fs::remove_dir_all(dst).map_err(|e| Error::io(dst, e))?;
        }
        std::fs::rename(&tmp, dst).map_err(|e| Error::io(dst, e))?;
        sync_dir(&parent);
        Ok(())
    };
    if let Err(e) = write(&mut summary) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    Ok(summary)
}

/// A component source as a local path (absolute, or relative to the checkpoint directory, then
/// to the working directory, as `bundle::resolve_source` looks); None for a hub id.
fn local_path(source: &str, base: &Path) -> Option<PathBuf> {
    let p = Path::new(source);
    if p.is_absolute() {
        return p.exists().then(|| p.to_path_buf());
    }
    [base.join(p), p.to_path_buf()]
        .into_iter()
        .find(|c| c.exists())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::{Bundle, BundleOverrides};

    fn tiny() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/tiny-videovla")
    }

    /// A training-style checkpoint: config with absolute component paths (as the trainer writes
    /// them), weights, norm stats and optimizer state, in `dir`.
    fn checkpoint_like_training(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        let mut doc: Value = crate::error::read_json(&tiny().join(CONFIG_FILE)).unwrap();
        for (sec, key, _) in COMPONENT_SOURCES {
            let rel = doc[*sec][*key].as_str().unwrap().to_string();
            let abs = std::fs::canonicalize(tiny().join(rel)).unwrap();
            doc[*sec][*key] = Value::from(abs.to_string_lossy().into_owned());
        }
        std::fs::write(dir.join(CONFIG_FILE), doc.to_string()).unwrap();
        for f in ["model.safetensors", NORM_STATS_FILE] {
            std::fs::copy(tiny().join(f), dir.join(f)).unwrap();
        }
        std::fs::write(dir.join("optimizer.safetensors"), b"not copied").unwrap();
    }

    #[test]
    fn export_is_self_contained_and_loads_like_the_source() {
        let t = tempfile::tempdir().unwrap();
        let ckpt = t.path().join("run/step-7");
        checkpoint_like_training(&ckpt);
        let out = t.path().join("bundle");
        let s = export_bundle(&ckpt, &out, false).unwrap();
        assert_eq!(s.copied.len(), 3, "{:?}", s.copied);
        assert!(s.kept.is_empty());
        let doc: Value = crate::error::read_json(&out.join(CONFIG_FILE)).unwrap();
        assert_eq!(doc["vae"]["source"], "vae");
        assert_eq!(doc["text"]["source"], "text_encoder");
        assert_eq!(doc["text"]["tokenizer"], "tokenizer/spiece.model");
        assert!(!out.join("optimizer.safetensors").exists());
        // Moved elsewhere, the bundle still opens and holds the same weights.
        let moved = t.path().join("elsewhere");
        std::fs::rename(&out, &moved).unwrap();
        let b = Bundle::open(&moved, &BundleOverrides::default()).unwrap();
        assert!(b.vae.starts_with(&moved) && b.text_encoder.starts_with(&moved));
        assert_eq!(
            std::fs::read(moved.join("model.safetensors")).unwrap(),
            std::fs::read(tiny().join("model.safetensors")).unwrap()
        );
        let e = export_bundle(&ckpt, &moved, false).unwrap_err().to_string();
        assert!(e.contains("--force"), "{e}");
        export_bundle(&ckpt, &moved, true).unwrap();
    }

    #[test]
    fn a_hub_source_is_kept_and_named() {
        let t = tempfile::tempdir().unwrap();
        let ckpt = t.path().join("step-1");
        checkpoint_like_training(&ckpt);
        let mut doc: Value = crate::error::read_json(&ckpt.join(CONFIG_FILE)).unwrap();
        doc["vae"]["source"] = Value::from("THUDM/CogVideoX-5b-I2V:vae");
        std::fs::write(ckpt.join(CONFIG_FILE), doc.to_string()).unwrap();
        let s = export_bundle(&ckpt, &t.path().join("b"), false).unwrap();
        assert_eq!(
            s.kept,
            vec![(
                "vae.source".to_string(),
                "THUDM/CogVideoX-5b-I2V:vae".to_string()
            )]
        );
        assert_eq!(s.copied.len(), 2);
    }
}
