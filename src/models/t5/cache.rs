//! On-disk cache of instruction embeddings, so that training and repeated prediction run T5-XXL
//! once per instruction.
//!
//! One safetensors file per entry, named by the SHA-256 of (model id, instruction, max length,
//! dtype), holding `embedding [max_length, d_model]`; the key fields are repeated in the file's
//! metadata and checked on read. Writes go to a temporary file in the same directory and are
//! renamed into place, so readers never see a partial file and concurrent writers are safe.

use crate::{checkpoint, Error, Result};
use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Bumped when the file layout or the key changes.
pub const CACHE_FORMAT: &str = "videovla-t5-embedding-v1";
const TENSOR: &str = "embedding";

/// A cache directory.
#[derive(Debug, Clone)]
pub struct EmbeddingCache {
    dir: PathBuf,
}

/// What identifies one cached embedding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CacheKey<'a> {
    pub model_id: &'a str,
    pub instruction: &'a str,
    pub max_length: usize,
    pub dtype: DType,
}

impl CacheKey<'_> {
    fn metadata(&self) -> HashMap<String, String> {
        HashMap::from([
            ("format".to_string(), CACHE_FORMAT.to_string()),
            ("model_id".to_string(), self.model_id.to_string()),
            ("instruction".to_string(), self.instruction.to_string()),
            ("max_length".to_string(), self.max_length.to_string()),
            ("dtype".to_string(), self.dtype.as_str().to_string()),
        ])
    }

    /// Hex SHA-256 over length-prefixed fields (no separator ambiguity).
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        for field in [
            CACHE_FORMAT,
            self.model_id,
            self.instruction,
            &self.max_length.to_string(),
            self.dtype.as_str(),
        ] {
            h.update((field.len() as u64).to_le_bytes());
            h.update(field.as_bytes());
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

impl EmbeddingCache {
    /// Opens (creating if needed) a cache directory.
    pub fn open(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn path(&self, key: &CacheKey) -> PathBuf {
        self.dir.join(format!("{}.safetensors", key.digest()))
    }

    /// The cached `[max_length, d_model]` embedding, or `None` on a miss. Unreadable or
    /// mismatching files count as misses (and are overwritten by the next `put`).
    pub fn get(&self, key: &CacheKey, device: &Device) -> Result<Option<Tensor>> {
        let path = self.path(key);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        match Self::decode(&bytes, key, device) {
            Ok(t) => Ok(Some(t)),
            Err(why) => {
                tracing::warn!("embedding cache: ignoring {}: {why}", path.display());
                Ok(None)
            }
        }
    }

    fn decode(
        bytes: &[u8],
        key: &CacheKey,
        device: &Device,
    ) -> std::result::Result<Tensor, String> {
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
        let want = key.metadata();
        let have = meta.metadata().clone().unwrap_or_default();
        if have != want {
            return Err(format!(
                "metadata {:?} does not match the key (model `{}`, max_length {})",
                have.get("model_id"),
                key.model_id,
                key.max_length
            ));
        }
        let mut t =
            candle_core::safetensors::load_buffer(bytes, device).map_err(|e| e.to_string())?;
        let emb = t.remove(TENSOR).ok_or("no `embedding` tensor")?;
        match emb.dims() {
            [l, _] if *l == key.max_length && emb.dtype() == key.dtype => Ok(emb),
            d => Err(format!(
                "embedding {d:?} {:?}, expected [{}, d_model] {:?}",
                emb.dtype(),
                key.max_length,
                key.dtype
            )),
        }
    }

    /// Stores one `[max_length, d_model]` embedding atomically.
    pub fn put(&self, key: &CacheKey, embedding: &Tensor) -> Result<PathBuf> {
        if embedding.rank() != 2 || embedding.dim(0)? != key.max_length {
            return Err(Error::msg(format!(
                "embedding cache: expected a [{}, d_model] embedding, got {:?}",
                key.max_length,
                embedding.dims()
            )));
        }
        let path = self.path(key);
        let emb = embedding.to_dtype(key.dtype)?.to_device(&Device::Cpu)?;
        crate::util::fs::write_atomic_with(&path, |tmp| {
            safetensors::serialize_to_file([(TENSOR, &emb)], Some(key.metadata()), tmp)
                .map_err(|e| Error::checkpoint(tmp, format!("writing cache entry: {e}")))
        })?;
        Ok(path)
    }
}

/// A default model id for cache keys: the SHA-256 (16 hex digits) of `config.json` and the
/// names and sizes of the weight files, so that a moved checkpoint keeps its cache and a
/// replaced one does not reuse it. Pass an explicit id (e.g. the hub name) to share a cache.
pub fn model_fingerprint(dir: &Path) -> Result<String> {
    let mut h = Sha256::new();
    let cfg = dir.join("config.json");
    h.update(std::fs::read(&cfg).map_err(|e| Error::io(&cfg, e))?);
    for f in checkpoint::weight_files(dir)? {
        let len = std::fs::metadata(&f).map_err(|e| Error::io(&f, e))?.len();
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(len.to_le_bytes());
    }
    let hex: String = h
        .finalize()
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok(format!("t5-{hex}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_miss_and_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let c = EmbeddingCache::open(&dir.path().join("cache")).unwrap();
        let key = CacheKey {
            model_id: "m",
            instruction: "pick up the cup",
            max_length: 3,
            dtype: DType::F32,
        };
        assert!(c.get(&key, &Device::Cpu).unwrap().is_none());
        let emb = Tensor::arange(0f32, 6., &Device::Cpu)
            .unwrap()
            .reshape((3, 2))
            .unwrap();
        let p = c.put(&key, &emb).unwrap();
        assert!(p.is_file());
        let back = c.get(&key, &Device::Cpu).unwrap().unwrap();
        assert_eq!(
            back.to_vec2::<f32>().unwrap(),
            emb.to_vec2::<f32>().unwrap()
        );
        // Different instruction / model -> different file; no temp files left behind.
        let other = CacheKey {
            instruction: "pick up the cup ",
            ..key.clone()
        };
        assert_ne!(other.digest(), key.digest());
        assert!(c.get(&other, &Device::Cpu).unwrap().is_none());
        let n = std::fs::read_dir(c.dir()).unwrap().count();
        assert_eq!(n, 1);
        // A corrupt entry is a miss, and put overwrites it.
        std::fs::write(&p, b"garbage").unwrap();
        assert!(c.get(&key, &Device::Cpu).unwrap().is_none());
        c.put(&key, &emb).unwrap();
        assert!(c.get(&key, &Device::Cpu).unwrap().is_some());
        // Wrong shape is refused.
        assert!(c.put(&key, &emb.reshape((2, 3)).unwrap()).is_err());
    }
}
