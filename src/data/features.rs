//! TFDS `features.json`: the serialized `tfds.features` tree that says how each flattened
//! Example key is typed and shaped.
//!
//! Mirrors what `FeaturesDict.to_json()` writes (`tensorflow_datasets/core/features/*`):
//! `featuresDict.features{..}`, `sequence{feature,length}` (used by `Dataset` = RLDS `steps`),
//! `tensor{shape.dimensions,dtype,encoding}`, `image{shape,dtype,encodingFormat}`, `text{}`,
//! `classLabel{}`. Keys are flattened with `/` exactly as `ExampleSerializer` does.

use crate::{Error, Result};
use serde_json::Value;
use std::path::Path;

/// Element type of a tensor feature (`tf.dtypes` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    U16,
    U32,
    Bool,
    Str,
}

impl Dtype {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "float32" | "float16" | "bfloat16" => Dtype::F32,
            "float64" => Dtype::F64,
            "int64" => Dtype::I64,
            "int32" => Dtype::I32,
            "int16" => Dtype::I16,
            "int8" => Dtype::I8,
            "uint8" => Dtype::U8,
            "uint16" => Dtype::U16,
            "uint32" => Dtype::U32,
            "bool" => Dtype::Bool,
            "string" | "object" => Dtype::Str,
            _ => return None,
        })
    }
    /// Byte width for `encoding: bytes|zlib` tensors.
    pub fn width(self) -> Option<usize> {
        Some(match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 | Dtype::U32 => 4,
            Dtype::I16 | Dtype::U16 => 2,
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
            Dtype::Str => return None,
        })
    }
}

/// How a tensor's values are stored (`tensor_feature.Encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// A typed list (float_list / int64_list / bytes_list).
    None,
    /// One bytes entry per element holding the raw little-endian `tobytes()`.
    Bytes,
    /// Like `Bytes`, zlib-compressed.
    Zlib,
}

/// What one flattened key holds.
#[derive(Debug, Clone, PartialEq)]
pub enum FeatureKind {
    /// `shape` of one element (per step for `steps/...` keys); `None` for unknown dims (-1).
    Tensor {
        dtype: Dtype,
        shape: Vec<Option<usize>>,
        encoding: Encoding,
    },
    /// Encoded image bytes (JPEG/PNG; the format is sniffed, not trusted from the JSON).
    Image {
        shape: Vec<Option<usize>>,
        declared_format: Option<String>,
    },
    /// UTF-8 bytes.
    Text,
}

/// One flattened feature: `key` without the `steps/` prefix, `in_steps` for per-step values.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatFeature {
    pub key: String,
    pub in_steps: bool,
    pub kind: FeatureKind,
}

impl FlatFeature {
    /// The key as stored in the Example (`steps/observation/image`, `episode_metadata/x`).
    pub fn example_key(&self) -> String {
        if self.in_steps {
            format!("{STEPS_KEY}/{}", self.key)
        } else {
            self.key.clone()
        }
    }
    /// Number of scalars per element, when every dim is known.
    pub fn elem_count(&self) -> Option<usize> {
        match &self.kind {
            FeatureKind::Tensor { shape, .. } => {
                shape.iter().try_fold(1usize, |a, d| d.map(|d| a * d))
            }
            FeatureKind::Image { .. } | FeatureKind::Text => Some(1),
        }
    }
}

/// The RLDS sequence feature holding the steps.
pub const STEPS_KEY: &str = "steps";

fn shape_of(v: &Value) -> Vec<Option<usize>> {
    v.get("shape")
        .and_then(|s| s.get("dimensions"))
        .and_then(|d| d.as_array())
        .map(|dims| {
            dims.iter()
                .map(|d| {
                    let n = d
                        .as_str()
                        .and_then(|s| s.parse::<i64>().ok())
                        .or_else(|| d.as_i64())
                        .unwrap_or(-1);
                    usize::try_from(n).ok()
                })
                .collect()
        })
        .unwrap_or_default()
}

fn walk(
    node: &Value,
    prefix: &str,
    in_steps: bool,
    out: &mut Vec<FlatFeature>,
    origin: &str,
) -> Result<()> {
    let err = |what: String| Error::msg(format!("{origin}: feature `{prefix}`: {what}"));
    let class = node
        .get("pythonClassName")
        .and_then(|c| c.as_str())
        .unwrap_or("");
    if let Some(fd) = node.get("featuresDict") {
        let feats = fd
            .get("features")
            .and_then(|f| f.as_object())
            .ok_or_else(|| err("featuresDict without `features`".into()))?;
        for (k, v) in feats {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}/{k}")
            };
            walk(v, &key, in_steps, out, origin)?;
        }
        return Ok(());
    }
    if let Some(seq) = node.get("sequence") {
        if in_steps {
            return Err(err(
                "nested sequences (ragged values) are not supported inside steps".into(),
            ));
        }
        let inner = seq
            .get("feature")
            .ok_or_else(|| err("sequence without `feature`".into()))?;
        if prefix != STEPS_KEY {
            return Err(err(format!(
                "only the RLDS `{STEPS_KEY}` sequence is supported, found a sequence at `{prefix}`"
            )));
        }
        // The RLDS steps: keys below are stored relative to it, values concatenated over steps.
        walk(inner, "", true, out, origin)?;
        return Ok(());
    }
    let kind = if let Some(t) = node.get("tensor") {
        let dt = t.get("dtype").and_then(|d| d.as_str()).unwrap_or("");
        let dtype = Dtype::parse(dt).ok_or_else(|| err(format!("unsupported dtype `{dt}`")))?;
        let encoding = match t.get("encoding").and_then(|e| e.as_str()).unwrap_or("none") {
            "none" => Encoding::None,
            "bytes" => Encoding::Bytes,
            "zlib" => Encoding::Zlib,
            e => return Err(err(format!("unknown tensor encoding `{e}`"))),
        };
        FeatureKind::Tensor {
            dtype,
            shape: shape_of(t),
            encoding,
        }
    } else if let Some(im) = node.get("image") {
        FeatureKind::Image {
            shape: shape_of(im),
            declared_format: im
                .get("encodingFormat")
                .and_then(|f| f.as_str())
                .map(str::to_string),
        }
    } else if node.get("text").is_some() {
        FeatureKind::Text
    } else if node.get("classLabel").is_some() {
        FeatureKind::Tensor {
            dtype: Dtype::I64,
            shape: vec![],
            encoding: Encoding::None,
        }
    } else {
        return Err(err(format!(
            "unsupported feature type `{class}` (supported: FeaturesDict, Dataset/Sequence, Tensor, Scalar, Image, Text, ClassLabel)"
        )));
    };
    out.push(FlatFeature {
        key: prefix.to_string(),
        in_steps,
        kind,
    });
    Ok(())
}

/// Parses a `features.json` document into its flattened features.
pub fn parse_features(json: &Value, origin: &str) -> Result<Vec<FlatFeature>> {
    let mut out = Vec::new();
    walk(json, "", false, &mut out, origin)?;
    if !out.iter().any(|f| f.in_steps) {
        return Err(Error::msg(format!(
            "{origin}: no `{STEPS_KEY}` sequence feature: not an RLDS dataset"
        )));
    }
    Ok(out)
}

/// Reads and parses `<dir>/features.json`.
pub fn read_features(dir: &Path) -> Result<Vec<FlatFeature>> {
    let p = dir.join("features.json");
    let v: Value = crate::error::read_json(&p)?;
    parse_features(&v, &p.display().to_string())
}
