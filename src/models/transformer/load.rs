//! Loading the transformer from (a) a diffusers `transformer/` directory (single or sharded
//! safetensors), (b) the released SAT checkpoint (torch zip pickle, `module` wrapper or not, or a
//! SAT directory `latest` + `N/mp_rank_00_model_states.pt`), (c) our own safetensors. Every key
//! must be consumed: missing, unexpected and mis-shaped keys fail together in one error.

use super::config::{RopeGrid, TransformerConfig};
use super::keymap::{looks_like_sat, sat_to_videovla};
use super::lora::{is_lora_key, LORA_A_SUFFIX, LORA_B_SUFFIX};
use super::model::Transformer;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// eps of the released final-layer norms (`FinalLayerMixin_withact`).
pub const SAT_FINAL_NORM_EPS: f64 = 1e-6;
/// Std of the normal init of freshly created parameters (`--allow-missing`).
pub const INIT_STD: f64 = 0.02;
/// Keys under which torch pickles nest the state dict (SAT: `module`).
const PICKLE_KEYS: &[&str] = &["module", "state_dict"];

/// Every parameter [`Transformer::new`] reads, with its shape, in our naming.
pub fn expected_shapes(cfg: &TransformerConfig) -> BTreeMap<String, Vec<usize>> {
    let d = cfg.inner_dim();
    let te = cfg.time_embed_dim;
    let p = cfg.patch_size;
    let hd = cfg.attention_head_dim;
    let mut m = BTreeMap::new();
    let mut put = |k: String, s: Vec<usize>| {
        m.insert(k, s);
    };
    let lin = |put: &mut dyn FnMut(String, Vec<usize>), k: &str, i: usize, o: usize, bias: bool| {
        put(format!("{k}.weight"), vec![o, i]);
        if bias {
            put(format!("{k}.bias"), vec![o]);
        }
    };
    let affine = cfg.norm_elementwise_affine;
    let norm = |put: &mut dyn FnMut(String, Vec<usize>), k: &str, n: usize, affine: bool| {
        if affine {
            put(format!("{k}.weight"), vec![n]);
            put(format!("{k}.bias"), vec![n]);
        }
    };
    put(
        "patch_embed.proj.weight".into(),
        vec![d, cfg.in_channels, p, p],
    );
    if cfg.patch_bias {
        put("patch_embed.proj.bias".into(), vec![d]);
    }
    lin(
        &mut put,
        "patch_embed.text_proj",
        cfg.text_embed_dim,
        d,
        true,
    );
    if cfg.use_learned_positional_embeddings {
        put(
            "patch_embed.pos_embedding".into(),
            vec![1, cfg.max_text_seq_length + cfg.num_video_tokens(), d],
        );
    }
    lin(&mut put, "time_embedding.linear_1", d, te, true);
    lin(&mut put, "time_embedding.linear_2", te, te, true);
    for i in 0..cfg.num_layers {
        let b = format!("transformer_blocks.{i}");
        for n in ["norm1", "norm2"] {
            lin(&mut put, &format!("{b}.{n}.linear"), te, 6 * d, true);
            norm(&mut put, &format!("{b}.{n}.norm"), d, affine);
        }
        for q in ["to_q", "to_k", "to_v"] {
            lin(
                &mut put,
                &format!("{b}.attn1.{q}"),
                d,
                d,
                cfg.attention_bias,
            );
        }
        lin(&mut put, &format!("{b}.attn1.to_out.0"), d, d, true);
        norm(&mut put, &format!("{b}.attn1.norm_q"), hd, true);
        norm(&mut put, &format!("{b}.attn1.norm_k"), hd, true);
        lin(&mut put, &format!("{b}.ff.net.0.proj"), d, 4 * d, true);
        lin(&mut put, &format!("{b}.ff.net.2"), 4 * d, d, true);
    }
    norm(&mut put, "norm_final", d, affine);
    lin(&mut put, "norm_out.linear", te, 2 * d, true);
    norm(&mut put, "norm_out.norm", d, affine);
    lin(&mut put, "proj_out", d, p * p * cfg.out_channels, true);
    if cfg.has_actions() {
        lin(&mut put, "action_proj", cfg.action_dim, d, true);
        put(
            "action_pos_embedding".into(),
            vec![1, cfg.num_action_tokens, d],
        );
        put(
            "action_robotid_embedding.weight".into(),
            vec![cfg.num_robot_ids, d],
        );
        lin(&mut put, "action_norm_out.linear", te, 2 * d, true);
        norm(&mut put, "action_norm_out.norm", d, affine);
        lin(&mut put, "action_proj_out", d, cfg.action_dim, true);
    }
    if let Some(l) = &cfg.lora {
        for lm in super::lora::lora_modules(cfg) {
            put(lm.a_name(), vec![l.rank, lm.in_features]);
            put(lm.b_name(), vec![lm.out_features, l.rank]);
        }
    }
    m
}

/// Options for [`load`].
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Config to use instead of the checkpoint's own (`config.json` / SAT config / inference).
    pub config: Option<TransformerConfig>,
    /// SAT architecture: the released config as JSON (`model.network_config.params` with its
    /// `modules`, or that `params` object itself).
    pub sat_config: Option<PathBuf>,
    /// Name prefixes that may be missing; those parameters are freshly initialised
    /// (weights N(0, 0.02), biases 0, norm scales 1; e.g. `action` for a diffusers backbone).
    pub allow_missing: Vec<String>,
}

/// A loaded state dict in our names, with the config that describes it.
pub struct StateDict {
    pub config: TransformerConfig,
    pub tensors: HashMap<String, Tensor>,
    /// Where it came from, for messages.
    pub source: PathBuf,
    /// SAT keys that were skipped on purpose (outside the DiT or buffers).
    pub skipped: Vec<String>,
    /// The checkpoint's own config when a different one was imposed (grid of a learned
    /// positional embedding to resample from).
    pub source_config: Option<TransformerConfig>,
}

fn read_pickle(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let wrap = |e: candle_core::Error| {
        Error::checkpoint(path, format!("not a readable torch zip pickle: {e}"))
    };
    let top = candle_core::pickle::read_all_with_key(path, None).map_err(wrap)?;
    if !top.is_empty() {
        return Ok(top);
    }
    for key in PICKLE_KEYS {
        if let Ok(t) = candle_core::pickle::read_all_with_key(path, Some(key)) {
            if !t.is_empty() {
                return Ok(t);
            }
        }
    }
    Err(Error::checkpoint(
        path,
        format!("torch pickle holds no tensors at the top level nor under {PICKLE_KEYS:?}"),
    ))
}

/// Reads every tensor of the files with plain reads (no mmap), one tensor at a time, so peak
/// memory is the loaded weights rather than weights + mapped file pages.
fn read_safetensors(files: &[PathBuf], device: &Device) -> Result<Vec<(String, Tensor)>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut out = Vec::new();
    for f in files {
        let metas = crate::checkpoint::read_safetensors_header(f)?;
        let mut file = std::fs::File::open(f).map_err(|e| Error::io(f, e))?;
        let mut len = [0u8; 8];
        file.read_exact(&mut len).map_err(|e| Error::io(f, e))?;
        let header_len = u64::from_le_bytes(len);
        let mut header = vec![0u8; header_len as usize];
        file.read_exact(&mut header).map_err(|e| Error::io(f, e))?;
        let header: serde_json::Map<String, Value> = serde_json::from_slice(&header)
            .map_err(|e| Error::checkpoint(f, format!("bad safetensors header: {e}")))?;
        let base = 8 + header_len;
        for m in metas {
            let off = header[&m.name]["data_offsets"][0].as_u64().unwrap_or(0);
            let dtype = match m.dtype.as_str() {
                "BF16" => DType::BF16,
                "F16" => DType::F16,
                "F32" => DType::F32,
                "F64" => DType::F64,
                "U8" => DType::U8,
                "U32" => DType::U32,
                "I64" => DType::I64,
                d => {
                    return Err(Error::checkpoint(
                        f,
                        format!("tensor `{}` has unsupported dtype {d}", m.name),
                    ))
                }
            };
            let mut bytes = vec![0u8; m.numel() * dtype.size_in_bytes()];
            file.seek(SeekFrom::Start(base + off))
                .and_then(|_| file.read_exact(&mut bytes))
                .map_err(|e| Error::io(f, e))?;
            let t = Tensor::from_raw_buffer(&bytes, dtype, &m.shape, device)?;
            out.push((m.name, t));
        }
    }
    Ok(out)
}

/// Reads any supported checkpoint into our names (no validation yet).
pub fn read_state_dict(path: &Path, opts: &LoadOptions, device: &Device) -> Result<StateDict> {
    if !path.exists() {
        return Err(Error::checkpoint(path, "no such file or directory"));
    }
    let file = if path.is_dir() {
        crate::checkpoint::sat_states_file(path)?
    } else {
        Some(path.to_path_buf())
    };
    let (raw, json_cfg) = match &file {
        Some(f) if crate::checkpoint::is_zip(f)? => (read_pickle(f)?, None),
        _ => {
            let files = crate::checkpoint::weight_files(path)?;
            let dir = if path.is_dir() {
                Some(path)
            } else {
                path.parent()
            };
            let cfg = match dir {
                Some(d) => crate::checkpoint::read_config(d)?,
                None => None,
            };
            (read_safetensors(&files, device)?, cfg)
        }
    };
    let names: Vec<&str> = raw.iter().map(|(n, _)| n.as_str()).collect();
    if looks_like_sat(&names) {
        let m = sat_to_videovla(raw)?;
        if !m.unknown.is_empty() {
            return Err(Error::checkpoint(
                path,
                format!(
                    "{} SAT keys match no known DiT parameter: {}",
                    m.unknown.len(),
                    m.unknown.join(", ")
                ),
            ));
        }
        if !m.outside.is_empty() {
            tracing::info!(
                "{}: {} keys outside `model.diffusion_model.` not loaded (e.g. `{}`)",
                path.display(),
                m.outside.len(),
                m.outside[0]
            );
        }
        let config = match &opts.config {
            Some(c) => c.clone(),
            None => {
                let params = match &opts.sat_config {
                    Some(p) => Some(sat_params(&crate::error::read_json::<Value>(p)?, p)?),
                    None => None,
                };
                config_from_sat(params.as_ref(), &m.tensors)
                    .map_err(|e| Error::checkpoint(path, e.to_string()))?
            }
        };
        let mut skipped = m.outside;
        skipped.extend(m.dropped);
        return Ok(StateDict {
            config,
            tensors: m.tensors,
            source: path.to_path_buf(),
            skipped,
            source_config: None,
        });
    }
    // A videovla checkpoint's config.json (crate::config::Config) nests it under `model`.
    let json_cfg = json_cfg.map(|v| match v.get("model") {
        Some(m) if v.get("_class_name").is_none() => m.clone(),
        _ => v,
    });
    let own: Option<TransformerConfig> = match json_cfg {
        Some(v) => Some(serde_json::from_value(v).map_err(|e| {
            Error::checkpoint(
                path,
                format!("config.json is not a transformer config: {e}"),
            )
        })?),
        None => None,
    };
    let config = match (&opts.config, &own) {
        (Some(c), _) => c.clone(),
        (None, Some(c)) => c.clone(),
        (None, None) => {
            return Err(Error::checkpoint(
                path,
                "no config.json next to the weights (pass a config)",
            ))
        }
    };
    Ok(StateDict {
        config,
        tensors: raw.into_iter().collect(),
        source: path.to_path_buf(),
        skipped: vec![],
        source_config: if opts.config.is_some() { own } else { None },
    })
}

/// `model.network_config.params` of a released config (or the `params` object itself).
fn sat_params(v: &Value, path: &Path) -> Result<Value> {
    let p = v
        .pointer("/model/network_config/params")
        .or_else(|| v.pointer("/network_config/params"))
        .unwrap_or(v);
    if p.get("hidden_size").is_none() && p.get("modules").is_none() {
        return Err(Error::checkpoint(
            path,
            "SAT config: expected `model.network_config.params` (with hidden_size, modules, ...)",
        ));
    }
    Ok(p.clone())
}

/// Builds our config for a SAT DiT: values of the released config (`params`, defaults = the
/// released `videovla_config.yaml`), cross-checked against and completed from tensor shapes.
pub fn config_from_sat(
    params: Option<&Value>,
    t: &HashMap<String, Tensor>,
) -> Result<TransformerConfig> {
    let shape = |k: &str| -> Result<Vec<usize>> {
        t.get(k).map(|x| x.dims().to_vec()).ok_or_else(|| {
            Error::msg(format!(
                "SAT checkpoint lacks `{k}` (needed to infer the architecture)"
            ))
        })
    };
    let get = |ptr: &str| {
        params
            .and_then(|p| p.pointer(ptr))
            .and_then(Value::as_u64)
            .map(|v| v as usize)
    };
    let proj = shape("patch_embed.proj.weight")?;
    let text = shape("patch_embed.text_proj.weight")?;
    let te = shape("time_embedding.linear_1.weight")?;
    let qn = shape("transformer_blocks.0.attn1.norm_q.weight")?;
    let out = shape("proj_out.weight")?;
    let layers = (0..)
        .take_while(|i| t.contains_key(&format!("transformer_blocks.{i}.norm1.linear.weight")))
        .count();
    let hidden = proj[0];
    let head_dim = qn[0];
    let p = proj[2];
    // (name, value from shapes, value from the config)
    let mut checks: Vec<(&str, usize, Option<usize>)> = vec![
        ("hidden_size", hidden, get("/hidden_size")),
        ("in_channels", proj[1], get("/in_channels")),
        ("patch_size", p, get("/patch_size")),
        ("time_embed_dim", te[0], get("/time_embed_dim")),
        ("num_layers", layers, get("/num_layers")),
        ("out_channels", out[0] / (p * p), get("/out_channels")),
        (
            "text_hidden_size",
            text[1],
            get("/modules/patch_embed_config/params/text_hidden_size"),
        ),
        (
            "hidden_size_head",
            head_dim,
            get("/modules/pos_embed_config/params/hidden_size_head"),
        ),
    ];
    let has_actions = t.contains_key("action_proj.weight");
    let (mut k, mut a, mut r) = (0, 7, 100);
    if has_actions {
        k = shape("action_pos_embedding")?[1];
        a = shape("action_proj.weight")?[1];
        r = shape("action_robotid_embedding.weight")?[0];
        checks.push((
            "action_length",
            k,
            get("/modules/pos_embed_config/params/action_length"),
        ));
        checks.push((
            "action_hidden_size",
            a,
            get("/modules/patch_embed_config/params/action_hidden_size"),
        ));
        checks.push((
            "max_num_robots",
            r,
            get("/modules/pos_embed_config/params/max_num_robots"),
        ));
    }
    if let Some(h) = get("/num_attention_heads") {
        checks.push(("num_attention_heads", hidden / head_dim, Some(h)));
    }
    let bad: Vec<String> = checks
        .iter()
        .filter_map(|(n, s, c)| match c {
            Some(c) if c != s => Some(format!("{n}: config {c}, tensors {s}")),
            _ => None,
        })
        .collect();
    if !bad.is_empty() {
        return Err(Error::msg(format!(
            "SAT config disagrees with the checkpoint's tensor shapes: {}",
            bad.join("; ")
        )));
    }
    // Not inferable from shapes alone: grid and text length (defaults: released config).
    let frames = get("/num_frames").unwrap_or(49);
    let tcr = get("/time_compressed_rate").unwrap_or(4);
    let lw = get("/latent_width").unwrap_or(32);
    let lh = get("/latent_height").unwrap_or(32);
    let text_len = get("/modules/pos_embed_config/params/text_length").unwrap_or(226);
    let learned = t.contains_key("patch_embed.pos_embedding");
    let cfg = TransformerConfig {
        num_attention_heads: hidden / head_dim,
        attention_head_dim: head_dim,
        in_channels: proj[1],
        out_channels: out[0] / (p * p),
        time_embed_dim: te[0],
        text_embed_dim: text[1],
        num_layers: layers,
        sample_width: lw,
        sample_height: lh,
        sample_frames: frames,
        patch_size: p,
        temporal_compression_ratio: tcr,
        max_text_seq_length: text_len,
        use_rotary_positional_embeddings: true,
        use_learned_positional_embeddings: learned,
        num_action_tokens: k,
        action_dim: a,
        num_robot_ids: r,
        rope_grid: RopeGrid::Integer,
        final_norm_eps: Some(SAT_FINAL_NORM_EPS),
        ..Default::default()
    };
    if learned {
        let rows = shape("patch_embed.pos_embedding")?[1];
        let want = cfg.max_text_seq_length + cfg.num_video_tokens();
        if rows != want {
            return Err(Error::msg(format!(
                "pos_embedding has {rows} rows but text_length {} + {} latent frames x {}x{} patches = {want}; \
                 pass the release's config (--sat-config) with its num_frames/latent_width/latent_height/text_length",
                cfg.max_text_seq_length,
                cfg.latent_frames(),
                lh / p,
                lw / p
            )));
        }
    }
    cfg.validate("sat config: ")?;
    Ok(cfg)
}

/// Checks the state dict against the config; missing keys whose name starts with one of
/// `allow_missing` are initialised. One error lists every problem.
pub fn validate_and_fill(
    sd: &mut StateDict,
    allow_missing: &[String],
    device: &Device,
) -> Result<()> {
    let want = expected_shapes(&sd.config);
    resample_pos_embedding_if_needed(sd, &want)?;
    let mut missing = Vec::new();
    let mut mis_shaped = Vec::new();
    let mut filled = Vec::new();
    // A checkpoint without any adapter tensor under a LoRA config starts fresh adapters (PEFT
    // init: B = 0, so the model is unchanged); a partial set is an error like any missing key.
    let fresh_lora = sd.config.lora.is_some() && !sd.tensors.keys().any(|k| is_lora_key(k));
    for (name, shape) in &want {
        match sd.tensors.get(name) {
            Some(t) if t.dims() == shape.as_slice() => {}
            Some(t) => {
                mis_shaped.push(format!("{name} (expected {shape:?}, found {:?})", t.dims()))
            }
            None if fresh_lora && is_lora_key(name) => filled.push(name.clone()),
            None if allow_missing.iter().any(|p| name.starts_with(p.as_str())) => {
                filled.push(name.clone());
            }
            None => missing.push(name.clone()),
        }
    }
    let mut unexpected: Vec<String> = sd
        .tensors
        .keys()
        .filter(|k| !want.contains_key(*k))
        .cloned()
        .collect();
    unexpected.sort();
    if !(missing.is_empty() && unexpected.is_empty() && mis_shaped.is_empty()) {
        let mut parts = Vec::new();
        if !missing.is_empty() {
            parts.push(format!("{} missing: {}", missing.len(), missing.join(", ")));
        }
        if !unexpected.is_empty() {
            parts.push(format!(
                "{} unexpected: {}",
                unexpected.len(),
                unexpected.join(", ")
            ));
        }
        if !mis_shaped.is_empty() {
            parts.push(format!(
                "{} mis-shaped: {}",
                mis_shaped.len(),
                mis_shaped.join(", ")
            ));
        }
        return Err(Error::checkpoint(
            &sd.source,
            format!(
                "transformer weights do not match the config: {}",
                parts.join("; ")
            ),
        ));
    }
    for name in filled {
        let shape = &want[&name];
        let t = if name.ends_with(LORA_B_SUFFIX) {
            Tensor::zeros(shape.as_slice(), DType::F32, device)?
        } else if name.ends_with(LORA_A_SUFFIX) {
            let bound = 1.0 / (shape[1] as f32).sqrt();
            Tensor::rand(-bound, bound, shape.as_slice(), device)?
        } else if name.ends_with(".bias") {
            Tensor::zeros(shape.as_slice(), DType::F32, device)?
        } else if shape.len() == 1 && name.contains("norm") {
            Tensor::ones(shape.as_slice(), DType::F32, device)?
        } else {
            Tensor::randn(0f32, INIT_STD as f32, shape.as_slice(), device)?
        };
        tracing::info!("initialised missing `{name}` {shape:?}");
        sd.tensors.insert(name, t);
    }
    Ok(())
}

/// Loads a transformer from any supported checkpoint into `dtype` on `device`.
pub fn load(path: &Path, opts: &LoadOptions, dtype: DType, device: &Device) -> Result<Transformer> {
    let mut sd = read_state_dict(path, opts, device)?;
    sd.config.validate("transformer config: ")?;
    validate_and_fill(&mut sd, &opts.allow_missing, device)?;
    let vb = VarBuilder::from_tensors(std::mem::take(&mut sd.tensors), dtype, device);
    Transformer::new(&sd.config, vb)
}

/// Writes a state dict as our safetensors checkpoint (`model.safetensors` + `config.json`).
pub fn save(dir: &Path, cfg: &TransformerConfig, tensors: &HashMap<String, Tensor>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut cfg_v = serde_json::to_value(cfg).map_err(|e| Error::msg(e.to_string()))?;
    cfg_v["_class_name"] = Value::from("CogVideoXTransformer3DModel");
    let p = dir.join("config.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&cfg_v).map_err(|e| Error::msg(e.to_string()))?,
    )
    .map_err(|e| Error::io(&p, e))?;
    crate::util::fs::write_safetensors(&dir.join("model.safetensors"), tensors)
}

/// `[n_out, n_in]` weights of 1-D linear interpolation as PyTorch `F.interpolate(mode="linear",
/// align_corners=False)`: src = (dst + 0.5) * n_in / n_out - 0.5, clamped at 0.
fn interp_matrix(n_in: usize, n_out: usize, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; n_out * n_in];
    let scale = n_in as f64 / n_out as f64;
    for o in 0..n_out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = if i0 + 1 < n_in { i0 + 1 } else { i0 };
        let l = (src - i0 as f64) as f32;
        m[o * n_in + i0] += 1.0 - l;
        m[o * n_in + i1] += l;
    }
    Ok(Tensor::from_vec(m, (n_out, n_in), device)?)
}

/// Resamples the video part of a learned positional embedding `[1, L + F*H*W, D]` from grid
/// `src` = (F, H, W) to `dst` by trilinear interpolation (`F.interpolate(mode="trilinear",
/// align_corners=False)` on `[1, D, F, H, W]`); the L text rows are kept. Computed in f32.
pub fn resample_pos_embedding(
    pos: &Tensor,
    text_len: usize,
    src: (usize, usize, usize),
    dst: (usize, usize, usize),
) -> Result<Tensor> {
    let (_, rows, d) = pos.dims3()?;
    if rows != text_len + src.0 * src.1 * src.2 {
        return Err(Error::msg(format!(
            "pos_embedding: {rows} rows, expected {text_len} text + {}x{}x{} video",
            src.0, src.1, src.2
        )));
    }
    let dev = pos.device();
    let dtype = pos.dtype();
    let p = pos.to_dtype(DType::F32)?;
    let text = p.narrow(1, 0, text_len)?;
    let mut v = p
        .narrow(1, text_len, rows - text_len)?
        .reshape((src.0, src.1, src.2, d))?;
    let (mut f, mut h, mut w) = src;
    // Along F, then H, then W: move the axis first, apply the matrix, move it back.
    v = interp_matrix(f, dst.0, dev)?
        .matmul(&v.reshape((f, h * w * d))?)?
        .reshape((dst.0, h, w, d))?;
    f = dst.0;
    let vh = v
        .permute((1, 0, 2, 3))?
        .contiguous()?
        .reshape((h, f * w * d))?;
    v = interp_matrix(h, dst.1, dev)?
        .matmul(&vh)?
        .reshape((dst.1, f, w, d))?
        .permute((1, 0, 2, 3))?;
    h = dst.1;
    let vw = v
        .permute((2, 0, 1, 3))?
        .contiguous()?
        .reshape((w, f * h * d))?;
    v = interp_matrix(w, dst.2, dev)?
        .matmul(&vw)?
        .reshape((dst.2, f, h, d))?
        .permute((1, 2, 0, 3))?;
    w = dst.2;
    let v = v.contiguous()?.reshape((1, f * h * w, d))?;
    Ok(Tensor::cat(&[&text, &v], 1)?.to_dtype(dtype)?)
}

/// diffusers CogVideoX-5b-I2V stores `pos_embedding` for its own grid (226 + 13x30x45); a
/// VideoVLA config at another resolution gets it resampled (see [`resample_pos_embedding`]).
fn resample_pos_embedding_if_needed(
    sd: &mut StateDict,
    want: &BTreeMap<String, Vec<usize>>,
) -> Result<()> {
    const KEY: &str = "patch_embed.pos_embedding";
    let (Some(src_cfg), Some(shape), Some(t)) =
        (&sd.source_config, want.get(KEY), sd.tensors.get(KEY))
    else {
        return Ok(());
    };
    if t.dims() == shape.as_slice() || src_cfg.max_text_seq_length != sd.config.max_text_seq_length
    {
        return Ok(());
    }
    let grid = |c: &TransformerConfig| {
        (
            c.latent_frames(),
            c.sample_height / c.patch_size,
            c.sample_width / c.patch_size,
        )
    };
    let (src, dst) = (grid(src_cfg), grid(&sd.config));
    let r = resample_pos_embedding(t, sd.config.max_text_seq_length, src, dst)
        .map_err(|e| Error::checkpoint(&sd.source, e.to_string()))?;
    tracing::info!("resampled {KEY} from grid {src:?} to {dst:?} (trilinear)");
    sd.tensors.insert(KEY.to_string(), r);
    Ok(())
}
