//! TFRecord framing: `u64 len | u32 masked_crc32c(len) | data | u32 masked_crc32c(data)`.
//!
//! Mirrors `tensorflow/core/lib/io/record_reader.cc` (both checksums verified) without
//! TensorFlow. A bad record is reported with its shard path and byte offset, and either stops
//! the read ([`OnCorrupt::Fail`]) or is skipped with a warning ([`OnCorrupt::Skip`]).

use crate::{Error, Result};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Added after rotating the CRC (TF's `kMaskDelta`), so CRCs of CRCs stay distinguishable.
const MASK_DELTA: u32 = 0xa282_ead8;
/// `u64` length + its `u32` masked CRC.
const HEADER_LEN: usize = 12;
/// The `u32` masked CRC that follows the payload.
const FOOTER_LEN: usize = 4;
/// Refuse records larger than this (a corrupt length would otherwise allocate terabytes).
pub const MAX_RECORD_LEN: u64 = 1 << 32;

/// `crc32c` rotated right by 15 plus [`MASK_DELTA`] (TF `crc32c::Mask`).
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

/// What to do with a record whose framing or checksum is wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnCorrupt {
    /// Return an error naming the shard and byte offset (the default: corrupt data is a bug).
    #[default]
    Fail,
    /// Log a warning and move on (a bad length ends the shard: nothing after it can be framed).
    Skip,
}

/// Where one record lives inside a shard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordPos {
    /// Byte offset of the record's header in the shard.
    pub offset: u64,
    /// Payload length in bytes.
    pub len: u64,
}

/// A record that failed its checks.
#[derive(Debug, Clone)]
pub struct CorruptRecord {
    pub path: PathBuf,
    pub offset: u64,
    pub reason: String,
}

impl CorruptRecord {
    fn into_error(self) -> Error {
        Error::CorruptData {
            origin: self.path.display().to_string(),
            reason: format!(
                "corrupt TFRecord at byte offset {}: {}",
                self.offset, self.reason
            ),
        }
    }
}

/// Sequential reader of one TFRecord shard.
pub struct TfRecordReader {
    path: PathBuf,
    file: BufReader<File>,
    pos: u64,
    file_len: u64,
    verify: bool,
    on_corrupt: OnCorrupt,
    corrupt: Vec<CorruptRecord>,
    done: bool,
}

impl TfRecordReader {
    /// Opens `path`; `verify` turns both CRC checks on (framing is always checked).
    pub fn open(path: &Path, verify: bool, on_corrupt: OnCorrupt) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        Ok(Self {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 20, file),
            pos: 0,
            file_len,
            verify,
            on_corrupt,
            corrupt: Vec::new(),
            done: false,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records skipped so far under [`OnCorrupt::Skip`].
    pub fn corrupt_records(&self) -> &[CorruptRecord] {
        &self.corrupt
    }

    fn corrupt(&mut self, offset: u64, reason: String) -> Result<()> {
        let rec = CorruptRecord {
            path: self.path.clone(),
            offset,
            reason,
        };
        match self.on_corrupt {
            OnCorrupt::Fail => Err(rec.into_error()),
            OnCorrupt::Skip => {
                tracing::warn!(
                    "{}: skipping corrupt TFRecord at byte offset {}: {}",
                    rec.path.display(),
                    rec.offset,
                    rec.reason
                );
                self.corrupt.push(rec);
                Ok(())
            }
        }
    }

    /// Jumps to a record start found earlier by [`index_shard`].
    pub fn seek(&mut self, offset: u64) -> Result<()> {
        self.file
            .seek(SeekFrom::Start(offset))
            .map_err(|e| Error::io(&self.path, e))?;
        self.pos = offset;
        self.done = false;
        Ok(())
    }

    /// The next record's payload and position, `None` at the end of the shard.
    pub fn next_record(&mut self) -> Result<Option<(RecordPos, Vec<u8>)>> {
        loop {
            if self.done || self.pos >= self.file_len {
                return Ok(None);
            }
            let offset = self.pos;
            let mut header = [0u8; HEADER_LEN];
            if self.file_len - offset < HEADER_LEN as u64 {
                self.done = true;
                self.corrupt(
                    offset,
                    format!(
                        "truncated header: {} bytes left, a header needs {HEADER_LEN}",
                        self.file_len - offset
                    ),
                )?;
                return Ok(None);
            }
            self.file
                .read_exact(&mut header)
                .map_err(|e| Error::io(&self.path, e))?;
            let len = u64::from_le_bytes(header[..8].try_into().expect("8 bytes"));
            let len_crc = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
            // A bad length cannot be skipped past: everything after it is unframed.
            if masked_crc32c(&header[..8]) != len_crc {
                self.done = true;
                self.corrupt(offset, format!("length CRC mismatch (length field {len})"))?;
                return Ok(None);
            }
            let end = offset + (HEADER_LEN + FOOTER_LEN) as u64 + len;
            if len > MAX_RECORD_LEN || end > self.file_len {
                self.done = true;
                self.corrupt(
                    offset,
                    format!(
                        "record of {len} bytes runs past the end of the {}-byte file",
                        self.file_len
                    ),
                )?;
                return Ok(None);
            }
            let mut data = vec![0u8; len as usize];
            self.file
                .read_exact(&mut data)
                .map_err(|e| Error::io(&self.path, e))?;
            let mut footer = [0u8; FOOTER_LEN];
            self.file
                .read_exact(&mut footer)
                .map_err(|e| Error::io(&self.path, e))?;
            self.pos = end;
            if self.verify {
                let want = u32::from_le_bytes(footer);
                let got = masked_crc32c(&data);
                if want != got {
                    self.corrupt(
                        offset,
                        format!(
                            "data CRC mismatch over {len} bytes (stored {want:#010x}, computed {got:#010x})"
                        ),
                    )?;
                    continue;
                }
            }
            return Ok(Some((RecordPos { offset, len }, data)));
        }
    }
}

impl Iterator for TfRecordReader {
    type Item = Result<Vec<u8>>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record().transpose().map(|r| r.map(|(_, d)| d))
    }
}

/// Reads one record at a known position (random access for shuffled training).
pub fn read_record_at(path: &Path, pos: RecordPos, verify: bool) -> Result<Vec<u8>> {
    let mut r = TfRecordReader::open(path, verify, OnCorrupt::Fail)?;
    r.seek(pos.offset)?;
    match r.next_record()? {
        Some((p, d)) if p.len == pos.len => Ok(d),
        Some((p, _)) => Err(Error::msg(format!(
            "{}: record at byte offset {} is {} bytes, the index says {}",
            path.display(),
            pos.offset,
            p.len,
            pos.len
        ))),
        None => Err(Error::msg(format!(
            "{}: no record at byte offset {}",
            path.display(),
            pos.offset
        ))),
    }
}

/// Positions of every record in a shard from the headers alone (length CRCs checked; payloads
/// are seeked over, not read).
pub fn index_shard(path: &Path, on_corrupt: OnCorrupt) -> Result<Vec<RecordPos>> {
    let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut out = Vec::new();
    let mut offset = 0u64;
    let fail = |offset: u64, reason: String| -> Result<()> {
        let rec = CorruptRecord {
            path: path.to_path_buf(),
            offset,
            reason,
        };
        match on_corrupt {
            OnCorrupt::Fail => Err(rec.into_error()),
            OnCorrupt::Skip => {
                tracing::warn!(
                    "{}: corrupt TFRecord at byte offset {}: {}; ignoring the rest of the shard",
                    rec.path.display(),
                    rec.offset,
                    rec.reason
                );
                Ok(())
            }
        }
    };
    while offset < file_len {
        if file_len - offset < HEADER_LEN as u64 {
            fail(offset, "truncated header".into())?;
            break;
        }
        let mut header = [0u8; HEADER_LEN];
        f.seek(SeekFrom::Start(offset))
            .and_then(|_| f.read_exact(&mut header))
            .map_err(|e| Error::io(path, e))?;
        let len = u64::from_le_bytes(header[..8].try_into().expect("8 bytes"));
        let len_crc = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
        if masked_crc32c(&header[..8]) != len_crc {
            fail(offset, format!("length CRC mismatch (length field {len})"))?;
            break;
        }
        let end = offset + (HEADER_LEN + FOOTER_LEN) as u64 + len;
        if len > MAX_RECORD_LEN || end > file_len {
            fail(offset, format!("record of {len} bytes runs past the end"))?;
            break;
        }
        out.push(RecordPos { offset, len });
        offset = end;
    }
    Ok(out)
}

/// Appends one framed record (used by tests and the benchmark's shard generator).
pub fn write_record<W: Write>(w: &mut W, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    w.write_all(&len)?;
    w.write_all(&masked_crc32c(&len).to_le_bytes())?;
    w.write_all(data)?;
    w.write_all(&masked_crc32c(data).to_le_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_tensorflow() {
        // CRC-32C check value from RFC 3720 for "123456789".
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        // TF's Mask: ((crc >> 15) | (crc << 17)) + kMaskDelta, written out on purpose.
        let crc: u64 = 0xe306_9283;
        let rotated = ((crc >> 15) | (crc << 17)) & 0xffff_ffff;
        assert_eq!(
            u64::from(masked_crc32c(b"123456789")),
            (rotated + u64::from(MASK_DELTA)) & 0xffff_ffff
        );
    }

    #[test]
    fn roundtrip_and_flipped_byte() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.tfrecord");
        let mut buf = Vec::new();
        for r in [&b"hello"[..], b"", b"world!!"] {
            write_record(&mut buf, r).unwrap();
        }
        std::fs::write(&p, &buf).unwrap();
        let recs: Vec<_> = TfRecordReader::open(&p, true, OnCorrupt::Fail)
            .unwrap()
            .collect::<Result<_>>()
            .unwrap();
        assert_eq!(recs, vec![b"hello".to_vec(), vec![], b"world!!".to_vec()]);
        let idx = index_shard(&p, OnCorrupt::Fail).unwrap();
        assert_eq!(idx.len(), 3);
        assert_eq!(read_record_at(&p, idx[2], true).unwrap(), b"world!!");

        // Flip one payload byte of the first record: fatal by default, skippable by flag.
        let mut bad = buf.clone();
        bad[HEADER_LEN + 1] ^= 0x40;
        std::fs::write(&p, &bad).unwrap();
        let err = TfRecordReader::open(&p, true, OnCorrupt::Fail)
            .unwrap()
            .collect::<Result<Vec<_>>>()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("byte offset 0") && err.contains("x.tfrecord"),
            "{err}"
        );
        let mut r = TfRecordReader::open(&p, true, OnCorrupt::Skip).unwrap();
        let recs: Vec<_> = r.by_ref().collect::<Result<_>>().unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(r.corrupt_records().len(), 1);

        // A flipped length byte ends the shard.
        let mut bad = buf;
        bad[0] ^= 1;
        std::fs::write(&p, &bad).unwrap();
        assert!(index_shard(&p, OnCorrupt::Fail).is_err());
        assert!(index_shard(&p, OnCorrupt::Skip).unwrap().is_empty());
    }
}
