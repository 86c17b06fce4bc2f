//! TensorBoard event files (`RUN_DIR/tb/events.out.tfevents.*`): TFRecord-framed `tensorflow.Event`
//! protos, written by hand (three small messages; no protobuf dependency), so TensorBoard and
//! `wandb sync --sync-tensorboard` read the run. Mirrors `tensorboard.summary.writer.EventFileWriter`.
//!
//! Field numbers are those of `tensorflow/core/util/event.proto` and `summary.proto`.

use crate::data::tfrecord::write_record;
use crate::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Folder of the event files inside a run directory.
pub const TB_DIR: &str = "tb";
/// `Event.file_version` of every event file TensorBoard writes.
const FILE_VERSION: &str = "brain.Event:2";
/// `SessionLog.SessionStatus.START`: TensorBoard drops the events at or past its step (a resume).
const SESSION_START: u64 = 1;

/// Protobuf wire encoding of the few fields the event messages need.
#[derive(Default)]
struct Proto(Vec<u8>);

impl Proto {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }
    fn key(&mut self, field: u32, wire: u8) {
        self.varint(((field as u64) << 3) | wire as u64);
    }
    fn uint(&mut self, field: u32, v: u64) {
        self.key(field, 0);
        self.varint(v);
    }
    fn double(&mut self, field: u32, v: f64) {
        self.key(field, 1);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn float(&mut self, field: u32, v: f32) {
        self.key(field, 5);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn bytes(&mut self, field: u32, b: &[u8]) {
        self.key(field, 2);
        self.varint(b.len() as u64);
        self.0.extend_from_slice(b);
    }
}

/// `Event { wall_time = 1, step = 2, file_version = 3 | summary = 5 | session_log = 7 }`.
fn event(step: u64, what_field: u32, what: &[u8]) -> Vec<u8> {
    let wall = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let mut e = Proto::default();
    e.double(1, wall);
    e.uint(2, step);
    e.bytes(what_field, what);
    e.0
}

/// `Summary { value = 1 }` holding one `Value { tag = 1, simple_value = 2 | image = 4 }`.
fn summary_value(tag: &str, value: impl FnOnce(&mut Proto)) -> Vec<u8> {
    let mut v = Proto::default();
    v.bytes(1, tag.as_bytes());
    value(&mut v);
    let mut s = Proto::default();
    s.bytes(1, &v.0);
    s.0
}

/// The non-finite spellings of `metrics.jsonl` (`"NaN"`, `"inf"`, `"-inf"`).
fn non_finite(t: &str) -> Option<f64> {
    match t {
        "NaN" => Some(f64::NAN),
        "inf" => Some(f64::INFINITY),
        "-inf" => Some(f64::NEG_INFINITY),
        _ => None,
    }
}

/// One event file, appended and flushed event by event (a crash loses at most the event in flight).
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Starts a new event file in `dir` (created if missing). `resume_step`: the step a resumed
    /// run continues from; TensorBoard then discards what an earlier file logged past it.
    pub fn create(dir: &Path, resume_step: Option<u64>) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .ok()
            .filter(|h| !h.is_empty() && !h.contains('/'))
            .unwrap_or_else(|| "localhost".into());
        // Zero-padded seconds and nanoseconds first: TensorBoard reads a directory's event files
        // sorted by name, so a resumed run's file must sort after the one it continues.
        let name = format!(
            "events.out.tfevents.{:010}.{:09}.{host}.{}",
            now.as_secs(),
            now.subsec_nanos(),
            std::process::id()
        );
        let path = dir.join(name);
        let file = File::create(&path).map_err(|e| Error::io(&path, e))?;
        let mut w = Self {
            path,
            out: BufWriter::new(file),
        };
        w.write(&event(0, 3, FILE_VERSION.as_bytes()))?;
        if let Some(step) = resume_step {
            let mut log = Proto::default();
            log.uint(1, SESSION_START);
            w.write(&event(step + 1, 7, &log.0))?;
        }
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, record: &[u8]) -> Result<()> {
        write_record(&mut self.out, record).map_err(|e| Error::io(&self.path, e))
    }

    /// Makes every event so far visible to readers.
    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().map_err(|e| Error::io(&self.path, e))
    }

    /// A scalar (`Summary.Value.simple_value`, a float32 as TensorBoard stores it).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        let s = summary_value(tag, |v| v.float(2, value as f32));
        self.write(&event(step, 5, &s))
    }

    /// An image (`Summary.Image`, PNG-encoded RGB).
    pub fn image(&mut self, tag: &str, step: u64, img: &image::RgbImage) -> Result<()> {
        let png = crate::video::png_bytes(img)?;
        let mut im = Proto::default();
        im.uint(1, img.height() as u64);
        im.uint(2, img.width() as u64);
        im.uint(3, 3); // colorspace: RGB
        im.bytes(4, &png);
        let s = summary_value(tag, |v| v.bytes(4, &im.0));
        self.write(&event(step, 5, &s))
    }

    /// Every number in a metrics record as a scalar `{prefix}/{key}` (arrays as `{key}/{index}`);
    /// the record's `step` is the event step. The same records as `metrics.jsonl`.
    pub fn record(&mut self, prefix: &str, rec: &serde_json::Value) -> Result<()> {
        let Some(obj) = rec.as_object() else {
            return Ok(());
        };
        let step = obj.get("step").and_then(|s| s.as_u64()).unwrap_or(0);
        for (k, v) in obj {
            if k == "step" {
                continue;
            }
            match v {
                serde_json::Value::Number(n) => {
                    if let Some(x) = n.as_f64() {
                        self.scalar(&format!("{prefix}/{k}"), step, x)?;
                    }
                }
                // metrics.jsonl spells non-finite values as strings; TensorBoard shows them as such.
                serde_json::Value::String(t) => {
                    if let Some(x) = non_finite(t) {
                        self.scalar(&format!("{prefix}/{k}"), step, x)?;
                    }
                }
                serde_json::Value::Array(items) => {
                    for (i, x) in items.iter().enumerate() {
                        if let Some(x) = x.as_f64().or_else(|| x.as_str().and_then(non_finite)) {
                            self.scalar(&format!("{prefix}/{k}/{i}"), step, x)?;
                        }
                    }
                }
                _ => {}
            }
        }
        self.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Splits TFRecord framing back into records.
    fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut i = 0;
        while i < bytes.len() {
            let len = u64::from_le_bytes(bytes[i..i + 8].try_into().unwrap()) as usize;
            out.push(bytes[i + 12..i + 12 + len].to_vec());
            i += 12 + len + 4;
        }
        out
    }

    #[test]
    fn varints_are_protobuf_encoded() {
        // Protobuf's own example: 150 encodes as 96 01; field 1 varint key 08.
        let mut p = Proto::default();
        p.uint(1, 150);
        assert_eq!(p.0, [0x08, 0x96, 0x01]);
        let mut p = Proto::default();
        p.float(2, 1.0);
        assert_eq!(p.0, [0x15, 0x00, 0x00, 0x80, 0x3f]);
    }

    #[test]
    fn file_starts_with_the_version_event_and_frames_each_scalar() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), None).unwrap();
        w.record(
            "train",
            &serde_json::json!({"step": 7, "loss": 0.5, "kind": "train"}),
        )
        .unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let recs = records(&std::fs::read(&path).unwrap());
        assert_eq!(recs.len(), 2);
        assert!(recs[0]
            .windows(FILE_VERSION.len())
            .any(|w| w == FILE_VERSION.as_bytes()));
        assert!(recs[1].windows(10).any(|w| w == b"train/loss"));
        assert!(path
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
            .contains("tfevents"));
    }
}
