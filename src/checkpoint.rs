//! Checkpoint discovery, validation and inspection: single and sharded safetensors, diffusers /
//! transformers directories (`config.json` + weights), diffusers pipeline roots
//! (`model_index.json`), SAT directories (`latest` + `N/mp_rank_00_model_states.pt`) and torch
//! zip pickles (read with candle's pickle reader, which never executes code).
//!
//! Headers are validated before anything is mmap'd, so a truncated or corrupt file yields an
//! error naming the file and the inconsistency instead of a panic or garbage tensors.

use crate::{Error, Result};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

/// Upper bound for a safetensors JSON header (upstream `safetensors` uses 100 MB).
const MAX_HEADER_BYTES: u64 = 100_000_000;
const ZIP_MAGIC: &[u8; 4] = b"PK\x03\x04";

/// Weight file names tried in a component directory, most specific first.
const WEIGHT_INDEX_NAMES: &[&str] = &[
    "diffusion_pytorch_model.safetensors.index.json",
    "model.safetensors.index.json",
];
const WEIGHT_FILE_NAMES: &[&str] = &["diffusion_pytorch_model.safetensors", "model.safetensors"];
/// Keys under which SAT / lightning / plain torch checkpoints nest their state dict.
const PICKLE_STATE_KEYS: &[&str] = &["module", "state_dict", "model"];

/// What a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// diffusers `CogVideoXTransformer3DModel`.
    DiffusersCogVideoXTransformer,
    /// A diffusers-layout CogVideoX transformer with the VideoVLA action parameters (ours).
    VideoVla,
    /// diffusers `AutoencoderKLCogVideoX`.
    DiffusersCogVideoXVae,
    /// transformers `T5EncoderModel` (or a full T5 with an encoder).
    T5Encoder,
    /// The released VideoVLA SAT checkpoint (`DiffusionTransformer_withact`).
    SatVideoVla,
    /// A diffusers pipeline root (`model_index.json`).
    DiffusersPipeline,
    Unknown,
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::DiffusersCogVideoXTransformer => {
                "diffusers CogVideoX transformer (CogVideoXTransformer3DModel)"
            }
            Format::VideoVla => {
                "videovla transformer (diffusers CogVideoX layout + action modality)"
            }
            Format::DiffusersCogVideoXVae => "diffusers CogVideoX VAE (AutoencoderKLCogVideoX)",
            Format::T5Encoder => "T5 encoder (transformers T5EncoderModel)",
            Format::SatVideoVla => "SAT VideoVLA (released DiffusionTransformer_withact)",
            Format::DiffusersPipeline => "diffusers pipeline (model_index.json)",
            Format::Unknown => "unknown",
        })
    }
}

/// How the tensors are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Container {
    Safetensors,
    ShardedSafetensors,
    TorchPickle,
    Pipeline,
}

impl std::fmt::Display for Container {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Container::Safetensors => "safetensors",
            Container::ShardedSafetensors => "sharded safetensors (index json)",
            Container::TorchPickle => "torch zip pickle",
            Container::Pipeline => "pipeline directory",
        })
    }
}

/// Name, dtype and shape of one stored tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorMeta {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
}

impl TensorMeta {
    /// Elements (saturating: a corrupt header's huge shape reads as `usize::MAX`, never wraps).
    pub fn numel(&self) -> usize {
        checked_numel(&self.shape).unwrap_or(usize::MAX)
    }
}

/// Product of a shape, None on overflow.
pub fn checked_numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

/// The result of [`inspect`].
#[derive(Debug, Clone)]
pub struct Inspection {
    pub path: PathBuf,
    pub format: Format,
    pub container: Container,
    pub files: Vec<PathBuf>,
    /// Sorted by name.
    pub tensors: Vec<TensorMeta>,
    pub config: Option<serde_json::Value>,
    /// Sub-components of a pipeline root, by folder name.
    pub components: Vec<(String, Inspection)>,
}

/// Stored tensors that are buffers, not parameters, in the reference implementation (so
/// PyTorch's `sum(p.numel() for p in model.parameters())` leaves them out).
pub fn is_buffer(format: Format, name: &str) -> bool {
    match format {
        // diffusers `CogVideoXPatchEmbed` registers `pos_embedding` as a (persistent) buffer;
        // in VideoVLA (SAT `pos_embedding` nn.Parameter) it is trained, so it counts there.
        Format::DiffusersCogVideoXTransformer => name == "patch_embed.pos_embedding",
        // SAT `Rotary3DPositionEmbeddingMixin` registers its cos/sin tables as persistent buffers.
        Format::SatVideoVla => name.ends_with("freqs_cos") || name.ends_with("freqs_sin"),
        _ => false,
    }
}

impl Inspection {
    /// Element count of all stored parameters (each stored name once, as `save_pretrained` dedups
    /// tied weights), excluding buffers; equals PyTorch's `sum(p.numel())` over `parameters()`.
    pub fn num_params(&self) -> usize {
        self.tensors
            .iter()
            .filter(|t| !is_buffer(self.format, &t.name))
            .map(TensorMeta::numel)
            .chain(self.components.iter().map(|(_, c)| c.num_params()))
            .fold(0, usize::saturating_add)
    }

    /// Element count of stored buffers (see [`is_buffer`]).
    pub fn num_buffer_elements(&self) -> usize {
        self.tensors
            .iter()
            .filter(|t| is_buffer(self.format, &t.name))
            .map(TensorMeta::numel)
            .chain(self.components.iter().map(|(_, c)| c.num_buffer_elements()))
            .fold(0, usize::saturating_add)
    }

    /// Element count per dtype.
    pub fn dtype_counts(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for t in &self.tensors {
            *m.entry(t.dtype.clone()).or_insert(0) += t.numel();
        }
        for (_, c) in &self.components {
            for (k, v) in c.dtype_counts() {
                *m.entry(k).or_insert(0) += v;
            }
        }
        m
    }

    pub fn num_tensors(&self) -> usize {
        self.tensors.len()
            + self
                .components
                .iter()
                .map(|(_, c)| c.num_tensors())
                .sum::<usize>()
    }
}

fn st_dtype_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E4M3" | "F8_E5M2" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// Reads and validates a safetensors header: length prefix, JSON, dtypes, and that every
/// tensor's byte range matches its shape and lies inside the file.
pub fn read_safetensors_header(path: &Path) -> Result<Vec<TensorMeta>> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if file_len < 8 {
        return Err(Error::checkpoint(
            path,
            format!(
                "not a safetensors file: {file_len} bytes, shorter than the 8-byte header length"
            ),
        ));
    }
    let mut len_bytes = [0u8; 8];
    f.read_exact(&mut len_bytes)
        .map_err(|e| Error::io(path, e))?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > MAX_HEADER_BYTES || 8 + header_len > file_len {
        let hint = if &len_bytes[..4] == ZIP_MAGIC {
            " (this looks like a torch zip pickle; give it a .pt/.pth/.bin name)"
        } else {
            ""
        };
        return Err(Error::checkpoint(
            path,
            format!(
                "not a safetensors file or truncated: header length {header_len} does not fit in the {file_len}-byte file{hint}"
            ),
        ));
    }
    let mut header = vec![0u8; header_len as usize];
    f.read_exact(&mut header).map_err(|e| Error::io(path, e))?;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
        .map_err(|e| {
            Error::checkpoint(
                path,
                format!("corrupt safetensors header (not valid JSON: {e})"),
            )
        })?;
    let data_len = file_len - 8 - header_len;
    let mut out = Vec::with_capacity(header.len());
    let mut max_end = 0u64;
    for (name, v) in header {
        if name == "__metadata__" {
            continue;
        }
        let bad = |why: String| {
            Error::checkpoint(
                path,
                format!("corrupt safetensors header: tensor `{name}` {why}"),
            )
        };
        let dtype = v
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| bad("has no dtype".into()))?;
        let size = st_dtype_size(dtype).ok_or_else(|| bad(format!("has unknown dtype {dtype}")))?;
        let shape: Vec<usize> = v
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|a| a.iter().map(|x| x.as_u64().map(|x| x as usize)).collect())
            .ok_or_else(|| bad("has no valid shape".into()))?;
        let offs: Vec<u64> = v
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .and_then(|a| a.iter().map(|x| x.as_u64()).collect())
            .ok_or_else(|| bad("has no data_offsets".into()))?;
        if offs.len() != 2 || offs[0] > offs[1] {
            return Err(bad(format!("has invalid data_offsets {offs:?}")));
        }
        let Some(want) = checked_numel(&shape)
            .and_then(|n| n.checked_mul(size))
            .map(|b| b as u64)
        else {
            return Err(bad(format!(
                "has shape {shape:?}, whose byte size overflows (no file can hold it)"
            )));
        };
        if offs[1] - offs[0] != want {
            return Err(bad(format!(
                "spans {} bytes but shape {shape:?} of {dtype} needs {want}",
                offs[1] - offs[0]
            )));
        }
        max_end = max_end.max(offs[1]);
        out.push(TensorMeta {
            name,
            dtype: dtype.to_string(),
            shape,
        });
    }
    if max_end > data_len {
        return Err(Error::checkpoint(
            path,
            format!(
                "truncated: the header lists {max_end} bytes of tensor data but the file holds only {data_len} after the header"
            ),
        ));
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// A parsed `*.safetensors.index.json`: the shard files (in order) and the tensor -> shard map.
#[derive(Debug, Clone)]
pub struct ShardIndex {
    pub shards: Vec<PathBuf>,
    pub weight_map: HashMap<String, PathBuf>,
}

/// Reads an index json and checks that every referenced shard exists.
pub fn read_shard_index(index: &Path) -> Result<ShardIndex> {
    let v: serde_json::Value = crate::error::read_json(index)?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| Error::checkpoint(index, "index json has no `weight_map` object"))?;
    let dir = index.parent().unwrap_or(Path::new("."));
    let mut shards: Vec<PathBuf> = Vec::new();
    let mut weight_map = HashMap::new();
    for (name, file) in map {
        let file = file.as_str().ok_or_else(|| {
            Error::checkpoint(
                index,
                format!("weight_map entry `{name}` is not a file name"),
            )
        })?;
        let p = dir.join(file);
        if !shards.contains(&p) {
            if !p.is_file() {
                return Err(Error::checkpoint(
                    index,
                    format!("shard `{file}` (holding `{name}`) is missing"),
                ));
            }
            shards.push(p.clone());
        }
        weight_map.insert(name.clone(), p);
    }
    shards.sort();
    Ok(ShardIndex { shards, weight_map })
}

/// The safetensors files of a component directory (or a single file), shards in order.
pub fn weight_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    if !path.is_dir() {
        return Err(Error::checkpoint(path, "no such file or directory"));
    }
    for n in WEIGHT_INDEX_NAMES {
        let p = path.join(n);
        if p.is_file() {
            return Ok(read_shard_index(&p)?.shards);
        }
    }
    for n in WEIGHT_FILE_NAMES {
        let p = path.join(n);
        if p.is_file() {
            return Ok(vec![p]);
        }
    }
    let mut any: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    any.sort();
    if any.is_empty() {
        return Err(Error::checkpoint(
            path,
            format!(
                "no weights found: expected one of {} or a *.safetensors file",
                WEIGHT_INDEX_NAMES
                    .iter()
                    .chain(WEIGHT_FILE_NAMES)
                    .copied()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    Ok(any)
}

/// Validates every file's header, then mmaps them into one `VarBuilder`.
pub fn var_builder<'a>(files: &[PathBuf], dtype: DType, device: &Device) -> Result<VarBuilder<'a>> {
    for f in files {
        read_safetensors_header(f)?;
    }
    // SAFETY: the files are mmap'd read-only; callers must not modify them while loaded.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(files, dtype, device)? };
    Ok(vb)
}

/// Reads `config.json` of a component directory when present.
pub fn read_config(dir: &Path) -> Result<Option<serde_json::Value>> {
    let p = dir.join("config.json");
    if p.is_file() {
        Ok(Some(crate::error::read_json(&p)?))
    } else {
        Ok(None)
    }
}

/// Guesses what a checkpoint holds from its config class name, then from its key names.
pub fn detect_format(config: Option<&serde_json::Value>, names: &[&str]) -> Format {
    let has = |k: &str| names.iter().any(|n| n.contains(k));
    let starts = |k: &str| names.iter().any(|n| n.starts_with(k));
    if has("mixins.final_layer.action_linear")
        || (has("transformer.layers.") && has("action_linear"))
    {
        return Format::SatVideoVla;
    }
    let class = config
        .and_then(|c| {
            c.get("_class_name")
                .and_then(|v| v.as_str())
                .map(str::to_string)
        })
        .or_else(|| {
            config
                .and_then(|c| c.get("architectures"))
                .and_then(|a| a.get(0))
                .and_then(|v| v.as_str())
                .map(str::to_string)
        });
    let actions = starts("action_proj.")
        || config
            .and_then(|c| c.get("num_action_tokens"))
            .and_then(|v| v.as_u64())
            .unwrap_or(0)
            > 0;
    match class.as_deref() {
        Some("CogVideoXTransformer3DModel") => {
            return if actions {
                Format::VideoVla
            } else {
                Format::DiffusersCogVideoXTransformer
            }
        }
        Some("AutoencoderKLCogVideoX") => return Format::DiffusersCogVideoXVae,
        Some(c) if c.starts_with("T5") => return Format::T5Encoder,
        _ => {}
    }
    if has("transformer_blocks.") && has("norm1.linear") {
        return if actions {
            Format::VideoVla
        } else {
            Format::DiffusersCogVideoXTransformer
        };
    }
    if (starts("encoder.down_blocks.") || starts("decoder.up_blocks.")) && has(".conv.weight") {
        return Format::DiffusersCogVideoXVae;
    }
    if has("encoder.block.0.layer.0.SelfAttention.") {
        return Format::T5Encoder;
    }
    Format::Unknown
}

/// Whether a file starts with the zip magic (torch's `.pt` format); unreadable files error.
pub fn is_zip(path: &Path) -> Result<bool> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut magic = [0u8; 4];
    match f.read_exact(&mut magic) {
        Ok(()) => Ok(&magic == ZIP_MAGIC),
        Err(_) => Ok(false),
    }
}

/// Tensor infos of a torch zip pickle: its top level, or the first of [`PICKLE_STATE_KEYS`]
/// holding tensors (SAT saves `{"module": state_dict, ...}`).
fn pickle_infos(path: &Path) -> Result<Vec<candle_core::pickle::TensorInfo>> {
    let wrap = |e: candle_core::Error| {
        Error::checkpoint(path, format!("not a readable torch zip pickle: {e}"))
    };
    let top = candle_core::pickle::read_pth_tensor_info(path, false, None).map_err(wrap)?;
    if !top.is_empty() {
        return Ok(top);
    }
    for key in PICKLE_STATE_KEYS {
        if let Ok(t) = candle_core::pickle::read_pth_tensor_info(path, false, Some(key)) {
            if !t.is_empty() {
                return Ok(t);
            }
        }
    }
    Err(Error::checkpoint(
        path,
        format!("torch pickle holds no tensors at the top level nor under {PICKLE_STATE_KEYS:?}"),
    ))
}

/// Tensor metadata of a torch zip pickle (see [`pickle_infos`]), without reading tensor data.
pub fn read_pickle_tensors(path: &Path) -> Result<Vec<TensorMeta>> {
    let mut v: Vec<_> = pickle_infos(path)?
        .into_iter()
        .map(|i| TensorMeta {
            name: i.name,
            dtype: format!("{:?}", i.dtype).to_uppercase(),
            shape: i.layout.shape().dims().to_vec(),
        })
        .collect();
    v.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(v)
}

/// Every tensor of a torch zip pickle's state dict (see [`pickle_infos`]). Each storage entry
/// is read once, front to back, and its CRC-32 compared with the zip directory's as it streams
/// by, so a corrupted byte is an error, not a silently wrong weight.
pub fn read_pickle_verified(path: &Path) -> Result<Vec<(String, candle_core::Tensor)>> {
    let infos = pickle_infos(path)?;
    let mut by_storage: BTreeMap<&str, Vec<&candle_core::pickle::TensorInfo>> = BTreeMap::new();
    for i in &infos {
        by_storage.entry(i.path.as_str()).or_default().push(i);
    }
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| Error::checkpoint(path, format!("not a readable zip archive: {e}")))?;
    let mut out = Vec::with_capacity(infos.len());
    for (storage, tensors) in by_storage {
        let bytes = read_zip_entry_verified(path, &mut zip, storage)?;
        for info in tensors {
            out.push((info.name.clone(), tensor_from_storage(path, info, &bytes)?));
        }
    }
    Ok(out)
}

/// One zip entry in full, its CRC-32 computed while reading and checked at the end.
fn read_zip_entry_verified<R: std::io::Read + std::io::Seek>(
    path: &Path,
    zip: &mut zip::ZipArchive<R>,
    name: &str,
) -> Result<Vec<u8>> {
    let bad = |why: String| Error::checkpoint(path, format!("zip entry `{name}`: {why}"));
    let mut entry = zip
        .by_name(name)
        .map_err(|e| bad(format!("cannot open: {e}")))?;
    let (want_crc, size) = (entry.crc32(), entry.size());
    let mut bytes = Vec::with_capacity(usize::try_from(size).unwrap_or(0).min(1 << 30));
    let mut hasher = crc32fast::Hasher::new();
    let mut chunk = vec![0u8; 1 << 20];
    loop {
        let n = match entry.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            // The zip reader checks the CRC itself when it reaches the end of an entry.
            Err(e) if e.to_string().contains("checksum") => {
                return Err(bad(format!(
                    "CRC-32 mismatch (stored {want_crc:#010x}; the zip reader says: {e}): the file is corrupt"
                )))
            }
            Err(e) => return Err(bad(format!("unreadable data after {} bytes: {e}", bytes.len()))),
        };
        hasher.update(&chunk[..n]);
        bytes.extend_from_slice(&chunk[..n]);
    }
    let got_crc = hasher.finalize();
    if got_crc != want_crc {
        return Err(bad(format!(
            "CRC-32 mismatch over {} bytes (stored {want_crc:#010x}, computed {got_crc:#010x}): the file is corrupt",
            bytes.len()
        )));
    }
    if bytes.len() as u64 != size {
        return Err(bad(format!(
            "holds {} bytes, the zip directory says {size}",
            bytes.len()
        )));
    }
    Ok(bytes)
}

/// A tensor from its storage bytes (C- or Fortran-contiguous views, as candle's pickle reader).
fn tensor_from_storage(
    path: &Path,
    info: &candle_core::pickle::TensorInfo,
    storage: &[u8],
) -> Result<candle_core::Tensor> {
    let layout = &info.layout;
    let dims = layout.shape().dims();
    let fortran = layout.is_fortran_contiguous() && dims.len() > 1;
    if !layout.is_contiguous() && !fortran {
        return Err(Error::checkpoint(
            path,
            format!(
                "tensor `{}` is a non-contiguous view (strides {:?}); save it contiguous",
                info.name,
                layout.stride()
            ),
        ));
    }
    let start = layout.start_offset();
    let len = checked_numel(dims).and_then(|n| n.checked_mul(info.dtype.size_in_bytes()));
    let Some(range) = len
        .and_then(|l| start.checked_add(l))
        .filter(|&end| end <= storage.len())
        .map(|end| start..end)
    else {
        return Err(Error::checkpoint(
            path,
            format!(
                "tensor `{}` of shape {dims:?} ({:?}) at byte {start} does not fit its {}-byte storage",
                info.name,
                info.dtype,
                storage.len()
            ),
        ));
    };
    let bytes = &storage[range];
    if fortran {
        let rev: Vec<usize> = dims.iter().rev().copied().collect();
        let t = candle_core::Tensor::from_raw_buffer(bytes, info.dtype, &rev, &Device::Cpu)?;
        let perm: Vec<usize> = (0..dims.len()).rev().collect();
        Ok(t.permute(perm)?)
    } else {
        Ok(candle_core::Tensor::from_raw_buffer(
            bytes,
            info.dtype,
            dims,
            &Device::Cpu,
        )?)
    }
}

/// A training run directory (`videovla train --run-dir`: `latest` naming `step-N`, and
/// `step-N/` bundles), or its `latest` file, resolved to its newest complete step. None when
/// `path` is not a run directory (a bundle, a SAT directory, a file). A run directory without a
/// usable step is an error saying what was found.
pub fn resolve_run_dir(path: &Path) -> Result<Option<PathBuf>> {
    let (dir, named) = if path.is_file() && path.file_name().is_some_and(|n| n == "latest") {
        match path.parent() {
            Some(d) => (d.to_path_buf(), true),
            None => return Ok(None),
        }
    } else if path.is_dir() {
        (path.to_path_buf(), false)
    } else {
        return Ok(None);
    };
    let latest = dir.join("latest");
    let pointer = if latest.is_file() {
        Some(crate::error::read_to_string(&latest)?.trim().to_string())
    } else {
        None
    };
    if let Some(it) = &pointer {
        // A SAT directory's `latest` names an iteration holding mp_rank_00_model_states.pt.
        if dir.join(it).join("mp_rank_00_model_states.pt").is_file() {
            return Ok(None);
        }
    }
    let steps = step_dirs(&dir)?;
    let is_run = !steps.is_empty() || pointer.as_deref().is_some_and(|p| p.starts_with("step-"));
    if !is_run || (!named && dir.join("config.json").is_file()) {
        return Ok(None);
    }
    if let Some(it) = &pointer {
        let named_dir = dir.join(it);
        if complete_step(&named_dir) {
            return Ok(Some(named_dir));
        }
    }
    if let Some((_, newest)) = steps.iter().rev().find(|(_, p)| complete_step(p)) {
        tracing::warn!(
            "{}: `latest` names {}; using the newest complete checkpoint {}",
            dir.display(),
            pointer
                .as_deref()
                .map_or("nothing".to_string(), |p| format!(
                    "`{p}`, which is not a complete checkpoint"
                )),
            newest.display()
        );
        return Ok(Some(newest.clone()));
    }
    let found: Vec<String> = steps
        .iter()
        .map(|(_, p)| {
            let name = p
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            format!("{name} ({})", describe_dir(p))
        })
        .collect();
    Err(Error::checkpoint(
        &dir,
        format!(
            "a training run directory, but no step holds a complete checkpoint (config.json + model.safetensors): `latest` {}; step directories: {}",
            pointer.map_or("is missing".to_string(), |p| format!("names `{p}`")),
            if found.is_empty() { "none".to_string() } else { found.join(", ") }
        ),
    ))
}

/// `step-N` directories of a run, sorted by N.
fn step_dirs(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let e = e.map_err(|e| Error::io(dir, e))?;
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

fn complete_step(dir: &Path) -> bool {
    dir.join("config.json").is_file() && weight_files(dir).is_ok()
}

/// The entries of a directory, for messages (`config.json, model.safetensors` or `empty`).
fn describe_dir(dir: &Path) -> String {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    match names.len() {
        0 => "empty".into(),
        n if n > 8 => format!("{}, ... ({n} entries)", names[..8].join(", ")),
        _ => names.join(", "),
    }
}

/// Finds the model-states file of a SAT checkpoint directory (`latest` names the iteration).
pub fn sat_states_file(dir: &Path) -> Result<Option<PathBuf>> {
    let latest = dir.join("latest");
    if !latest.is_file() {
        return Ok(None);
    }
    let it = crate::error::read_to_string(&latest)?.trim().to_string();
    let p = dir.join(&it).join("mp_rank_00_model_states.pt");
    if !p.is_file() {
        let there = dir.join(&it);
        let found = if there.is_dir() {
            format!("{} holds: {}", there.display(), describe_dir(&there))
        } else {
            format!("{} does not exist", there.display())
        };
        return Err(Error::checkpoint(
            dir,
            format!(
                "SAT checkpoint: `latest` says `{it}` but {} is missing ({found})",
                p.display()
            ),
        ));
    }
    Ok(Some(p))
}

/// Inspects a file or directory without loading tensor data.
pub fn inspect(path: &Path) -> Result<Inspection> {
    if !path.exists() {
        return Err(Error::checkpoint(path, "no such file or directory"));
    }
    if let Some(step) = resolve_run_dir(path)? {
        let mut i = inspect(&step)?;
        i.path = step;
        return Ok(i);
    }
    if path.is_file() {
        return inspect_file(path, None);
    }
    if path.join("model_index.json").is_file() {
        let index: serde_json::Value = crate::error::read_json(&path.join("model_index.json"))?;
        let mut components = Vec::new();
        if let Some(obj) = index.as_object() {
            let mut names: Vec<_> = obj
                .keys()
                .filter(|k| !k.starts_with('_'))
                .cloned()
                .collect();
            names.sort();
            for name in names {
                let sub = path.join(&name);
                if sub.is_dir() && weight_files(&sub).is_ok() {
                    components.push((name, inspect(&sub)?));
                }
            }
        }
        return Ok(Inspection {
            path: path.to_path_buf(),
            format: Format::DiffusersPipeline,
            container: Container::Pipeline,
            files: vec![path.join("model_index.json")],
            tensors: vec![],
            config: Some(index),
            components,
        });
    }
    if let Some(states) = sat_states_file(path)? {
        let mut i = inspect_file(&states, None)?;
        i.path = path.to_path_buf();
        return Ok(i);
    }
    let config = read_config(path)?;
    for n in WEIGHT_INDEX_NAMES {
        let idx = path.join(n);
        if idx.is_file() {
            let index = read_shard_index(&idx)?;
            let mut tensors = Vec::new();
            for shard in &index.shards {
                for t in read_safetensors_header(shard)? {
                    match index.weight_map.get(&t.name) {
                        Some(p) if p == shard => tensors.push(t),
                        Some(p) => {
                            return Err(Error::checkpoint(
                                shard,
                                format!(
                                    "holds `{}`, which the index assigns to {}",
                                    t.name,
                                    p.display()
                                ),
                            ))
                        }
                        None => {
                            return Err(Error::checkpoint(
                                shard,
                                format!("holds `{}`, which the index does not list", t.name),
                            ))
                        }
                    }
                }
            }
            if tensors.len() != index.weight_map.len() {
                let have: std::collections::HashSet<_> =
                    tensors.iter().map(|t| t.name.as_str()).collect();
                let mut missing: Vec<_> = index
                    .weight_map
                    .keys()
                    .filter(|k| !have.contains(k.as_str()))
                    .collect();
                missing.sort();
                return Err(Error::checkpoint(
                    &idx,
                    format!(
                        "{} tensors listed in the index are in no shard, e.g. `{}`",
                        missing.len(),
                        missing[0]
                    ),
                ));
            }
            tensors.sort_by(|a, b| a.name.cmp(&b.name));
            let names: Vec<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
            let mut files = vec![idx.clone()];
            files.extend(index.shards.iter().cloned());
            return Ok(Inspection {
                path: path.to_path_buf(),
                format: detect_format(config.as_ref(), &names),
                container: Container::ShardedSafetensors,
                files,
                tensors,
                config,
                components: vec![],
            });
        }
    }
    let files = weight_files(path)?;
    if files.len() == 1 {
        let mut i = inspect_file(&files[0], config)?;
        i.path = path.to_path_buf();
        return Ok(i);
    }
    let mut tensors = Vec::new();
    for f in &files {
        tensors.extend(read_safetensors_header(f)?);
    }
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    let names: Vec<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
    Ok(Inspection {
        path: path.to_path_buf(),
        format: detect_format(config.as_ref(), &names),
        container: Container::ShardedSafetensors,
        files,
        tensors,
        config,
        components: vec![],
    })
}

fn inspect_file(path: &Path, config: Option<serde_json::Value>) -> Result<Inspection> {
    let config = match config {
        Some(c) => Some(c),
        None => match path.parent() {
            Some(dir) => read_config(dir).ok().flatten(),
            None => None,
        },
    };
    let (container, tensors) = if is_zip(path)? {
        (Container::TorchPickle, read_pickle_tensors(path)?)
    } else {
        (Container::Safetensors, read_safetensors_header(path)?)
    };
    let names: Vec<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
    Ok(Inspection {
        path: path.to_path_buf(),
        format: detect_format(config.as_ref(), &names),
        container,
        files: vec![path.to_path_buf()],
        tensors,
        config,
        components: vec![],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Tensor;

    fn write_st(path: &Path, names: &[(&str, &[usize])]) {
        let ts: HashMap<String, Tensor> = names
            .iter()
            .map(|(n, s)| {
                (
                    n.to_string(),
                    Tensor::zeros(*s, DType::F32, &Device::Cpu).unwrap(),
                )
            })
            .collect();
        candle_core::safetensors::save(&ts, path).unwrap();
    }

    #[test]
    fn header_roundtrip_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.safetensors");
        write_st(&p, &[("x.weight", &[3, 4]), ("x.bias", &[3])]);
        let h = read_safetensors_header(&p).unwrap();
        assert_eq!(h.len(), 2);
        assert_eq!(h.iter().map(TensorMeta::numel).sum::<usize>(), 15);
        let bytes = std::fs::read(&p).unwrap();
        let t = dir.path().join("t.safetensors");
        std::fs::write(&t, &bytes[..bytes.len() - 5]).unwrap();
        let e = read_safetensors_header(&t).unwrap_err().to_string();
        assert!(
            e.contains("truncated") && e.contains("t.safetensors"),
            "{e}"
        );
        let r = dir.path().join("r.safetensors");
        std::fs::write(
            &r,
            (0..4096u32)
                .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let e = read_safetensors_header(&r).unwrap_err().to_string();
        assert!(e.contains("not a safetensors file"), "{e}");
    }

    #[test]
    fn sharded_index_checks_shards() {
        let dir = tempfile::tempdir().unwrap();
        write_st(&dir.path().join("m-1.safetensors"), &[("a", &[2])]);
        write_st(&dir.path().join("m-2.safetensors"), &[("b", &[5])]);
        let idx = serde_json::json!({"metadata": {}, "weight_map": {"a": "m-1.safetensors", "b": "m-2.safetensors"}});
        std::fs::write(
            dir.path().join("model.safetensors.index.json"),
            idx.to_string(),
        )
        .unwrap();
        let i = inspect(dir.path()).unwrap();
        assert_eq!(i.container, Container::ShardedSafetensors);
        assert_eq!(i.num_params(), 7);
        assert_eq!(weight_files(dir.path()).unwrap().len(), 2);
        std::fs::remove_file(dir.path().join("m-2.safetensors")).unwrap();
        let e = inspect(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("m-2.safetensors") && e.contains("missing"),
            "{e}"
        );
    }

    #[test]
    fn detects_formats_from_keys() {
        assert_eq!(
            detect_format(
                None,
                &[
                    "transformer_blocks.0.norm1.linear.weight",
                    "patch_embed.proj.weight"
                ]
            ),
            Format::DiffusersCogVideoXTransformer
        );
        assert_eq!(
            detect_format(
                None,
                &[
                    "transformer_blocks.0.norm1.linear.weight",
                    "action_proj.weight"
                ]
            ),
            Format::VideoVla
        );
        assert_eq!(
            detect_format(None, &["encoder.down_blocks.0.resnets.0.conv1.conv.weight"]),
            Format::DiffusersCogVideoXVae
        );
        assert_eq!(
            detect_format(None, &["encoder.block.0.layer.0.SelfAttention.q.weight"]),
            Format::T5Encoder
        );
        assert_eq!(
            detect_format(
                None,
                &["model.diffusion_model.mixins.final_layer.action_linear.weight"]
            ),
            Format::SatVideoVla
        );
        assert_eq!(detect_format(None, &["foo"]), Format::Unknown);
    }
}
