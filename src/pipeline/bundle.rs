//! A videovla checkpoint bundle: a directory with `config.json` (the videovla [`Config`], which
//! also says where the text encoder, tokenizer and VAE come from), the DiT weights
//! (`model.safetensors`, or shards + index) and `norm_stats.json`; or a released SAT
//! checkpoint (`pretrain_ckpt_light.pt` / a SAT directory) used directly with a config preset.
//!
//! Component sources are local paths (relative to the bundle) or Hugging Face hub ids, which
//! are looked up in the local hub cache (`$HF_HOME/hub`, default `~/.cache/huggingface/hub`);
//! nothing is downloaded at run time, and a miss names the files needed and where we looked.

use crate::config::Config;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// File names inside a bundle directory.
pub const CONFIG_FILE: &str = "config.json";
pub const NORM_STATS_FILE: &str = "norm_stats.json";

/// Which component a source string names (decides the files looked for).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Component {
    TextEncoder,
    Tokenizer,
    Vae,
}

impl Component {
    fn what(self) -> &'static str {
        match self {
            Component::TextEncoder => "text encoder",
            Component::Tokenizer => "tokenizer",
            Component::Vae => "VAE",
        }
    }

    /// Files (relative to a hub snapshot) that mark the component, most specific first.
    fn hub_markers(self) -> &'static [&'static str] {
        match self {
            Component::TextEncoder => &["text_encoder/config.json", "config.json"],
            Component::Vae => &["vae/config.json", "config.json"],
            Component::Tokenizer => &[
                "tokenizer/tokenizer.json",
                "tokenizer/spiece.model",
                "tokenizer.json",
                "spiece.model",
            ],
        }
    }
}

/// Whether `s` has the shape of a hub repo id (`org/name`).
fn looks_like_hub_id(s: &str) -> bool {
    let parts: Vec<&str> = s.split('/').collect();
    parts.len() == 2
        && parts.iter().all(|p| {
            !p.is_empty()
                && !p.starts_with('.')
                && p.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        })
}

/// Resolves a component source to a local path: an existing path (absolute, or relative to
/// `base`), else a hub id found in the local Hugging Face cache.
pub fn resolve_source(source: &str, base: &Path, component: Component) -> Result<PathBuf> {
    let direct = Path::new(source);
    let candidates = if direct.is_absolute() {
        vec![direct.to_path_buf()]
    } else {
        vec![base.join(source), direct.to_path_buf()]
    };
    if let Some(p) = candidates.iter().find(|p| p.exists()) {
        return Ok(p.clone());
    }
    if !looks_like_hub_id(source) {
        return Err(Error::msg(format!(
            "{} `{source}`: no such file or directory (looked at {})",
            component.what(),
            candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let cache = hf_hub::Cache::from_env();
    let repo = cache.repo(hf_hub::Repo::model(source.to_string()));
    for marker in component.hub_markers() {
        if let Some(p) = repo.get(marker) {
            return Ok(match component {
                Component::Tokenizer => p,
                _ => p.parent().map(Path::to_path_buf).unwrap_or(p),
            });
        }
    }
    Err(Error::msg(format!(
        "{} `{source}`: not a local path and not in the Hugging Face cache {} (needed one of: {}; videovla does not \
         download at run time: fetch it with `huggingface-cli download {source}` or pass a local directory)",
        component.what(),
        cache.path().join(format!("models--{}", source.replace('/', "--"))).display(),
        component.hub_markers().join(", "),
    )))
}

/// Where the DiT weights are.
#[derive(Debug, Clone, PartialEq)]
pub enum DitWeights {
    /// Our layout (diffusers names + action parameters): one file or shards.
    Safetensors(Vec<PathBuf>),
    /// The released SAT checkpoint (`.pt` file or SAT directory), mapped on load.
    Sat(PathBuf),
}

/// An opened checkpoint bundle with every component resolved to a local path.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub root: PathBuf,
    pub config: Config,
    pub dit: DitWeights,
    pub norm_stats: Option<PathBuf>,
    pub text_encoder: PathBuf,
    pub tokenizer: PathBuf,
    pub vae: PathBuf,
}

/// Overrides for the component sources (CLI `--text-encoder`, `--tokenizer`, `--vae`, `--config`).
#[derive(Debug, Clone, Default)]
pub struct BundleOverrides {
    pub config: Option<String>,
    pub set: Vec<String>,
    pub text_encoder: Option<String>,
    pub tokenizer: Option<String>,
    pub vae: Option<String>,
}

impl Bundle {
    /// Opens a bundle directory, or a released SAT checkpoint (`.pt` file / SAT directory) with
    /// the `videovla-5b` preset (or `--config`).
    pub fn open(path: &Path, o: &BundleOverrides) -> Result<Self> {
        if !path.exists() {
            return Err(Error::checkpoint(path, "no such file or directory"));
        }
        let is_sat = path.is_file() || path.join("latest").is_file();
        let (root, config, dit) = if is_sat {
            let info = crate::checkpoint::inspect(path)?;
            if info.format != crate::checkpoint::Format::SatVideoVla {
                return Err(Error::checkpoint(
                    path,
                    format!("expected a videovla bundle directory or a released SAT VideoVLA checkpoint, found {}", info.format),
                ));
            }
            let name = o.config.as_deref().unwrap_or("videovla-5b");
            let root = path
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("."));
            (
                root,
                Config::load(name, &o.set)?,
                DitWeights::Sat(path.to_path_buf()),
            )
        } else {
            let cfg_path = path.join(CONFIG_FILE);
            if !cfg_path.is_file() {
                return Err(Error::checkpoint(
                    path,
                    format!("not a videovla checkpoint: {CONFIG_FILE} is missing (a bundle holds {CONFIG_FILE}, model.safetensors and {NORM_STATS_FILE})"),
                ));
            }
            let raw: serde_json::Value = crate::error::read_json(&cfg_path)?;
            let class = raw
                .get("_class_name")
                .or_else(|| raw.get("architectures").and_then(|a| a.get(0)));
            if let Some(class) = class {
                return Err(Error::checkpoint(
                    path,
                    format!(
                        "not a videovla checkpoint: its config.json describes a {class} (a videovla \
                         checkpoint's config.json has model/vae/text/diffusion sections; convert a \
                         backbone with `videovla convert`)"
                    ),
                ));
            }
            let source = o
                .config
                .clone()
                .unwrap_or_else(|| cfg_path.display().to_string());
            let config = Config::load(&source, &o.set)?;
            let files = crate::checkpoint::weight_files(path)?;
            (path.to_path_buf(), config, DitWeights::Safetensors(files))
        };
        let need = |over: &Option<String>, cfg: &Option<String>, c: Component| -> Result<PathBuf> {
            let s = over.as_ref().or(cfg.as_ref()).ok_or_else(|| {
                Error::msg(format!(
                    "no {} given: set it in the bundle's config.json or pass --{}",
                    c.what(),
                    match c {
                        Component::TextEncoder => "text-encoder",
                        Component::Tokenizer => "tokenizer",
                        Component::Vae => "vae",
                    }
                ))
            })?;
            resolve_source(s, &root, c)
        };
        let text_encoder = need(&o.text_encoder, &config.text.source, Component::TextEncoder)?;
        let tok_src = o
            .tokenizer
            .clone()
            .or_else(|| config.text.tokenizer.clone());
        let tokenizer = match tok_src {
            Some(s) => resolve_source(&s, &root, Component::Tokenizer)?,
            None => text_encoder.clone(),
        };
        let vae = need(&o.vae, &config.vae.source, Component::Vae)?;
        let ns = root.join(NORM_STATS_FILE);
        Ok(Self {
            norm_stats: ns.is_file().then_some(ns),
            root,
            config,
            dit,
            text_encoder,
            tokenizer,
            vae,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hub_ids_are_recognised() {
        assert!(looks_like_hub_id("google/t5-v1_1-xxl"));
        assert!(looks_like_hub_id("THUDM/CogVideoX-5b-I2V"));
        assert!(!looks_like_hub_id("./vae"));
        assert!(!looks_like_hub_id("/abs/vae"));
        assert!(!looks_like_hub_id("a/b/c"));
    }

    #[test]
    fn missing_sources_name_paths_and_cache() {
        let dir = tempfile::tempdir().unwrap();
        let e = resolve_source("no-such-dir", dir.path(), Component::Vae)
            .unwrap_err()
            .to_string();
        assert!(e.contains("VAE") && e.contains("no-such-dir"), "{e}");
        std::env::set_var("HF_HOME", dir.path());
        let e = resolve_source("org/missing-model", dir.path(), Component::TextEncoder)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("models--org--missing-model") && e.contains("config.json"),
            "{e}"
        );
        std::fs::create_dir_all(dir.path().join("vae")).unwrap();
        assert_eq!(
            resolve_source("vae", dir.path(), Component::Vae).unwrap(),
            dir.path().join("vae")
        );
    }

    #[test]
    fn hub_cache_hits_resolve_to_snapshot_dirs() {
        let dir = tempfile::tempdir().unwrap();
        let repo = dir.path().join("hub").join("models--org--model");
        let snap = repo.join("snapshots").join("abc123");
        std::fs::create_dir_all(snap.join("vae")).unwrap();
        std::fs::write(snap.join("vae/config.json"), "{}").unwrap();
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("refs/main"), "abc123").unwrap();
        let cache = hf_hub::Cache::new(dir.path().join("hub"));
        let got = cache
            .repo(hf_hub::Repo::model("org/model".into()))
            .get("vae/config.json")
            .unwrap();
        assert_eq!(got, snap.join("vae/config.json"));
    }
}
