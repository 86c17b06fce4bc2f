//! A videovla checkpoint bundle: a directory with `config.json` (the videovla [`Config`], which
//! also says where the text encoder, tokenizer and VAE come from), the DiT weights
//! (`model.safetensors`, or shards + index) and `norm_stats.json`; or a released SAT
//! checkpoint (`pretrain_ckpt_light.pt` / a SAT directory) used directly with a config preset.
//!
//! Component sources (and the checkpoint itself) are local paths (relative to the bundle) or
//! Hugging Face hub ids `org/name[@revision][:subfolder]`, resolved by [`hub`]: local
//! path, then the hub cache (`$HF_HUB_CACHE` / `$HF_HOME/hub`), then a download of only the
//! needed files unless offline (`HF_HUB_OFFLINE=1`, `--offline`); a miss names the files needed,
//! the repo and revision, and where we looked.

pub mod hub;

use self::hub::{HubId, HubOptions, Kind};
use crate::config::Config;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// File names inside a bundle directory.
pub const CONFIG_FILE: &str = "config.json";
pub const NORM_STATS_FILE: &str = "norm_stats.json";

/// The robot id the released `sample_video_action.py` passes (it uses `action_dim`, 7).
pub const RELEASED_ROBOT_ID: u32 = 7;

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

    /// What the hub must provide for the component (default subfolder of a diffusers
    /// pipeline repo, then the repo root).
    fn hub_kind(self) -> Kind {
        match self {
            Component::TextEncoder => Kind::Model {
                default_subfolder: Some("text_encoder"),
                stems: &["model"],
                optional: &[],
            },
            Component::Vae => Kind::Model {
                default_subfolder: Some("vae"),
                stems: &["diffusion_pytorch_model"],
                optional: &[],
            },
            Component::Tokenizer => Kind::Tokenizer,
        }
    }
}

/// A videovla bundle on the hub: `config.json`, `model.safetensors` (or index + shards) and,
/// when the repo has it, `norm_stats.json`.
const BUNDLE_KIND: Kind = Kind::Model {
    default_subfolder: None,
    stems: &["model"],
    optional: &[NORM_STATS_FILE],
};

/// Whether `s` has the shape of a hub repo id (`org/name[@rev][:subfolder]`).
#[cfg(test)]
fn looks_like_hub_id(s: &str) -> bool {
    hub::parse_hub_id(s).is_some()
}

/// Resolves a component source to a local path: an existing path (absolute, or relative to
/// `base`), else a hub id (cache, then download unless offline), with the environment's
/// [`HubOptions`].
pub fn resolve_source(source: &str, base: &Path, component: Component) -> Result<PathBuf> {
    resolve_source_with(source, base, component, &HubOptions::from_env())
}

/// [`resolve_source`] with explicit hub options.
pub fn resolve_source_with(
    source: &str,
    base: &Path,
    component: Component,
    opts: &HubOptions,
) -> Result<PathBuf> {
    let direct = Path::new(source);
    let candidates = if direct.is_absolute() {
        vec![direct.to_path_buf()]
    } else {
        vec![base.join(source), direct.to_path_buf()]
    };
    if let Some(p) = candidates.iter().find(|p| p.exists()) {
        return Ok(p.clone());
    }
    let Some(id) = hub::parse_hub_id(source) else {
        return Err(Error::msg(format!(
            "{} `{source}`: no such file or directory (looked at {})",
            component.what(),
            candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    };
    hub::resolve(&id, component.hub_kind(), component.what(), opts)
}

/// The hub repo a resolved bundle root came from, when it sits in the hub cache
/// (`.../models--org--name/snapshots/<commit>`), so relative component sources of a hub bundle
/// (`"vae": "vae"`) resolve to the same repo and commit.
fn hub_origin(root: &Path, opts: &HubOptions) -> Option<HubId> {
    let rel = root.strip_prefix(&opts.cache_dir).ok()?;
    let parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    match parts.as_slice() {
        [repo, snap, commit] if snap == "snapshots" => {
            let name = repo.strip_prefix("models--")?.replacen("--", "/", 1);
            Some(HubId {
                repo: name,
                revision: commit.clone(),
                subfolder: None,
            })
        }
        _ => None,
    }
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
    /// the `videovla-5b` preset (or `--config`), with the environment's [`HubOptions`].
    pub fn open(path: &Path, o: &BundleOverrides) -> Result<Self> {
        Self::open_with(path, o, &HubOptions::from_env())
    }

    /// [`Bundle::open`] with explicit hub options; `path` may be a hub id of a videovla bundle
    /// repo (`org/name[@rev]`; config.json, model.safetensors or shards, norm_stats.json).
    pub fn open_with(path: &Path, o: &BundleOverrides, hub_opts: &HubOptions) -> Result<Self> {
        let resolved;
        let path = match path.to_str().and_then(hub::parse_hub_id) {
            Some(id) if !path.exists() => {
                resolved = hub::resolve(&id, BUNDLE_KIND, "checkpoint", hub_opts)?;
                resolved.as_path()
            }
            _ => path,
        };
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
        let origin = hub_origin(&root, hub_opts);
        let by_source = |s: &str, c: Component| -> Result<PathBuf> {
            match &origin {
                // A relative source of a hub bundle missing locally: the same repo and commit,
                // as a subfolder (a tokenizer file names its folder).
                Some(id)
                    if Path::new(s).is_relative()
                        && !root.join(s).exists()
                        && hub::parse_hub_id(s).is_none() =>
                {
                    let mut sub = Path::new(s.trim_matches('/'));
                    if c == Component::Tokenizer && sub.extension().is_some() {
                        sub = sub.parent().unwrap_or(Path::new(""));
                    }
                    let sub = sub.to_string_lossy().into_owned();
                    let id = HubId {
                        subfolder: (!sub.is_empty()).then_some(sub),
                        ..id.clone()
                    };
                    hub::resolve(&id, c.hub_kind(), c.what(), hub_opts)
                }
                _ => resolve_source_with(s, &root, c, hub_opts),
            }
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
            by_source(s, c)
        };
        let text_encoder = need(&o.text_encoder, &config.text.source, Component::TextEncoder)?;
        let tok_src = o
            .tokenizer
            .clone()
            .or_else(|| config.text.tokenizer.clone());
        let tokenizer = match tok_src {
            Some(s) => by_source(&s, Component::Tokenizer)?,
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
    use super::hub::tests::fake_repo;
    use super::*;

    /// Offline options on a tempdir cache: no test touches the network or the environment.
    fn offline(cache: &Path) -> HubOptions {
        HubOptions {
            cache_dir: cache.to_path_buf(),
            offline: true,
            progress: false,
        }
    }

    #[test]
    fn hub_ids_are_recognised() {
        assert!(looks_like_hub_id("google/t5-v1_1-xxl"));
        assert!(looks_like_hub_id("THUDM/CogVideoX-5b-I2V"));
        assert!(looks_like_hub_id("THUDM/CogVideoX-5b-I2V:vae"));
        assert!(!looks_like_hub_id("./vae"));
        assert!(!looks_like_hub_id("/abs/vae"));
        assert!(!looks_like_hub_id("a/b/c"));
    }

    #[test]
    fn missing_sources_name_paths_and_cache() {
        let dir = tempfile::tempdir().unwrap();
        let o = offline(&dir.path().join("hub"));
        let e = resolve_source_with("no-such-dir", dir.path(), Component::Vae, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("VAE") && e.contains("no-such-dir"), "{e}");
        let e = resolve_source_with("org/missing-model", dir.path(), Component::TextEncoder, &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("models--org--missing-model")
                && e.contains("text_encoder/config.json")
                && e.contains("model.safetensors.index.json")
                && e.contains("revision main")
                && e.contains("HF_HUB_OFFLINE"),
            "{e}"
        );
        std::fs::create_dir_all(dir.path().join("vae")).unwrap();
        assert_eq!(
            resolve_source_with("vae", dir.path(), Component::Vae, &o).unwrap(),
            dir.path().join("vae")
        );
    }

    #[test]
    fn hub_cache_hits_resolve_to_snapshot_dirs() {
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("hub");
        let snap = fake_repo(
            &cache,
            "org/model",
            "abc123",
            &[
                ("vae/config.json", "{}"),
                ("vae/diffusion_pytorch_model.safetensors", ""),
                ("tokenizer/tokenizer.json", "{}"),
            ],
        );
        let o = offline(&cache);
        let base = dir.path();
        assert_eq!(
            resolve_source_with("org/model", base, Component::Vae, &o).unwrap(),
            snap.join("vae")
        );
        assert_eq!(
            resolve_source_with("org/model", base, Component::Tokenizer, &o).unwrap(),
            snap.join("tokenizer/tokenizer.json")
        );
        // The config.json alone (weights not cached) is not a hit: the weights are named.
        fake_repo(&cache, "org/cfg-only", "r", &[("vae/config.json", "{}")]);
        let e = resolve_source_with("org/cfg-only", base, Component::Vae, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("vae/diffusion_pytorch_model.safetensors"), "{e}");
        // A local path wins over the hub id.
        std::fs::create_dir_all(base.join("org/model")).unwrap();
        assert_eq!(
            resolve_source_with("org/model", base, Component::Vae, &o).unwrap(),
            base.join("org/model")
        );
    }

    #[test]
    fn hub_origin_of_snapshot_roots() {
        let o = offline(Path::new("/c/hub"));
        let id = hub_origin(Path::new("/c/hub/models--org--a--b/snapshots/abc"), &o).unwrap();
        assert_eq!(
            (id.repo.as_str(), id.revision.as_str()),
            ("org/a--b", "abc")
        );
        assert!(hub_origin(Path::new("/c/hub/models--org--a/refs"), &o).is_none());
        assert!(hub_origin(Path::new("/elsewhere/x"), &o).is_none());
    }

    #[test]
    fn bundle_checkpoint_from_the_hub_cache() {
        // The tiny bundle's files copied into a fake cache snapshot; its relative component
        // sources resolve inside the same snapshot.
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tiny-videovla");
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("hub");
        let snap = cache.join("models--org--tiny/snapshots/c0ffee");
        copy_dir(&tiny, &snap);
        std::fs::create_dir_all(cache.join("models--org--tiny/refs")).unwrap();
        std::fs::write(cache.join("models--org--tiny/refs/main"), "c0ffee").unwrap();
        let o = offline(&cache);
        let b = Bundle::open_with(Path::new("org/tiny"), &BundleOverrides::default(), &o).unwrap();
        assert_eq!(b.root, snap);
        assert!(b.vae.starts_with(&snap) && b.text_encoder.starts_with(&snap));
        assert_eq!(b.norm_stats, Some(snap.join(NORM_STATS_FILE)));
        let e = Bundle::open_with(Path::new("org/absent"), &BundleOverrides::default(), &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("checkpoint") && e.contains("model.safetensors"),
            "{e}"
        );
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let dst = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy_dir(&e.path(), &dst);
            } else {
                std::fs::copy(e.path(), dst).unwrap();
            }
        }
    }
}
