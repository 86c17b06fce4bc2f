//! RLDS datasets as TFDS prepares them: `<name>/<version>/{dataset_info.json, features.json,
//! <name>-<split>.tfrecord-XXXXX-of-YYYYY}`, one `tf.train.Example` per episode.
//!
//! Decoding is driven by `features.json` (see [`super::features`]); per-step values of all T
//! steps are concatenated in one list (`tensorflow_datasets/core/example_serializer.py`), so
//! T = list length / elements per step.

use super::example::{parse_example, Example, Feature};
use super::features::{read_features, Dtype, Encoding, FeatureKind, FlatFeature};
use super::tfrecord::{index_shard, read_record_at, OnCorrupt, RecordPos, TfRecordReader};
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Encoded image container, sniffed from the magic bytes (the JSON's `encodingFormat` is often
/// missing or wrong in OXE copies).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Jpeg,
    Png,
    /// Binary PPM (`P6`): how decoded video frames are handed on (no codec round trip).
    Ppm,
    Unknown,
}

const JPEG_MAGIC: [u8; 2] = [0xff, 0xd8];
const PNG_MAGIC: [u8; 4] = [0x89, b'P', b'N', b'G'];
const PPM_MAGIC: [u8; 3] = [b'P', b'6', b'\n'];

pub fn sniff_image(b: &[u8]) -> ImageFormat {
    if b.starts_with(&JPEG_MAGIC) {
        ImageFormat::Jpeg
    } else if b.starts_with(&PNG_MAGIC) {
        ImageFormat::Png
    } else if b.starts_with(&PPM_MAGIC) {
        ImageFormat::Ppm
    } else {
        ImageFormat::Unknown
    }
}

/// The values of one key: per step (leading dim T) or per episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    /// Floating tensors (f64 stored in float_list is f32 on disk anyway).
    F32 {
        shape: Vec<usize>,
        data: Vec<f32>,
    },
    /// All integer dtypes.
    I64 {
        shape: Vec<usize>,
        data: Vec<i64>,
    },
    Bool {
        shape: Vec<usize>,
        data: Vec<bool>,
    },
    /// Text (UTF-8 bytes, one per element).
    Text(Vec<String>),
    /// Encoded images, one per element.
    Images(Vec<Vec<u8>>),
}

impl Values {
    /// Elements (steps for per-step keys).
    pub fn len(&self) -> usize {
        let per = |shape: &[usize], n: usize| {
            let e: usize = shape.iter().product();
            n.checked_div(e).unwrap_or(0)
        };
        match self {
            Values::F32 { shape, data } => per(shape, data.len()),
            Values::I64 { shape, data } => per(shape, data.len()),
            Values::Bool { shape, data } => per(shape, data.len()),
            Values::Text(v) => v.len(),
            Values::Images(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Floats of any numeric kind (bools as 0/1), row-major, with the per-element width.
    pub fn as_f32(&self) -> Option<(usize, Vec<f32>)> {
        match self {
            Values::F32 { shape, data } => Some((shape.iter().product(), data.clone())),
            Values::I64 { shape, data } => Some((
                shape.iter().product(),
                data.iter().map(|&x| x as f32).collect(),
            )),
            Values::Bool { shape, data } => Some((
                shape.iter().product(),
                data.iter().map(|&x| f32::from(u8::from(x))).collect(),
            )),
            _ => None,
        }
    }
}

/// One decoded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub num_steps: usize,
    /// Per-step keys without the `steps/` prefix (`observation/image`, `action/world_vector`).
    pub steps: BTreeMap<String, Values>,
    /// Episode-level keys (`episode_metadata/file_path`, `aspects/success`).
    pub meta: BTreeMap<String, Values>,
}

impl Episode {
    pub fn step(&self, key: &str) -> Result<&Values> {
        self.steps.get(key).ok_or_else(|| {
            let keys: Vec<&str> = self.steps.keys().map(String::as_str).collect();
            let hint = crate::util::did_you_mean(key, keys.iter().copied())
                .map(|k| format!(" (did you mean `{k}`?)"))
                .unwrap_or_default();
            Error::msg(format!(
                "episode has no step key `{key}`{hint}; keys: {}",
                keys.join(", ")
            ))
        })
    }
}

fn decode_raw(f: &FlatFeature, raw: &[Vec<u8>], what: &str) -> Result<Values> {
    let FeatureKind::Tensor {
        dtype,
        shape,
        encoding,
    } = &f.kind
    else {
        unreachable!("decode_raw is only called for tensors")
    };
    let w = dtype
        .width()
        .ok_or_else(|| Error::msg(format!("{what}: string tensors cannot be byte-encoded")))?;
    let mut bytes = Vec::new();
    for r in raw {
        if *encoding == Encoding::Zlib {
            let mut d = flate2::read::ZlibDecoder::new(&r[..]);
            d.read_to_end(&mut bytes)
                .map_err(|e| Error::msg(format!("{what}: bad zlib data: {e}")))?;
        } else {
            bytes.extend_from_slice(r);
        }
    }
    if bytes.len() % w != 0 {
        return Err(Error::msg(format!(
            "{what}: {} bytes is not a multiple of the {w}-byte dtype",
            bytes.len()
        )));
    }
    let shape = shape.iter().map(|d| d.unwrap_or(0)).collect::<Vec<_>>();
    let ch = bytes.chunks_exact(w);
    Ok(match dtype {
        Dtype::F32 => Values::F32 {
            shape,
            data: ch
                .map(|b| f32::from_le_bytes(b.try_into().expect("4")))
                .collect(),
        },
        Dtype::F64 => Values::F32 {
            shape,
            data: ch
                .map(|b| f64::from_le_bytes(b.try_into().expect("8")) as f32)
                .collect(),
        },
        Dtype::Bool => Values::Bool {
            shape,
            data: bytes.iter().map(|&b| b != 0).collect(),
        },
        Dtype::I64 => Values::I64 {
            shape,
            data: ch
                .map(|b| i64::from_le_bytes(b.try_into().expect("8")))
                .collect(),
        },
        Dtype::I32 => Values::I64 {
            shape,
            data: ch
                .map(|b| i64::from(i32::from_le_bytes(b.try_into().expect("4"))))
                .collect(),
        },
        Dtype::U32 => Values::I64 {
            shape,
            data: ch
                .map(|b| i64::from(u32::from_le_bytes(b.try_into().expect("4"))))
                .collect(),
        },
        Dtype::I16 => Values::I64 {
            shape,
            data: ch
                .map(|b| i64::from(i16::from_le_bytes(b.try_into().expect("2"))))
                .collect(),
        },
        Dtype::U16 => Values::I64 {
            shape,
            data: ch
                .map(|b| i64::from(u16::from_le_bytes(b.try_into().expect("2"))))
                .collect(),
        },
        Dtype::I8 => Values::I64 {
            shape,
            data: bytes.iter().map(|&b| i64::from(b as i8)).collect(),
        },
        Dtype::U8 => Values::I64 {
            shape,
            data: bytes.iter().map(|&b| i64::from(b)).collect(),
        },
        Dtype::Str => unreachable!("checked above"),
    })
}

fn decode_feature(f: &FlatFeature, v: Feature, what: &str) -> Result<Values> {
    let mismatch = |want: &str, got: &Feature| {
        Error::msg(format!(
            "{what}: features.json declares {want}, the Example holds a {} of {} values",
            got.kind(),
            got.len()
        ))
    };
    match (&f.kind, v) {
        (FeatureKind::Image { .. }, Feature::Bytes(b)) => {
            if let Some((i, _)) = b
                .iter()
                .enumerate()
                .find(|(_, x)| !x.is_empty() && sniff_image(x) == ImageFormat::Unknown)
            {
                return Err(Error::msg(format!(
                    "{what}: element {i} is neither JPEG (FF D8) nor PNG (89 50 4E 47)"
                )));
            }
            Ok(Values::Images(b))
        }
        (FeatureKind::Text, Feature::Bytes(b)) => Ok(Values::Text(
            b.into_iter()
                .map(|x| String::from_utf8_lossy(&x).into_owned())
                .collect(),
        )),
        (
            FeatureKind::Tensor {
                dtype,
                shape,
                encoding,
            },
            v,
        ) => {
            let shape_u: Vec<usize> = shape.iter().map(|d| d.unwrap_or(0)).collect();
            match (encoding, dtype, v) {
                (Encoding::Bytes | Encoding::Zlib, _, Feature::Bytes(b)) => decode_raw(f, &b, what),
                (Encoding::None, Dtype::F32 | Dtype::F64, Feature::Float(d)) => Ok(Values::F32 {
                    shape: shape_u,
                    data: d,
                }),
                (Encoding::None, Dtype::Bool, Feature::Int64(d)) => Ok(Values::Bool {
                    shape: shape_u,
                    data: d.into_iter().map(|x| x != 0).collect(),
                }),
                (Encoding::None, Dtype::Str, Feature::Bytes(b)) => Ok(Values::Text(
                    b.into_iter()
                        .map(|x| String::from_utf8_lossy(&x).into_owned())
                        .collect(),
                )),
                (Encoding::None, Dtype::Bool | Dtype::F32 | Dtype::F64 | Dtype::Str, g) => {
                    Err(mismatch(&format!("{dtype:?}"), &g))
                }
                (Encoding::None, _, Feature::Int64(d)) => Ok(Values::I64 {
                    shape: shape_u,
                    data: d,
                }),
                (_, _, g) => Err(mismatch(&format!("{dtype:?} ({encoding:?})"), &g)),
            }
        }
        (FeatureKind::Image { .. }, g) => Err(mismatch("an image (bytes_list)", &g)),
        (FeatureKind::Text, g) => Err(mismatch("text (bytes_list)", &g)),
    }
}

/// A record whose CRC held but whose bytes are no `tf.train.Example`: corrupt data that
/// `--skip-corrupt` may skip.
fn corrupt_proto(origin: &str, e: Error) -> Error {
    Error::CorruptData {
        origin: origin.to_string(),
        reason: format!("not a valid tf.train.Example protobuf: {e}"),
    }
}

/// Decodes one episode Example with the dataset's features.
pub fn decode_episode(features: &[FlatFeature], mut ex: Example, origin: &str) -> Result<Episode> {
    let mut steps = BTreeMap::new();
    let mut meta = BTreeMap::new();
    let mut num_steps: Option<(usize, String)> = None;
    for f in features {
        let key = f.example_key();
        let what = format!("{origin}: `{key}`");
        let Some(v) = ex.remove(&key) else {
            return Err(Error::msg(format!(
                "{what}: declared in features.json but missing from the Example"
            )));
        };
        let raw_len = v.len();
        let vals = decode_feature(f, v, &what)?;
        if f.in_steps {
            let t = match (&f.kind, f.elem_count()) {
                (
                    FeatureKind::Tensor {
                        encoding: Encoding::None,
                        ..
                    },
                    Some(n),
                ) if n > 0 => {
                    if raw_len % n != 0 {
                        return Err(Error::msg(format!(
                            "{what}: {raw_len} values is not a multiple of {n} per step"
                        )));
                    }
                    Some(raw_len / n)
                }
                (
                    FeatureKind::Tensor {
                        encoding: Encoding::None,
                        ..
                    },
                    _,
                ) => None,
                _ => Some(raw_len),
            };
            if let Some(t) = t {
                match &num_steps {
                    None => num_steps = Some((t, key.clone())),
                    Some((n, k)) if *n != t => {
                        return Err(Error::msg(format!(
                            "{what}: holds {t} steps but `{k}` holds {n}"
                        )))
                    }
                    _ => {}
                }
            }
            steps.insert(f.key.clone(), vals);
        } else {
            meta.insert(f.key.clone(), vals);
        }
    }
    Ok(Episode {
        num_steps: num_steps.map(|(n, _)| n).unwrap_or(0),
        steps,
        meta,
    })
}

/// Reading options shared by every shard.
#[derive(Debug, Clone, Copy)]
pub struct ReadOptions {
    /// Verify the data CRC of every record (the length CRC is always checked).
    pub verify_crc: bool,
    pub on_corrupt: OnCorrupt,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self {
            verify_crc: true,
            on_corrupt: OnCorrupt::Fail,
        }
    }
}

#[derive(Debug, serde::Deserialize)]
#[serde(rename_all = "camelCase")]
struct SplitInfo {
    name: String,
    #[serde(default)]
    shard_lengths: Vec<serde_json::Value>,
    #[serde(default)]
    filepath_template: Option<String>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(rename_all = "camelCase")]
struct DatasetInfo {
    name: String,
    #[serde(default)]
    version: Option<String>,
    #[serde(default)]
    file_format: Option<String>,
    #[serde(default)]
    splits: Vec<SplitInfo>,
}

const DEFAULT_TEMPLATE: &str = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}";

/// Finds the prepared version directory: `dir` itself, `dir/<latest version>`, or
/// `dir/<name>/<latest version>`.
pub fn find_version_dir(dir: &Path, name: Option<&str>) -> Result<PathBuf> {
    if dir.join("features.json").is_file() {
        return Ok(dir.to_path_buf());
    }
    let mut cands = vec![dir.to_path_buf()];
    if let Some(n) = name {
        cands.insert(0, dir.join(n));
    }
    for c in cands {
        let Ok(rd) = std::fs::read_dir(&c) else {
            continue;
        };
        let mut versions: Vec<(Vec<u64>, PathBuf)> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.join("features.json").is_file())
            .filter_map(|p| {
                let v: Option<Vec<u64>> = p
                    .file_name()?
                    .to_str()?
                    .split('.')
                    .map(|x| x.parse().ok())
                    .collect();
                v.map(|v| (v, p))
            })
            .collect();
        versions.sort();
        if let Some((_, p)) = versions.pop() {
            return Ok(p);
        }
    }
    Err(Error::msg(format!(
        "{}: no TFDS dataset here (expected features.json in it, in <version>/, or in {}<version>/)",
        dir.display(),
        name.map(|n| format!("{n}/")).unwrap_or_default()
    )))
}

/// An opened RLDS split: its shards indexed so episodes can be read in any order.
pub struct RldsDataset {
    pub dir: PathBuf,
    pub name: String,
    pub version: String,
    pub features: Vec<FlatFeature>,
    pub shards: Vec<PathBuf>,
    /// (shard index, record position) of every episode, in shard order.
    pub index: Vec<(usize, RecordPos)>,
    pub opts: ReadOptions,
}

impl RldsDataset {
    /// Opens `dir` (see [`find_version_dir`]) and indexes the split's shards from their headers.
    pub fn open(dir: &Path, name: Option<&str>, split: &str, opts: ReadOptions) -> Result<Self> {
        let dir = find_version_dir(dir, name)?;
        let features = read_features(&dir)?;
        let info_path = dir.join("dataset_info.json");
        let info: DatasetInfo = crate::error::read_json(&info_path)?;
        let fmt = info
            .file_format
            .clone()
            .unwrap_or_else(|| "tfrecord".into());
        if fmt != "tfrecord" {
            return Err(Error::msg(format!(
                "{}: fileFormat `{fmt}` is not supported (only tfrecord)",
                info_path.display()
            )));
        }
        let sp = info
            .splits
            .iter()
            .find(|s| s.name == split)
            .ok_or_else(|| {
                Error::msg(format!(
                    "{}: no split `{split}`; splits: {}",
                    info_path.display(),
                    info.splits
                        .iter()
                        .map(|s| s.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?;
        let n = sp.shard_lengths.len();
        let template = sp.filepath_template.as_deref().unwrap_or(DEFAULT_TEMPLATE);
        let shards: Vec<PathBuf> = (0..n)
            .map(|i| {
                dir.join(
                    template
                        .replace("{DATASET}", &info.name)
                        .replace("{SPLIT}", split)
                        .replace("{FILEFORMAT}", &fmt)
                        .replace("{SHARD_X_OF_Y}", &format!("{i:05}-of-{n:05}")),
                )
            })
            .collect();
        let mut index = Vec::new();
        for (si, s) in shards.iter().enumerate() {
            if !s.is_file() {
                return Err(Error::msg(format!(
                    "{}: shard listed in dataset_info.json is missing",
                    s.display()
                )));
            }
            let recs = index_shard(s, opts.on_corrupt)?;
            let want = sp.shard_lengths[si]
                .as_str()
                .and_then(|x| x.parse::<usize>().ok())
                .or_else(|| sp.shard_lengths[si].as_u64().map(|x| x as usize));
            if want.is_some_and(|w| w != recs.len()) {
                tracing::warn!(
                    "{}: {} records, dataset_info.json says {:?}",
                    s.display(),
                    recs.len(),
                    want
                );
            }
            index.extend(recs.into_iter().map(|r| (si, r)));
        }
        Ok(Self {
            dir,
            name: info.name,
            version: info.version.unwrap_or_default(),
            features,
            shards,
            index,
            opts,
        })
    }

    pub fn num_episodes(&self) -> usize {
        self.index.len()
    }

    /// Reads and decodes episode `i` (shard order).
    pub fn episode(&self, i: usize) -> Result<Episode> {
        let (si, pos) = *self.index.get(i).ok_or_else(|| {
            Error::msg(format!(
                "{}: episode {i} out of range ({} episodes)",
                self.dir.display(),
                self.index.len()
            ))
        })?;
        let path = &self.shards[si];
        let data = read_record_at(path, pos, self.opts.verify_crc)?;
        let origin = format!("{} @ byte {}", path.display(), pos.offset);
        let ex = parse_example(&data).map_err(|e| corrupt_proto(&origin, e))?;
        decode_episode(&self.features, ex, &origin)
    }

    /// Every episode in shard order, streaming each shard once.
    pub fn iter_episodes(&self) -> impl Iterator<Item = Result<Episode>> + '_ {
        self.shards.iter().flat_map(move |path| {
            let reader = TfRecordReader::open(path, self.opts.verify_crc, self.opts.on_corrupt);
            let iter: Box<dyn Iterator<Item = Result<Episode>>> = match reader {
                Err(e) => Box::new(std::iter::once(Err(e))),
                Ok(mut r) => Box::new(std::iter::from_fn(move || {
                    let next = r.next_record().transpose()?;
                    Some(next.and_then(|(pos, data)| {
                        let origin = format!("{} @ byte {}", path.display(), pos.offset);
                        let ex = parse_example(&data).map_err(|e| corrupt_proto(&origin, e))?;
                        decode_episode(&self.features, ex, &origin)
                    }))
                })),
            };
            iter
        })
    }
}
