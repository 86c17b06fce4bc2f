//! Training windows from a `videovla preprocess` latent cache (`data.latent_cache`) and the
//! checks that the cache was built for the recipe: the VAE and T5 (fingerprints), the text
//! length, the window (frames, stride, chunk, action order, latent shape) and the norm stats
//! of its datasets. A mismatch is an error naming the recipe field and both values.

use super::batch::Batch;
use super::config::TrainConfig;
use super::datasets::Datasets;
use super::seed::{self, mix};
use super::source::{Pixels, WindowSource};
use super::text::TextEmbeddings;
use crate::data::latent_cache::{component_fingerprint, sha256_hex, LatentCache, LatentSample};
use crate::data::loader::pick_weighted;
use crate::data::stats::NormStats;
use crate::data::window::WindowSpec;
use crate::util::rng::Rng;
use crate::{Error, Result};
use candle_core::Device;
use std::collections::BTreeSet;
use std::path::Path;

/// The training samples of a latent cache: the cache and, per entry of `Datasets::sets`, the
/// indices of its cached windows whose episode is in that dataset's training split.
pub struct CachedWindows {
    cache: LatentCache,
    per_set: Vec<Vec<usize>>,
    seed: u64,
}

impl CachedWindows {
    /// Sample `k`: a dataset by weight among those with cached training windows, then one of
    /// its windows uniformly.
    fn sample(&self, data: &Datasets, k: u64) -> Result<LatentSample> {
        let mut r = Rng::new(mix(&[self.seed, seed::SAMPLE, k]));
        let w: Vec<f64> = data
            .sets
            .iter()
            .zip(&self.per_set)
            .map(|(s, l)| if l.is_empty() { 0.0 } else { s.weight })
            .collect();
        let d = pick_weighted(&w, r.uniform())
            .ok_or_else(|| Error::msg("the latent cache has no training windows"))?;
        let list = &self.per_set[d];
        self.cache.get(list[r.range(0, list.len())])
    }
}

impl WindowSource for CachedWindows {
    fn batch(
        &mut self,
        data: &mut Datasets,
        _text: &mut TextEmbeddings,
        first: u64,
        n: usize,
        dev: &Device,
        _pixels: Pixels,
    ) -> Result<Batch> {
        let samples = (first..first + n as u64)
            .map(|k| self.sample(data, k))
            .collect::<Result<Vec<_>>>()?;
        Batch::from_cached(&samples, dev)
    }
}

/// The component directories a cache is checked against.
pub struct ComponentDirs<'a> {
    pub vae: &'a Path,
    pub text_encoder: &'a Path,
}

/// Opens `dir` for the recipe `r` (refusing a cache built for something else); only windows
/// of training-split episodes are drawn.
pub fn open(
    r: &TrainConfig,
    data: &Datasets,
    comps: &ComponentDirs,
    dir: &Path,
) -> Result<CachedWindows> {
    let cache = LatentCache::open(dir)?;
    let idx = cache.index();
    let refuse = |field: &str, recipe: &str, cached: &str| {
        Error::msg(format!(
            "data.latent_cache {}: {field} is {recipe} in the recipe but {cached} in the cache \
             (rebuild the cache with `videovla preprocess` or change the recipe)",
            dir.display()
        ))
    };
    // Components are compared by fingerprint (the cache may have been built elsewhere).
    for (field, path, id) in [
        ("config.vae.source", comps.vae, &idx.vae),
        ("config.text.source", comps.text_encoder, &idx.text_encoder),
    ] {
        let fp = component_fingerprint(path)?;
        if fp != id.fingerprint {
            return Err(refuse(
                field,
                &format!("{} (fingerprint {fp})", path.display()),
                &format!("{} (fingerprint {})", id.path, id.fingerprint),
            ));
        }
    }
    let spec = &data.spec;
    let cached_window: Option<WindowSpec> = idx
        .config
        .get("window")
        .cloned()
        .and_then(|w| serde_json::from_value(w).ok());
    let cw = cached_window.unwrap_or_default();
    let s = &idx.shapes;
    let m = &r.config.model;
    let dim = |v: &[usize], i: usize| v.get(i).map_or("?".into(), |x| x.to_string());
    let pairs: [(&str, String, String); 8] = [
        (
            "config.text.max_length",
            r.config.text.max_length.to_string(),
            dim(&s.text, 0),
        ),
        (
            "config.model.sample_frames",
            spec.num_frames.to_string(),
            s.frames.to_string(),
        ),
        (
            "data.window.action_chunk",
            spec.action_chunk.to_string(),
            dim(&s.actions, 0),
        ),
        (
            "data.window.frame_stride",
            spec.frame_stride.to_string(),
            cw.frame_stride.to_string(),
        ),
        (
            "data.window.action_order",
            format!("{:?}", spec.action_order),
            format!("{:?}", cw.action_order),
        ),
        (
            "config.vae.latent_channels",
            r.config.vae.latent_channels.to_string(),
            dim(&s.latent, 0),
        ),
        (
            "config.model.sample_height",
            m.sample_height.to_string(),
            dim(&s.latent, 2),
        ),
        (
            "config.model.sample_width",
            m.sample_width.to_string(),
            dim(&s.latent, 3),
        ),
    ];
    for (field, a, b) in pairs {
        if a != b {
            return Err(refuse(field, &a, &b));
        }
    }
    // The cache's norm stats are those of its datasets, hashed as `videovla preprocess` does.
    let names: BTreeSet<&str> = idx.samples.iter().map(|x| x.dataset.as_str()).collect();
    let mut used = NormStats::new();
    for n in &names {
        let set = data.sets.iter().find(|s| s.ds.name == *n).ok_or_else(|| {
            Error::msg(format!(
                "data.latent_cache {}: holds dataset `{n}`, which the recipe's data.datasets do not list",
                dir.display()
            ))
        })?;
        if let Some(st) = data.stats.get(&set.stats_key) {
            used.insert(n.to_string(), st.clone());
        }
    }
    let bytes = serde_json::to_vec(&used).map_err(|e| Error::msg(e.to_string()))?;
    let hash = sha256_hex(&bytes)[..16].to_string();
    if hash != idx.norm_stats_hash {
        return Err(refuse(
            "data.norm_stats",
            &format!("norm-stats hash {hash}"),
            &format!("norm-stats hash {}", idx.norm_stats_hash),
        ));
    }
    if (r.config.vae.scaling_factor - idx.scaling_factor).abs() > f64::EPSILON {
        tracing::info!(
            "data.latent_cache: the cache's VAE scaling_factor is {}, the recipe's \
             config.vae.scaling_factor {} scales the (unscaled) cached posterior",
            idx.scaling_factor,
            r.config.vae.scaling_factor
        );
    }
    let per_set: Vec<Vec<usize>> = data
        .sets
        .iter()
        .map(|set| {
            idx.samples
                .iter()
                .enumerate()
                .filter(|(_, x)| x.dataset == set.ds.name && set.train.contains(&x.episode))
                .map(|(i, _)| i)
                .collect()
        })
        .collect();
    let n: usize = per_set.iter().map(Vec::len).sum();
    if n == 0 {
        return Err(Error::msg(format!(
            "data.latent_cache {}: none of its {} windows is from a training-split episode",
            dir.display(),
            idx.samples.len()
        )));
    }
    tracing::info!(
        "data.latent_cache {}: training on {n} of its {} windows (the rest are held out or \
         from datasets not in the mixture); validation is encoded on the fly",
        dir.display(),
        idx.samples.len()
    );
    Ok(CachedWindows {
        cache,
        per_set,
        seed: r.seed,
    })
}
