//! Hugging Face hub sources: `org/name[@revision][:subfolder]` resolved to a local directory.
//!
//! Order: the local Hugging Face cache (`$HF_HUB_CACHE`, else `$HUGGINGFACE_HUB_CACHE`, else
//! `$HF_HOME/hub`, else `~/.cache/huggingface/hub`; the `models--org--name/snapshots/<rev>/`
//! layout with `refs/<revision>`), then a download with hf-hub's blocking client (feature `hub`)
//! unless offline (`HF_HUB_OFFLINE=1` or [`HubOptions::offline`]). Only the files a component
//! needs are fetched: its `config.json`, the safetensors index and the shards it names (or the
//! single weights file), or the tokenizer files. A miss names each file, the repo and revision,
//! and the cache directory looked in.
//!
//! This is the only module that may reach the network; model code only sees local paths.

use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// `HF_HUB_OFFLINE` (huggingface_hub): "1"/"true"/"yes"/"on" disables downloads.
pub const OFFLINE_ENV: &str = "HF_HUB_OFFLINE";
/// The default revision.
pub const MAIN: &str = "main";

/// Where to look and whether to download.
#[derive(Debug, Clone)]
pub struct HubOptions {
    /// The hub cache directory (holding `models--org--name/`).
    pub cache_dir: PathBuf,
    /// Never download: resolve from the cache only.
    pub offline: bool,
    /// Draw a download progress bar on stderr.
    pub progress: bool,
}

impl Default for HubOptions {
    fn default() -> Self {
        Self::from_env()
    }
}

/// huggingface_hub's truthy environment values.
fn truthy(v: &str) -> bool {
    matches!(
        v.trim().to_ascii_lowercase().as_str(),
        "1" | "true" | "yes" | "on"
    )
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| truthy(&v))
}

impl HubOptions {
    /// Cache directory and offline flag from the environment, as huggingface_hub reads them.
    pub fn from_env() -> Self {
        let var = |n: &str| {
            std::env::var_os(n)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        let cache_dir = var("HF_HUB_CACHE")
            .or_else(|| var("HUGGINGFACE_HUB_CACHE"))
            .or_else(|| var("HF_HOME").map(|h| h.join("hub")))
            .or_else(|| var("XDG_CACHE_HOME").map(|c| c.join("huggingface").join("hub")))
            .unwrap_or_else(|| {
                var("HOME")
                    .unwrap_or_else(|| PathBuf::from("."))
                    .join(".cache")
                    .join("huggingface")
                    .join("hub")
            });
        Self {
            cache_dir,
            offline: env_flag(OFFLINE_ENV),
            progress: true,
        }
    }
}

/// A parsed hub source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HubId {
    pub repo: String,
    pub revision: String,
    /// Explicit subfolder (`:sub`); None = the component's usual subfolder, then the root.
    pub subfolder: Option<String>,
}

impl std::fmt::Display for HubId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}@{}", self.repo, self.revision)?;
        if let Some(s) = &self.subfolder {
            write!(f, ":{s}")?;
        }
        Ok(())
    }
}

fn valid_part(p: &str) -> bool {
    !p.is_empty()
        && !p.starts_with('.')
        && p.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

/// Parses `org/name[@revision][:subfolder]`; None when `s` does not have that shape.
pub fn parse_hub_id(s: &str) -> Option<HubId> {
    let (head, sub) = match s.split_once(':') {
        Some((h, sub)) => (h, Some(sub)),
        None => (s, None),
    };
    let (repo, rev) = match head.split_once('@') {
        Some((r, v)) => (r, Some(v)),
        None => (head, None),
    };
    let parts: Vec<&str> = repo.split('/').collect();
    if parts.len() != 2 || !parts.iter().all(|p| valid_part(p)) {
        return None;
    }
    if rev.is_some_and(|r| r.is_empty() || (r.contains('/') && !r.starts_with("refs/"))) {
        return None;
    }
    let subfolder = match sub {
        Some(sub) => {
            let sub = sub.trim_matches('/');
            if sub.is_empty() || !sub.split('/').all(valid_part) {
                return None;
            }
            Some(sub.to_string())
        }
        None => None,
    };
    Some(HubId {
        repo: repo.to_string(),
        revision: rev.unwrap_or(MAIN).to_string(),
        subfolder,
    })
}

/// What a source must provide.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(not(feature = "hub"), allow(dead_code))]
pub enum Kind {
    /// A model directory: `config.json` + weights (`<stem>.safetensors.index.json` and its
    /// shards, or `<stem>.safetensors`), under the default subfolder, else the root.
    Model {
        default_subfolder: Option<&'static str>,
        /// Weight file stems, most preferred first (`model`, `diffusion_pytorch_model`).
        stems: &'static [&'static str],
        /// Extra files fetched when the repo has them (e.g. `norm_stats.json`).
        optional: &'static [&'static str],
    },
    /// A tokenizer: `tokenizer.json` or `spiece.model` (+ `tokenizer_config.json`,
    /// `special_tokens_map.json` when present). Resolves to the file.
    Tokenizer,
}

const TOKENIZER_FILES: &[&str] = &["tokenizer.json", "spiece.model"];
#[cfg_attr(not(feature = "hub"), allow(dead_code))]
const TOKENIZER_EXTRAS: &[&str] = &["tokenizer_config.json", "special_tokens_map.json"];
const CONFIG: &str = "config.json";

impl Kind {
    fn subfolders(self, id: &HubId) -> Vec<String> {
        if let Some(s) = &id.subfolder {
            return vec![s.clone()];
        }
        let default = match self {
            Kind::Model {
                default_subfolder, ..
            } => default_subfolder,
            Kind::Tokenizer => Some("tokenizer"),
        };
        default
            .iter()
            .map(|s| s.to_string())
            .chain([String::new()])
            .collect()
    }

    /// The human list of files needed under `sub` (for error messages).
    fn describe(self, sub: &str) -> Vec<String> {
        let j = |f: &str| join(sub, f);
        match self {
            Kind::Model { stems, .. } => {
                let mut v = vec![j(CONFIG)];
                for s in stems {
                    v.push(format!(
                        "{} (+ the shards it names) or {}",
                        j(&format!("{s}.safetensors.index.json")),
                        j(&format!("{s}.safetensors"))
                    ));
                }
                v
            }
            Kind::Tokenizer => vec![TOKENIZER_FILES
                .iter()
                .map(|f| j(f))
                .collect::<Vec<_>>()
                .join(" or ")],
        }
    }
}

fn join(sub: &str, f: &str) -> String {
    if sub.is_empty() {
        f.to_string()
    } else {
        format!("{sub}/{f}")
    }
}

/// The shard file names of a safetensors index (`weight_map` values), sorted, deduplicated.
fn index_shards(index: &Path) -> Result<Vec<String>> {
    let v: serde_json::Value = crate::error::read_json(index)?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| {
            Error::msg(format!(
                "{}: not a safetensors index (no `weight_map` object)",
                index.display()
            ))
        })?;
    let mut shards: Vec<String> = map
        .values()
        .filter_map(|s| s.as_str().map(str::to_string))
        .collect();
    shards.sort();
    shards.dedup();
    Ok(shards)
}

/// Where the repo's files sit in the cache.
fn repo_cache_dir(opts: &HubOptions, id: &HubId) -> PathBuf {
    opts.cache_dir
        .join(format!("models--{}", id.repo.replace('/', "--")))
}

fn cache_repo(opts: &HubOptions, id: &HubId) -> hf_hub::CacheRepo {
    hf_hub::Cache::new(opts.cache_dir.clone()).repo(hf_hub::Repo::with_revision(
        id.repo.clone(),
        hf_hub::RepoType::Model,
        id.revision.clone(),
    ))
}

/// Result of a cache probe of one subfolder.
enum Probe {
    /// Everything present: the resolved path.
    Hit(PathBuf),
    /// The marker file is there but these are missing.
    Partial(Vec<String>),
    /// Not there at all.
    Miss,
}

fn probe_cache(opts: &HubOptions, id: &HubId, kind: Kind, sub: &str) -> Result<Probe> {
    let repo = cache_repo(opts, id);
    match kind {
        Kind::Tokenizer => {
            for f in TOKENIZER_FILES {
                if let Some(p) = repo.get(&join(sub, f)) {
                    return Ok(Probe::Hit(p));
                }
            }
            Ok(Probe::Miss)
        }
        Kind::Model { stems, .. } => {
            let Some(cfg) = repo.get(&join(sub, CONFIG)) else {
                return Ok(Probe::Miss);
            };
            let dir = cfg.parent().map(Path::to_path_buf).unwrap_or_default();
            let mut missing = Vec::new();
            for stem in stems {
                let idx = format!("{stem}.safetensors.index.json");
                if let Some(ip) = repo.get(&join(sub, &idx)) {
                    let gone: Vec<String> = index_shards(&ip)?
                        .into_iter()
                        .filter(|s| !dir.join(s).is_file())
                        .map(|s| join(sub, &s))
                        .collect();
                    if gone.is_empty() {
                        return Ok(Probe::Hit(dir));
                    }
                    missing = gone;
                    continue;
                }
                if repo
                    .get(&join(sub, &format!("{stem}.safetensors")))
                    .is_some()
                {
                    return Ok(Probe::Hit(dir));
                }
            }
            if missing.is_empty() {
                missing = kind.describe(sub).into_iter().skip(1).collect();
            }
            Ok(Probe::Partial(missing))
        }
    }
}

/// Resolves a hub source to a local path (a model directory, or the tokenizer file): the cache
/// first, then a download (unless offline). `what` names the component in messages.
pub fn resolve(id: &HubId, kind: Kind, what: &str, opts: &HubOptions) -> Result<PathBuf> {
    let subs = kind.subfolders(id);
    let mut partial = None;
    for sub in &subs {
        match probe_cache(opts, id, kind, sub)? {
            Probe::Hit(p) => {
                tracing::debug!("{what} {id}: cache hit {}", p.display());
                return Ok(p);
            }
            Probe::Partial(m) if partial.is_none() => partial = Some((sub.clone(), m)),
            _ => {}
        }
    }
    let looked = repo_cache_dir(opts, id);
    let needed = || -> String {
        match &partial {
            Some((_, m)) => m.join(", "),
            None => subs
                .iter()
                .map(|s| kind.describe(s).join(", "))
                .collect::<Vec<_>>()
                .join("; or "),
        }
    };
    if opts.offline {
        return Err(Error::msg(format!(
            "{what} `{id}`: not in the Hugging Face cache and downloads are off ({OFFLINE_ENV}=1 or \
             --offline). Needed from {} (revision {}): {}. Looked in {} (snapshots/<commit>/ via \
             refs/{}); cache root {} (from HF_HUB_CACHE / HF_HOME). Fetch it where there is \
             network (`huggingface-cli download {}`) or pass a local directory",
            id.repo,
            id.revision,
            needed(),
            looked.display(),
            id.revision,
            opts.cache_dir.display(),
            id.repo,
        )));
    }
    download(id, kind, what, opts, &subs).map_err(|e| {
        Error::msg(format!(
            "{what} `{id}`: not in the Hugging Face cache and the download failed: {e}. Needed \
             from {} (revision {}): {}. Looked in {} (cache root {}); set {OFFLINE_ENV}=1 to \
             skip the network, or fetch it where there is network (`huggingface-cli download {}`)",
            id.repo,
            id.revision,
            needed(),
            looked.display(),
            opts.cache_dir.display(),
            id.repo,
        ))
    })
}

#[cfg(not(feature = "hub"))]
fn download(_: &HubId, _: Kind, _: &str, _: &HubOptions, _: &[String]) -> Result<PathBuf> {
    Err(Error::msg(
        "this build has no hub client (built without the `hub` feature)",
    ))
}

/// hf-hub download progress on an indicatif bar.
#[cfg(feature = "hub")]
struct Bar {
    show: bool,
    bar: Option<indicatif::ProgressBar>,
}

#[cfg(feature = "hub")]
impl hf_hub::api::Progress for Bar {
    fn init(&mut self, size: usize, filename: &str) {
        if !self.show {
            return;
        }
        let bar = indicatif::ProgressBar::new(size as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} eta {eta}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_message(filename.to_string());
        self.bar = Some(bar);
    }

    fn update(&mut self, size: usize) {
        if let Some(b) = &self.bar {
            b.inc(size as u64);
        }
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}

#[cfg(feature = "hub")]
fn download(
    id: &HubId,
    kind: Kind,
    what: &str,
    opts: &HubOptions,
    subs: &[String],
) -> Result<PathBuf> {
    let token = std::env::var("HF_TOKEN")
        .ok()
        .filter(|t| !t.is_empty())
        .or_else(|| hf_hub::Cache::from_env().token());
    let mut builder = hf_hub::api::sync::ApiBuilder::from_env()
        .with_cache_dir(opts.cache_dir.clone())
        .with_token(token)
        .with_progress(false);
    if let Ok(ep) = std::env::var("HF_ENDPOINT") {
        builder = builder.with_endpoint(ep);
    }
    let api = builder.build().map_err(|e| Error::msg(e.to_string()))?;
    let repo = api.repo(hf_hub::Repo::with_revision(
        id.repo.clone(),
        hf_hub::RepoType::Model,
        id.revision.clone(),
    ));
    // One listing request: which of the candidate files exist (no guessing by 404s).
    let info = repo
        .info()
        .map_err(|e| Error::msg(format!("listing {}: {e}", id.repo)))?;
    let have: std::collections::HashSet<&str> =
        info.siblings.iter().map(|s| s.rfilename.as_str()).collect();
    let fetch = |name: &str| -> Result<PathBuf> {
        let bar = Bar {
            show: opts.progress,
            bar: None,
        };
        tracing::info!("{what} {id}: downloading {name}");
        repo.download_with_progress(name, bar)
            .map_err(|e| Error::msg(format!("{name}: {e}")))
    };
    for sub in subs {
        match kind {
            Kind::Tokenizer => {
                let Some(main) = TOKENIZER_FILES
                    .iter()
                    .map(|f| join(sub, f))
                    .find(|f| have.contains(f.as_str()))
                else {
                    continue;
                };
                for extra in TOKENIZER_EXTRAS {
                    let f = join(sub, extra);
                    if have.contains(f.as_str()) {
                        fetch(&f)?;
                    }
                }
                return fetch(&main);
            }
            Kind::Model {
                stems, optional, ..
            } => {
                let cfg = join(sub, CONFIG);
                if !have.contains(cfg.as_str()) {
                    continue;
                }
                let dir = fetch(&cfg)?
                    .parent()
                    .map(Path::to_path_buf)
                    .unwrap_or_default();
                let mut got_weights = false;
                for stem in stems {
                    let idx = join(sub, &format!("{stem}.safetensors.index.json"));
                    let single = join(sub, &format!("{stem}.safetensors"));
                    if have.contains(idx.as_str()) {
                        let ip = fetch(&idx)?;
                        for shard in index_shards(&ip)? {
                            fetch(&join(sub, &shard))?;
                        }
                        got_weights = true;
                        break;
                    }
                    if have.contains(single.as_str()) {
                        fetch(&single)?;
                        got_weights = true;
                        break;
                    }
                }
                if !got_weights {
                    return Err(Error::msg(format!(
                        "{} has {cfg} but no safetensors weights ({})",
                        id.repo,
                        kind.describe(sub).join(", ")
                    )));
                }
                for o in optional {
                    let f = join(sub, o);
                    if have.contains(f.as_str()) {
                        fetch(&f)?;
                    }
                }
                return Ok(dir);
            }
        }
    }
    Err(Error::msg(format!(
        "the repo has none of: {}",
        subs.iter()
            .map(|s| kind.describe(s).join(", "))
            .collect::<Vec<_>>()
            .join("; ")
    )))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A fake hub cache: `models--org--name/snapshots/<rev>/...` + `refs/main` (also used by
    /// bundle.rs's tests).
    pub(crate) fn fake_repo(
        cache: &Path,
        repo: &str,
        rev: &str,
        files: &[(&str, &str)],
    ) -> PathBuf {
        let root = cache.join(format!("models--{}", repo.replace('/', "--")));
        let snap = root.join("snapshots").join(rev);
        for (f, body) in files {
            let p = snap.join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, body).unwrap();
        }
        std::fs::create_dir_all(root.join("refs")).unwrap();
        std::fs::write(root.join("refs").join(MAIN), rev).unwrap();
        snap
    }

    fn opts(cache: &Path, offline: bool) -> HubOptions {
        HubOptions {
            cache_dir: cache.to_path_buf(),
            offline,
            progress: false,
        }
    }

    const VAE: Kind = Kind::Model {
        default_subfolder: Some("vae"),
        stems: &["diffusion_pytorch_model"],
        optional: &[],
    };

    #[test]
    fn ids_parse_with_revision_and_subfolder() {
        assert_eq!(
            parse_hub_id("THUDM/CogVideoX-5b-I2V:vae"),
            Some(HubId {
                repo: "THUDM/CogVideoX-5b-I2V".into(),
                revision: MAIN.into(),
                subfolder: Some("vae".into())
            })
        );
        let id = parse_hub_id("google/t5-v1_1-xxl@abc123").unwrap();
        assert_eq!((id.revision.as_str(), id.subfolder), ("abc123", None));
        for bad in [
            "./vae", "/abs/vae", "a/b/c", "vae", "a/b:", "a/b:../x", "a/.b", "a/b@",
        ] {
            assert_eq!(parse_hub_id(bad), None, "{bad}");
        }
    }

    #[test]
    fn cache_hits_resolve_subfolder_and_sharded_weights() {
        let dir = tempfile::tempdir().unwrap();
        let index =
            r#"{"metadata": {}, "weight_map": {"a": "m-1.safetensors", "b": "m-2.safetensors"}}"#;
        let snap = fake_repo(
            dir.path(),
            "org/pipe",
            "abc123",
            &[
                ("vae/config.json", "{}"),
                ("vae/diffusion_pytorch_model.safetensors", ""),
                ("text_encoder/config.json", "{}"),
                ("text_encoder/model.safetensors.index.json", index),
                ("text_encoder/m-1.safetensors", ""),
                ("text_encoder/m-2.safetensors", ""),
                ("tokenizer/spiece.model", ""),
            ],
        );
        let o = opts(dir.path(), true);
        let id = parse_hub_id("org/pipe").unwrap();
        assert_eq!(resolve(&id, VAE, "VAE", &o).unwrap(), snap.join("vae"));
        let te = Kind::Model {
            default_subfolder: Some("text_encoder"),
            stems: &["model"],
            optional: &[],
        };
        assert_eq!(
            resolve(&id, te, "text encoder", &o).unwrap(),
            snap.join("text_encoder")
        );
        assert_eq!(
            resolve(&id, Kind::Tokenizer, "tokenizer", &o).unwrap(),
            snap.join("tokenizer/spiece.model")
        );
        // Explicit subfolder.
        let id = parse_hub_id("org/pipe:vae").unwrap();
        assert_eq!(resolve(&id, VAE, "VAE", &o).unwrap(), snap.join("vae"));
    }

    #[test]
    fn offline_misses_name_files_repo_revision_and_cache() {
        let dir = tempfile::tempdir().unwrap();
        let o = opts(dir.path(), true);
        let id = parse_hub_id("org/missing").unwrap();
        let e = resolve(&id, VAE, "VAE", &o).unwrap_err().to_string();
        for want in [
            "org/missing",
            "revision main",
            "vae/config.json",
            "vae/diffusion_pytorch_model.safetensors.index.json",
            "diffusion_pytorch_model.safetensors",
            "models--org--missing",
            "HF_HUB_OFFLINE",
        ] {
            assert!(e.contains(want), "missing `{want}` in: {e}");
        }
        // A shard missing from an otherwise cached repo is named.
        let index = r#"{"weight_map": {"a": "m-1.safetensors", "b": "m-2.safetensors"}}"#;
        fake_repo(
            dir.path(),
            "org/half",
            "r1",
            &[
                ("config.json", "{}"),
                ("model.safetensors.index.json", index),
                ("m-1.safetensors", ""),
            ],
        );
        let ck = Kind::Model {
            default_subfolder: None,
            stems: &["model"],
            optional: &[],
        };
        let e = resolve(&parse_hub_id("org/half").unwrap(), ck, "checkpoint", &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("m-2.safetensors") && !e.contains("m-1.safetensors"),
            "{e}"
        );
        // Another revision than the cached one is a miss.
        let e = resolve(&parse_hub_id("org/half@v2").unwrap(), ck, "checkpoint", &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("revision v2"), "{e}");
    }

    #[test]
    fn env_flags_parse_like_huggingface_hub() {
        // Only the parser (the process environment is shared by parallel tests).
        for (v, want) in [
            ("1", true),
            ("TRUE", true),
            (" on", true),
            ("0", false),
            ("", false),
        ] {
            assert_eq!(truthy(v), want, "{v:?}");
        }
    }
}
