//! `videovla merge-lora`: folds trained LoRA adapters into the base weights,
//! W' = W + (alpha / r)·B·A (PEFT `LoraLayer.merge` / `get_delta_weight`), and writes a plain
//! checkpoint (no `lora_A`/`lora_B` tensors, `model.lora` removed from the config) atomically:
//! everything goes to a temporary directory next to the output, is fsynced, then renamed.

use crate::bundle::{CONFIG_FILE, NORM_STATS_FILE};
use crate::models::transformer::lora::{
    is_lora_key, merge_into, strip_lora_file_prefix, LoraConfig, LORA_A_SUFFIX, LORA_TARGETS,
};
use crate::models::transformer::TransformerConfig;
use crate::train::checkpoint::{resolve_checkpoint, COMPONENT_SOURCES};
use crate::util::fs::sync_file;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Weights file of the merged checkpoint.
pub const MERGED_MODEL_FILE: &str = "model.safetensors";

/// What [`merge_lora_checkpoint`] did.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    /// The checkpoint directory read (after following a run directory's `latest`).
    pub source: PathBuf,
    pub output: PathBuf,
    /// Adapted modules merged.
    pub modules: usize,
    pub rank: usize,
    pub alpha: f64,
    /// Tensors written.
    pub tensors: usize,
}

/// Merges the adapters of a state dict in place; returns the config without `lora`.
pub fn merge_state_dict(
    cfg: &TransformerConfig,
    tensors: &mut HashMap<String, Tensor>,
) -> Result<(TransformerConfig, usize)> {
    let n = merge_into(cfg, tensors)?;
    let stray: Vec<&String> = tensors.keys().filter(|k| is_lora_key(k)).collect();
    if !stray.is_empty() {
        return Err(Error::msg(format!(
            "merge LoRA: adapter tensors outside the configured targets: {stray:?}"
        )));
    }
    let mut out = cfg.clone();
    out.lora = None;
    Ok((out, n))
}

/// An adapter file to merge into a plain checkpoint: diffusers' `pytorch_lora_weights.safetensors`
/// (keys `transformer.…lora_A.weight`) or PEFT's `adapter_model.safetensors` (`base_model.model.…`).
#[derive(Debug, Clone)]
pub struct ExternalLora {
    pub file: PathBuf,
    /// PEFT `lora_alpha`; None = the rank (scale 1, what diffusers assumes for a file without alphas).
    pub alpha: Option<f64>,
}

/// Reads an adapter file into our names, inferring rank and targets from its keys.
pub fn read_lora_file(
    path: &Path,
    alpha: Option<f64>,
) -> Result<(LoraConfig, HashMap<String, Tensor>)> {
    let raw = candle_core::safetensors::load(path, &Device::Cpu)?;
    let mut out = HashMap::new();
    let mut rank: Option<usize> = None;
    let mut found = std::collections::BTreeSet::new();
    for (k, t) in raw {
        let name = strip_lora_file_prefix(&k).to_string();
        let module = name.rsplit_once(".lora_").map(|(m, _)| m).unwrap_or("");
        let target = [
            (".attn1.to_q", "to_q"),
            (".attn1.to_k", "to_k"),
            (".attn1.to_v", "to_v"),
            (".attn1.to_out.0", "to_out"),
            (".ff.net.0.proj", "ff"),
            (".ff.net.2", "ff"),
        ]
        .iter()
        .find(|(suffix, _)| module.ends_with(suffix))
        .map(|(_, t)| *t);
        let (true, Some(target)) = (is_lora_key(&name), target) else {
            return Err(Error::checkpoint(
                path,
                format!("`{k}` is not a LoRA matrix of an attention/FFN linear (…to_q.lora_A.weight etc.)"),
            ));
        };
        if name.ends_with(LORA_A_SUFFIX) {
            let r = t.dim(0)?;
            if rank.is_some_and(|x| x != r) {
                return Err(Error::checkpoint(
                    path,
                    format!("`{k}` has rank {r}, other adapters {rank:?}"),
                ));
            }
            rank = Some(r);
        }
        found.insert(target);
        out.insert(name, t);
    }
    let rank = rank.ok_or_else(|| Error::checkpoint(path, "no `lora_A.weight` tensors"))?;
    let cfg = LoraConfig {
        rank,
        alpha: alpha.unwrap_or(rank as f64),
        targets: LORA_TARGETS
            .iter()
            .filter(|t| found.contains(*t))
            .map(|t| t.to_string())
            .collect(),
        dropout: 0.0,
    };
    Ok((cfg, out))
}

/// The transformer part of a checkpoint's config.json: `model` of a videovla config, or the
/// whole document for a bare transformer config.
fn model_section(doc: &mut Value) -> &mut Value {
    if doc.get("model").is_some_and(Value::is_object) && doc.get("_class_name").is_none() {
        doc.get_mut("model").expect("checked")
    } else {
        doc
    }
}

/// Reads `src` (a checkpoint directory with `config.json` carrying `model.lora`, or a run
/// directory), merges, and writes `dst` (must not exist unless `overwrite`): `config.json`
/// without `lora` (relative component paths made absolute when they exist next to the source),
/// `model.safetensors` in the source dtypes, and `norm_stats.json` when present. With
/// `external`, `src` is a plain checkpoint and the adapters come from that file.
pub fn merge_lora_checkpoint(
    src: &Path,
    dst: &Path,
    overwrite: bool,
    external: Option<&ExternalLora>,
) -> Result<MergeSummary> {
    let src = resolve_checkpoint(src)?;
    let cfg_path = src.join(CONFIG_FILE);
    let mut doc: Value = crate::error::read_json(&cfg_path)?;
    let mut cfg: TransformerConfig = serde_json::from_value(model_section(&mut doc).clone())
        .map_err(|e| Error::checkpoint(&cfg_path, format!("not a transformer config: {e}")))?;
    let mut tensors = HashMap::new();
    for f in crate::checkpoint::weight_files(&src)? {
        tensors.extend(candle_core::safetensors::load(&f, &Device::Cpu)?);
    }
    if let Some(x) = external {
        if cfg.lora.is_some() {
            return Err(Error::checkpoint(
                &cfg_path,
                "the checkpoint already has `model.lora` adapters; merge those first",
            ));
        }
        let (l, adapters) = read_lora_file(&x.file, x.alpha)?;
        cfg.lora = Some(l);
        tensors.extend(adapters);
    }
    cfg.validate("model.")?;
    let lora = cfg.lora.clone().ok_or_else(|| {
        Error::checkpoint(
            &cfg_path,
            "the config has no `model.lora` section: nothing to merge",
        )
    })?;
    let (_, modules) =
        merge_state_dict(&cfg, &mut tensors).map_err(|e| Error::checkpoint(&src, e.to_string()))?;
    // Drop `lora` from the document itself so every other field (and section) stays as written.
    if let Some(m) = model_section(&mut doc).as_object_mut() {
        m.remove("lora");
    }
    for (sec, key, _) in COMPONENT_SOURCES {
        if let Some(Value::String(s)) = doc.get(*sec).and_then(|v| v.get(*key)) {
            let p = Path::new(s);
            if p.is_relative() && src.join(p).exists() {
                let abs =
                    std::fs::canonicalize(src.join(p)).map_err(|e| Error::io(src.join(p), e))?;
                doc[*sec][*key] = Value::from(abs.to_string_lossy().into_owned());
            }
        }
    }

    if dst.exists() {
        if !overwrite {
            return Err(Error::checkpoint(
                dst,
                "output exists (pass --force to replace it)",
            ));
        }
        std::fs::remove_dir_all(dst).map_err(|e| Error::io(dst, e))?;
    }
    let (parent, tmp) = crate::util::fs::staging_dir_beside(dst, "merge")?;
    let write = || -> Result<()> {
        let model = tmp.join(MERGED_MODEL_FILE);
        crate::util::fs::write_safetensors(&model, &tensors)?;
        let c = tmp.join(CONFIG_FILE);
        let text = serde_json::to_string_pretty(&doc).map_err(|e| Error::msg(e.to_string()))?;
        std::fs::write(&c, text + "\n").map_err(|e| Error::io(&c, e))?;
        sync_file(&c)?;
        let ns = src.join(NORM_STATS_FILE);
        if ns.is_file() {
            let d = tmp.join(NORM_STATS_FILE);
            let bytes = std::fs::read(&ns).map_err(|e| Error::io(&ns, e))?;
            std::fs::write(&d, bytes).map_err(|e| Error::io(&d, e))?;
            sync_file(&d)?;
        }
        sync_file(&tmp)?;
        std::fs::rename(&tmp, dst).map_err(|e| Error::io(dst, e))?;
        sync_file(&parent)
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    Ok(MergeSummary {
        source: src,
        output: dst.to_path_buf(),
        modules,
        rank: lora.rank,
        alpha: lora.alpha,
        tensors: tensors.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::{expected_shapes, DitInputs, LoraConfig, Transformer};
    use candle_core::DType;
    use candle_nn::VarBuilder;

    fn cfg() -> TransformerConfig {
        TransformerConfig {
            lora: Some(LoraConfig {
                rank: 3,
                alpha: 5.0,
                targets: ["to_q", "to_k", "to_v", "to_out", "ff"]
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                dropout: 0.0,
            }),
            ..crate::test_util::tiny_transformer(6)
        }
    }

    fn random(cfg: &TransformerConfig) -> HashMap<String, Tensor> {
        expected_shapes(cfg)
            .into_iter()
            .map(|(k, s)| {
                let t = Tensor::randn(0f32, 0.3, s.as_slice(), &Device::Cpu).unwrap();
                (k, t)
            })
            .collect()
    }

    fn run(cfg: &TransformerConfig, t: &HashMap<String, Tensor>) -> (Tensor, Tensor) {
        let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
        let m = Transformer::new(cfg, vb).unwrap();
        let d = Device::Cpu;
        let mk = |s: &[usize], seed: f32| {
            let n: usize = s.iter().product();
            let v: Vec<f32> = (0..n).map(|i| ((i as f32 + seed) * 0.37).sin()).collect();
            Tensor::from_vec(v, s, &d).unwrap()
        };
        let x = mk(&[2, 3, 4, 8, 8], 1.0);
        let img = mk(&[2, 3, 4, 8, 8], 2.0);
        let txt = mk(&[2, 5, 12], 3.0);
        let a = mk(&[2, 6, 7], 4.0);
        let ts = Tensor::new(&[999f32, 10.0], &d).unwrap();
        let ids = Tensor::new(&[7u32, 1], &d).unwrap();
        let mut inp = DitInputs::new(&x, &txt, &ts);
        inp.image_latents = Some(&img);
        inp.actions = Some(&a);
        inp.robot_ids = Some(&ids);
        let o = m.forward(&inp).unwrap();
        (o.video, o.action.unwrap())
    }

    use crate::test_util::rel_l2 as rel;

    #[test]
    fn merged_model_equals_lora_model_and_differs_from_base() {
        let cfg = cfg();
        let t = random(&cfg);
        let (v_lora, a_lora) = run(&cfg, &t);
        let mut merged = t.clone();
        let (plain, n) = merge_state_dict(&cfg, &mut merged).unwrap();
        assert_eq!(n, 2 * 6);
        assert!(plain.lora.is_none());
        assert!(!merged.keys().any(|k| is_lora_key(k)));
        assert_eq!(
            merged
                .keys()
                .cloned()
                .collect::<std::collections::BTreeSet<_>>(),
            expected_shapes(&plain).into_keys().collect()
        );
        let (v_m, a_m) = run(&plain, &merged);
        let (rv, ra) = (rel(&v_m, &v_lora), rel(&a_m, &a_lora));
        assert!(
            rv < 1e-6 && ra < 1e-6,
            "merged vs LoRA: video {rv:e}, action {ra:e}"
        );
        // The base weights alone give something else (B != 0).
        let base: HashMap<String, Tensor> =
            t.into_iter().filter(|(k, _)| !is_lora_key(k)).collect();
        let (v_b, a_b) = run(&plain, &base);
        assert!(rel(&v_b, &v_lora) > 1e-3 && rel(&a_b, &a_lora) > 1e-3);
    }

    #[test]
    fn merges_a_diffusers_lora_file_into_a_plain_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = cfg();
        let t = random(&cfg);
        let (v_lora, _) = run(&cfg, &t);
        let (base, adapters): (HashMap<_, _>, HashMap<_, _>) =
            t.into_iter().partition(|(k, _)| !is_lora_key(k));
        let mut plain = cfg.clone();
        plain.lora = None;
        let src = dir.path().join("base");
        crate::models::transformer::load::save(&src, &plain, &base).unwrap();
        // diffusers' `save_lora_weights` layout: `transformer.` prefix, no alphas.
        let file = dir.path().join("pytorch_lora_weights.safetensors");
        let prefixed: HashMap<String, Tensor> = adapters
            .into_iter()
            .map(|(k, v)| (format!("transformer.{k}"), v))
            .collect();
        candle_core::safetensors::save(&prefixed, &file).unwrap();
        let (l, _) = read_lora_file(&file, None).unwrap();
        assert_eq!((l.rank, l.alpha), (3, 3.0));
        assert_eq!(l.targets, cfg.lora.as_ref().unwrap().targets);
        let dst = dir.path().join("merged");
        let ext = ExternalLora {
            file,
            alpha: Some(5.0),
        };
        let s = merge_lora_checkpoint(&src, &dst, false, Some(&ext)).unwrap();
        assert_eq!(s.modules, 12);
        let w = candle_core::safetensors::load(dst.join(MERGED_MODEL_FILE), &Device::Cpu).unwrap();
        let (v_m, _) = run(&plain, &w);
        assert!(rel(&v_m, &v_lora) < 1e-6);
    }

    #[test]
    fn merge_checkpoint_writes_plain_config_and_weights() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("ckpt");
        std::fs::create_dir_all(&src).unwrap();
        let cfg = cfg();
        let t = random(&cfg);
        candle_core::safetensors::save(&t, src.join("model.safetensors")).unwrap();
        let doc = serde_json::json!({"model": serde_json::to_value(&cfg).unwrap(), "vae": {"source": "vae"}});
        std::fs::create_dir_all(src.join("vae")).unwrap();
        std::fs::write(src.join(CONFIG_FILE), doc.to_string()).unwrap();
        std::fs::write(src.join(NORM_STATS_FILE), "{}").unwrap();
        let dst = dir.path().join("out").join("merged");
        let s = merge_lora_checkpoint(&src, &dst, false, None).unwrap();
        assert_eq!((s.modules, s.rank), (12, 3));
        let out: Value = crate::error::read_json(&dst.join(CONFIG_FILE)).unwrap();
        assert!(out["model"].get("lora").is_none());
        assert!(Path::new(out["vae"]["source"].as_str().unwrap()).is_absolute());
        assert!(dst.join(NORM_STATS_FILE).is_file());
        let w = candle_core::safetensors::load(dst.join(MERGED_MODEL_FILE), &Device::Cpu).unwrap();
        assert!(!w.keys().any(|k| is_lora_key(k)));
        // No temp dir left behind; a second run refuses to overwrite.
        let left: Vec<_> = std::fs::read_dir(dst.parent().unwrap()).unwrap().collect();
        assert_eq!(left.len(), 1);
        let e = merge_lora_checkpoint(&src, &dst, false, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("exists"), "{e}");
        // A checkpoint without LoRA is an error naming the section.
        let e = merge_lora_checkpoint(&dst, &dir.path().join("x"), false, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.lora"), "{e}");
    }
}
