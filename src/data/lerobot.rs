//! LeRobot datasets, v3.0 and v2.x (`huggingface/lerobot: src/lerobot/datasets/`).
//!
//! v3.0: `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/chunk-*/file-*.parquet`, many
//! episodes per `data/chunk-{c:03}/file-{f:03}.parquet`. v2.x: `meta/{info,episodes,tasks}.jsonl`,
//! one `data/chunk-{c:03}/episode_{e:06}.parquet` per episode. Numeric features become
//! [`Values::F32`]/[`Values::I64`], image features (HF `Image` = struct{bytes,path}) become
//! [`Values::Images`], and the task string of each frame is exposed as step key `task`.
//! Video features (mp4, one file per episode in v2.x, many episodes concatenated in v3.0) are
//! decoded by [`crate::video::decode`] (H.264, and AV1 with the `av1` feature): row r
//! of an episode shows video frame `round((from_timestamp + timestamp[r]) · fps)`, as LeRobot's
//! `_query_videos` shifts `timestamp` by the episode's `videos/{key}/from_timestamp`. Decoded
//! frames are handed on as raw PPM (`P6`) bytes in [`Values::Images`], so windows treat image and
//! video features alike.

use super::image::encode_ppm;
use super::rlds::{Episode, Values};
use crate::{Error, Result};
use arrow_array::cast::AsArray;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One `info.json` feature.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct LeFeature {
    pub dtype: String,
    #[serde(default)]
    pub shape: Vec<usize>,
    /// Video features: `{video.codec, video.fps, ...}`.
    #[serde(default)]
    pub info: Option<serde_json::Value>,
}

/// The fields of `meta/info.json` this reader uses.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct LeInfo {
    pub codebase_version: String,
    pub fps: f64,
    pub features: BTreeMap<String, LeFeature>,
    #[serde(default)]
    pub total_episodes: usize,
    pub data_path: String,
    #[serde(default)]
    pub chunks_size: Option<usize>,
    /// Template of the video files (null without video features).
    #[serde(default)]
    pub video_path: Option<String>,
}

/// Where one video feature of an episode lives.
#[derive(Debug, Clone)]
struct VideoLoc {
    file: PathBuf,
    /// Start of the episode inside the file, seconds.
    from_timestamp: f64,
}

/// Where an episode's rows live.
#[derive(Debug, Clone)]
struct EpisodeLoc {
    file: PathBuf,
    length: usize,
    videos: BTreeMap<String, VideoLoc>,
}

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: LeInfo,
    /// task_index → task string.
    pub tasks: HashMap<i64, String>,
    episodes: BTreeMap<usize, EpisodeLoc>,
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    read_batches_except(path, &|_| false)
}

/// The batches of a parquet file without the top-level columns `skip` names: the parquet
/// reader's projection leaves them undecoded and unread (PNG bytes of image features).
fn read_batches_except(path: &Path, skip: &dyn Fn(&str) -> bool) -> Result<Vec<RecordBatch>> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // An undecodable parquet file is corrupt data (`--skip-corrupt` may skip its episodes).
    let perr = |e: &dyn std::fmt::Display| Error::CorruptData {
        origin: path.display().to_string(),
        reason: format!("parquet: {e}"),
    };
    let builder = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| perr(&e))?;
    // Arrow top-level field i is parquet root column i.
    let keep: Vec<usize> = builder
        .schema()
        .fields()
        .iter()
        .enumerate()
        .filter(|(_, f)| !skip(f.name()))
        .map(|(i, _)| i)
        .collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), keep);
    let reader = builder
        .with_projection(mask)
        .build()
        .map_err(|e| perr(&e))?;
    reader.map(|b| b.map_err(|e| perr(&e))).collect()
}

/// Which image and video features an episode read returns (numeric and text columns always).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSelect<'a> {
    /// Every image and video feature (videos decoded).
    All,
    /// None: no video is decoded and no image column is read (statistics, instruction scans).
    None,
    /// Only this feature (the registry's `image_key`: what training windows show).
    Only(&'a str),
}

impl FrameSelect<'_> {
    pub fn wants(&self, feature: &str) -> bool {
        match self {
            FrameSelect::All => true,
            FrameSelect::None => false,
            FrameSelect::Only(k) => *k == feature,
        }
    }
}

fn column<'a>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    b.column_by_name(name).ok_or_else(|| {
        Error::msg(format!(
            "{}: no column `{name}`; columns: {}",
            path.display(),
            b.schema()
                .fields()
                .iter()
                .map(|f| f.name().as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}

/// Integers of an int column (any width).
fn ints(a: &ArrayRef, what: &str) -> Result<Vec<i64>> {
    let c = arrow_cast(a, &DataType::Int64, what)?;
    Ok(c.as_primitive::<arrow_array::types::Int64Type>()
        .values()
        .to_vec())
}

fn arrow_cast(a: &ArrayRef, to: &DataType, what: &str) -> Result<ArrayRef> {
    use arrow_array::types::*;
    let n = a.len();
    let out: ArrayRef = match (a.data_type(), to) {
        (x, y) if x == y => a.clone(),
        (_, DataType::Int64) => {
            let v: Vec<i64> = match a.data_type() {
                DataType::Int32 => a
                    .as_primitive::<Int32Type>()
                    .values()
                    .iter()
                    .map(|&x| x.into())
                    .collect(),
                DataType::Int16 => a
                    .as_primitive::<Int16Type>()
                    .values()
                    .iter()
                    .map(|&x| x.into())
                    .collect(),
                DataType::Int8 => a
                    .as_primitive::<Int8Type>()
                    .values()
                    .iter()
                    .map(|&x| x.into())
                    .collect(),
                DataType::UInt8 => a
                    .as_primitive::<UInt8Type>()
                    .values()
                    .iter()
                    .map(|&x| x.into())
                    .collect(),
                DataType::UInt32 => a
                    .as_primitive::<UInt32Type>()
                    .values()
                    .iter()
                    .map(|&x| x.into())
                    .collect(),
                DataType::Boolean => (0..n).map(|i| i64::from(a.as_boolean().value(i))).collect(),
                t => return Err(Error::msg(format!("{what}: expected integers, found {t}"))),
            };
            std::sync::Arc::new(arrow_array::Int64Array::from(v))
        }
        (_, DataType::Float32) => {
            let v: Vec<f32> = match a.data_type() {
                DataType::Float64 => a
                    .as_primitive::<Float64Type>()
                    .values()
                    .iter()
                    .map(|&x| x as f32)
                    .collect(),
                DataType::Float16 => a
                    .as_primitive::<Float16Type>()
                    .values()
                    .iter()
                    .map(|x| x.to_f32())
                    .collect(),
                t => return Err(Error::msg(format!("{what}: expected floats, found {t}"))),
            };
            std::sync::Arc::new(arrow_array::Float32Array::from(v))
        }
        (t, to) => return Err(Error::msg(format!("{what}: cannot read {t} as {to}"))),
    };
    Ok(out)
}

/// Flattens a (fixed-size) list column of numbers, or a scalar column, into values.
fn numeric(a: &ArrayRef, rows: &[usize], float: bool, what: &str) -> Result<(usize, Vec<f64>)> {
    let (inner, width, offsets): (ArrayRef, usize, Vec<(usize, usize)>) = match a.data_type() {
        DataType::FixedSizeList(_, w) => {
            let l = a.as_fixed_size_list();
            let w = *w as usize;
            (
                l.values().clone(),
                w,
                rows.iter().map(|&r| (r * w, w)).collect(),
            )
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let off = l.value_offsets();
            let o: Vec<(usize, usize)> = rows
                .iter()
                .map(|&r| (off[r] as usize, (off[r + 1] - off[r]) as usize))
                .collect();
            let w = o.first().map(|x| x.1).unwrap_or(0);
            if o.iter().any(|x| x.1 != w) {
                return Err(Error::msg(format!("{what}: rows of different lengths")));
            }
            (l.values().clone(), w, o)
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let off = l.value_offsets();
            let o: Vec<(usize, usize)> = rows
                .iter()
                .map(|&r| (off[r] as usize, (off[r + 1] - off[r]) as usize))
                .collect();
            let w = o.first().map(|x| x.1).unwrap_or(0);
            (l.values().clone(), w, o)
        }
        _ => (a.clone(), 1, rows.iter().map(|&r| (r, 1)).collect()),
    };
    let vals: Vec<f64> = if float {
        let c = arrow_cast(&inner, &DataType::Float32, what)?;
        let p = c.as_primitive::<arrow_array::types::Float32Type>();
        offsets
            .iter()
            .flat_map(|&(o, w)| (o..o + w).map(|i| f64::from(p.value(i))))
            .collect()
    } else {
        let c = arrow_cast(&inner, &DataType::Int64, what)?;
        let p = c.as_primitive::<arrow_array::types::Int64Type>();
        offsets
            .iter()
            .flat_map(|&(o, w)| (o..o + w).map(|i| p.value(i) as f64))
            .collect()
    };
    Ok((width, vals))
}

fn image_bytes(a: &ArrayRef, rows: &[usize], what: &str) -> Result<Vec<Vec<u8>>> {
    let DataType::Struct(_) = a.data_type() else {
        return Err(Error::msg(format!(
            "{what}: image column is {}, expected struct{{bytes,path}}",
            a.data_type()
        )));
    };
    let s = a.as_struct();
    let b = s
        .column_by_name("bytes")
        .ok_or_else(|| Error::msg(format!("{what}: image struct without `bytes`")))?;
    let get = |i: usize| -> Vec<u8> {
        match b.data_type() {
            DataType::LargeBinary => b.as_binary::<i64>().value(i).to_vec(),
            _ => b.as_binary::<i32>().value(i).to_vec(),
        }
    };
    Ok(rows.iter().map(|&r| get(r)).collect())
}

/// v3.0 default `video_path` (`DEFAULT_VIDEO_PATH` of lerobot `datasets/utils.py`).
const DEFAULT_VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// v2.x default `video_path`.
const LEGACY_VIDEO_PATH: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";

/// Row `i` of a utf8 or large_utf8 column.
fn string_at(a: &ArrayRef, i: usize) -> String {
    match a.data_type() {
        DataType::LargeUtf8 => a.as_string::<i64>().value(i).to_string(),
        _ => a.as_string::<i32>().value(i).to_string(),
    }
}

fn fmt_template(t: &str, chunk: usize, file: usize, episode: usize) -> String {
    t.replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
        .replace("{episode_chunk:03d}", &format!("{chunk:03}"))
        .replace("{episode_index:06d}", &format!("{episode:06}"))
}

impl LeRobotDataset {
    pub fn open(root: &Path) -> Result<Self> {
        let info_path = root.join("meta").join("info.json");
        let info: LeInfo = crate::error::read_json(&info_path)?;
        let v3 = info.codebase_version.starts_with("v3");
        if !v3 && !info.codebase_version.starts_with("v2") {
            return Err(Error::msg(format!(
                "{}: codebase_version `{}` not supported (v2.x, v3.0)",
                info_path.display(),
                info.codebase_version
            )));
        }
        let mut tasks = HashMap::new();
        let mut episodes = BTreeMap::new();
        if v3 {
            let tp = root.join("meta").join("tasks.parquet");
            for b in read_batches(&tp)? {
                let idx = ints(column(&b, "task_index", &tp)?, "task_index")?;
                // pandas writes the task string as the index column.
                let names = ["task", "__index_level_0__"]
                    .iter()
                    .find_map(|n| b.column_by_name(n))
                    .ok_or_else(|| {
                        Error::msg(format!("{}: no task string column", tp.display()))
                    })?;
                for (i, &ti) in idx.iter().enumerate() {
                    tasks.insert(ti, string_at(names, i));
                }
            }
            let mut files: Vec<PathBuf> = Vec::new();
            let ed = root.join("meta").join("episodes");
            for c in std::fs::read_dir(&ed).map_err(|e| Error::io(&ed, e))? {
                let c = c.map_err(|e| Error::io(&ed, e))?.path();
                for f in std::fs::read_dir(&c).map_err(|e| Error::io(&c, e))? {
                    let f = f.map_err(|e| Error::io(&c, e))?.path();
                    if f.extension().is_some_and(|x| x == "parquet") {
                        files.push(f);
                    }
                }
            }
            files.sort();
            for p in files {
                for b in read_batches(&p)? {
                    let ep = ints(column(&b, "episode_index", &p)?, "episode_index")?;
                    let len = ints(column(&b, "length", &p)?, "length")?;
                    let ch = ints(column(&b, "data/chunk_index", &p)?, "data/chunk_index")?;
                    let fi = ints(column(&b, "data/file_index", &p)?, "data/file_index")?;
                    // videos/{key}/{chunk_index,file_index,from_timestamp} per video feature.
                    let mut vcols = Vec::new();
                    for (key, f) in &info.features {
                        if f.dtype != "video" {
                            continue;
                        }
                        let col = |c: &str| column(&b, &format!("videos/{key}/{c}"), &p);
                        let from = col("from_timestamp")?;
                        let from = arrow_cast(from, &DataType::Float64, "from_timestamp")
                            .or_else(|_| arrow_cast(from, &DataType::Float32, "from_timestamp"))?;
                        let from: Vec<f64> = match from.data_type() {
                            DataType::Float64 => from
                                .as_primitive::<arrow_array::types::Float64Type>()
                                .values()
                                .to_vec(),
                            _ => from
                                .as_primitive::<arrow_array::types::Float32Type>()
                                .values()
                                .iter()
                                .map(|&x| f64::from(x))
                                .collect(),
                        };
                        vcols.push((
                            key.clone(),
                            ints(col("chunk_index")?, "chunk_index")?,
                            ints(col("file_index")?, "file_index")?,
                            from,
                        ));
                    }
                    for i in 0..ep.len() {
                        let file = root.join(fmt_template(
                            &info.data_path,
                            ch[i] as usize,
                            fi[i] as usize,
                            ep[i] as usize,
                        ));
                        let mut videos = BTreeMap::new();
                        for (key, vc, vf, from) in &vcols {
                            let t = info.video_path.as_deref().unwrap_or(DEFAULT_VIDEO_PATH);
                            let t = t.replace("{video_key}", key);
                            videos.insert(
                                key.clone(),
                                VideoLoc {
                                    file: root.join(fmt_template(
                                        &t,
                                        vc[i] as usize,
                                        vf[i] as usize,
                                        ep[i] as usize,
                                    )),
                                    from_timestamp: from[i],
                                },
                            );
                        }
                        episodes.insert(
                            ep[i] as usize,
                            EpisodeLoc {
                                file,
                                length: len[i] as usize,
                                videos,
                            },
                        );
                    }
                }
            }
        } else {
            let lines = |name: &str| -> Result<Vec<serde_json::Value>> {
                let p = root.join("meta").join(name);
                crate::error::read_to_string(&p)?
                    .lines()
                    .filter(|l| !l.trim().is_empty())
                    .map(|l| {
                        serde_json::from_str(l).map_err(|source| Error::Json {
                            path: p.clone(),
                            source,
                        })
                    })
                    .collect()
            };
            for t in lines("tasks.jsonl")? {
                tasks.insert(
                    t["task_index"].as_i64().unwrap_or(0),
                    t["task"].as_str().unwrap_or("").to_string(),
                );
            }
            let chunks = info.chunks_size.unwrap_or(1000);
            for e in lines("episodes.jsonl")? {
                let ep = e["episode_index"].as_u64().unwrap_or(0) as usize;
                let file = root.join(fmt_template(&info.data_path, ep / chunks, 0, ep));
                // v2.x: one video per episode, starting at t = 0.
                let mut videos = BTreeMap::new();
                for (key, f) in &info.features {
                    if f.dtype != "video" {
                        continue;
                    }
                    let t = info.video_path.as_deref().unwrap_or(LEGACY_VIDEO_PATH);
                    let t = t.replace("{video_key}", key);
                    videos.insert(
                        key.clone(),
                        VideoLoc {
                            file: root.join(fmt_template(&t, ep / chunks, 0, ep)),
                            from_timestamp: 0.0,
                        },
                    );
                }
                episodes.insert(
                    ep,
                    EpisodeLoc {
                        file,
                        length: e["length"].as_u64().unwrap_or(0) as usize,
                        videos,
                    },
                );
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
        })
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Episode `i` (the i-th episode index in ascending order) with every image and video
    /// feature. `task_key` names the step key the per-frame task strings are exposed under.
    pub fn episode(&self, i: usize, task_key: &str) -> Result<Episode> {
        self.episode_with(i, task_key, FrameSelect::All)
    }

    /// [`episode`](Self::episode) with only the image/video features `frames` selects: the
    /// others are neither read from parquet nor decoded, and are absent from the episode.
    pub fn episode_with(&self, i: usize, task_key: &str, frames: FrameSelect) -> Result<Episode> {
        let (&ep_idx, loc) = self.episodes.iter().nth(i).ok_or_else(|| {
            Error::msg(format!(
                "{}: episode {i} out of range ({})",
                self.root.display(),
                self.episodes.len()
            ))
        })?;
        let skip = |c: &str| {
            self.info
                .features
                .get(c)
                .is_some_and(|f| matches!(f.dtype.as_str(), "image" | "video") && !frames.wants(c))
        };
        let batches = read_batches_except(&loc.file, &skip)?;
        let mut steps: BTreeMap<String, Values> = BTreeMap::new();
        let mut n = 0;
        let mut parts: BTreeMap<String, Vec<Values>> = BTreeMap::new();
        for b in &batches {
            let epcol = ints(column(b, "episode_index", &loc.file)?, "episode_index")?;
            let rows: Vec<usize> = (0..b.num_rows())
                .filter(|&r| epcol[r] as usize == ep_idx)
                .collect();
            if rows.is_empty() {
                continue;
            }
            n += rows.len();
            for (name, f) in &self.info.features {
                if skip(name) {
                    continue;
                }
                let what = format!("{} `{name}`", loc.file.display());
                let v = match f.dtype.as_str() {
                    "video" => {
                        if b.column_by_name(name).is_none() {
                            continue;
                        }
                        return Err(Error::msg(format!("{what}: unexpected video column")));
                    }
                    "image" => {
                        Values::Images(image_bytes(column(b, name, &loc.file)?, &rows, &what)?)
                    }
                    "string" => {
                        let c = column(b, name, &loc.file)?;
                        Values::Text(rows.iter().map(|&r| string_at(c, r)).collect())
                    }
                    dt => {
                        let float = dt.starts_with("float");
                        let (w, vals) = numeric(column(b, name, &loc.file)?, &rows, float, &what)?;
                        let shape = if f.shape.iter().product::<usize>() == w {
                            f.shape.clone()
                        } else {
                            vec![w]
                        };
                        let shape = if shape == [1] { vec![] } else { shape };
                        if dt == "bool" {
                            Values::Bool {
                                shape,
                                data: vals.iter().map(|&x| x != 0.0).collect(),
                            }
                        } else if float {
                            Values::F32 {
                                shape,
                                data: vals.iter().map(|&x| x as f32).collect(),
                            }
                        } else {
                            Values::I64 {
                                shape,
                                data: vals.iter().map(|&x| x as i64).collect(),
                            }
                        }
                    }
                };
                parts.entry(name.clone()).or_default().push(v);
            }
        }
        for (k, vs) in parts {
            let mut it = vs.into_iter();
            let mut acc = it.next().expect("at least one part");
            for v in it {
                match (&mut acc, v) {
                    (Values::F32 { data, .. }, Values::F32 { data: d, .. }) => data.extend(d),
                    (Values::I64 { data, .. }, Values::I64 { data: d, .. }) => data.extend(d),
                    (Values::Bool { data, .. }, Values::Bool { data: d, .. }) => data.extend(d),
                    (Values::Text(a), Values::Text(b)) => a.extend(b),
                    (Values::Images(a), Values::Images(b)) => a.extend(b),
                    _ => unreachable!("one feature has one kind"),
                }
            }
            steps.insert(k, acc);
        }
        if n != loc.length {
            tracing::warn!(
                "{}: episode {ep_idx} has {n} rows, metadata says {}",
                loc.file.display(),
                loc.length
            );
        }
        if let Some(Values::I64 { data, .. }) = steps.get("task_index") {
            let t = data
                .iter()
                .map(|ti| self.tasks.get(ti).cloned().unwrap_or_default())
                .collect();
            steps.insert(task_key.to_string(), Values::Text(t));
        }
        for (name, f) in &self.info.features {
            if f.dtype == "video" && frames.wants(name) && !steps.contains_key(name) {
                let v = self.video_frames(name, f, loc, &steps)?;
                steps.insert(name.clone(), v);
            }
        }
        let mut meta = BTreeMap::new();
        meta.insert(
            "episode_index".to_string(),
            Values::I64 {
                shape: vec![],
                data: vec![ep_idx as i64],
            },
        );
        Ok(Episode {
            num_steps: n,
            steps,
            meta,
        })
    }

    /// Decodes the frames of video feature `name` for the rows of one episode (`timestamp`
    /// column + the episode's `from_timestamp`), as raw PPM bytes.
    fn video_frames(
        &self,
        name: &str,
        f: &LeFeature,
        loc: &EpisodeLoc,
        steps: &BTreeMap<String, Values>,
    ) -> Result<Values> {
        let v = loc.videos.get(name).ok_or_else(|| {
            Error::msg(format!(
                "{}: video feature `{name}`: no videos/{name}/* entry in meta/episodes",
                self.root.display()
            ))
        })?;
        let Some(Values::F32 { data: ts, .. }) = steps.get("timestamp") else {
            return Err(Error::msg(format!(
                "{}: video feature `{name}` needs the `timestamp` column",
                loc.file.display()
            )));
        };
        let fps = f
            .info
            .as_ref()
            .and_then(|i| i.get("video.fps"))
            .and_then(|x| x.as_f64())
            .unwrap_or(self.info.fps);
        let idx: Vec<usize> = ts
            .iter()
            .map(|&t| ((v.from_timestamp + f64::from(t)) * fps).round().max(0.0) as usize)
            .collect();
        if idx.is_empty() {
            return Ok(Values::Images(Vec::new()));
        }
        let (lo, hi) = (
            *idx.iter().min().expect("non-empty"),
            *idx.iter().max().expect("non-empty"),
        );
        let mut track = crate::video::decode::VideoTrack::open(&v.file)?;
        let frames = track.frames(lo, hi).map_err(|e| {
            Error::msg(format!(
                "video feature `{name}` (episode from_timestamp {}): {e}",
                v.from_timestamp
            ))
        })?;
        // Raw PPM: the window builder reads it back with a copy, not a codec round trip.
        let ppm = idx
            .iter()
            .map(|&k| {
                let f = &frames[k - lo];
                encode_ppm(f.width() as usize, f.height() as usize, f.as_raw())
            })
            .collect();
        Ok(Values::Images(ppm))
    }

    /// Features stored as mp4 video.
    pub fn video_keys(&self) -> Vec<&str> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.as_str())
            .collect()
    }
}
