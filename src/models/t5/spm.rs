//! A minimal reader for SentencePiece `ModelProto` files (`spiece.model`).
//!
//! Only the fields the T5 tokenizer conversion needs are decoded (sentencepiece
//! `src/sentencepiece_model.proto`); everything else is skipped by wire type. Hand-written so that
//! the build needs neither protoc nor generated code.

use crate::{Error, Result};
use std::path::Path;

/// `SentencePiece.Type` (sentencepiece_model.proto).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PieceType {
    Normal,
    Unknown,
    Control,
    UserDefined,
    Unused,
    Byte,
}

impl PieceType {
    fn from_proto(v: u64) -> Option<Self> {
        Some(match v {
            1 => Self::Normal,
            2 => Self::Unknown,
            3 => Self::Control,
            4 => Self::UserDefined,
            5 => Self::Unused,
            6 => Self::Byte,
            _ => return None,
        })
    }
}

/// One vocabulary entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    pub piece: String,
    pub score: f32,
    pub kind: PieceType,
}

/// `TrainerSpec.ModelType::UNIGRAM`.
pub const MODEL_TYPE_UNIGRAM: i32 = 1;

/// The decoded parts of a `ModelProto`, with the proto's defaults for absent fields.
#[derive(Debug, Clone, PartialEq)]
pub struct SpmModel {
    pub pieces: Vec<Piece>,
    /// `TrainerSpec.model_type` (1 unigram, 2 bpe, 3 word, 4 char).
    pub model_type: i32,
    pub byte_fallback: bool,
    pub unk_id: i32,
    pub bos_id: i32,
    pub eos_id: i32,
    pub pad_id: i32,
    /// `NormalizerSpec.name` (e.g. `nmt_nfkc`).
    pub normalizer_name: String,
    /// `NormalizerSpec.precompiled_charsmap` (empty for `identity`).
    pub precompiled_charsmap: Vec<u8>,
    pub add_dummy_prefix: bool,
    pub remove_extra_whitespaces: bool,
}

const WIRE_VARINT: u64 = 0;
const WIRE_FIXED64: u64 = 1;
const WIRE_LEN: u64 = 2;
const WIRE_FIXED32: u64 = 5;

/// A cursor over one protobuf message.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8], what: &'static str) -> Self {
        Self { buf, pos: 0, what }
    }

    fn err(&self, why: impl std::fmt::Display) -> String {
        format!("corrupt {} at byte {}: {why}", self.what, self.pos)
    }

    fn done(&self) -> bool {
        self.pos >= self.buf.len()
    }

    fn varint(&mut self) -> std::result::Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self
                .buf
                .get(self.pos)
                .ok_or_else(|| self.err("truncated varint"))?;
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(self.err("varint longer than 10 bytes"))
    }

    fn bytes(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                self.err(format!(
                    "field of {n} bytes runs past the end ({} bytes)",
                    self.buf.len()
                ))
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn len_delimited(&mut self) -> std::result::Result<&'a [u8], String> {
        let n = self.varint()?;
        let n = usize::try_from(n).map_err(|_| self.err("length overflows usize"))?;
        self.bytes(n)
    }

    /// (field number, wire type) of the next field.
    fn tag(&mut self) -> std::result::Result<(u64, u64), String> {
        let t = self.varint()?;
        Ok((t >> 3, t & 7))
    }

    fn skip(&mut self, wire: u64) -> std::result::Result<(), String> {
        match wire {
            WIRE_VARINT => self.varint().map(|_| ()),
            WIRE_FIXED64 => self.bytes(8).map(|_| ()),
            WIRE_LEN => self.len_delimited().map(|_| ()),
            WIRE_FIXED32 => self.bytes(4).map(|_| ()),
            w => Err(self.err(format!("unsupported wire type {w}"))),
        }
    }

    fn expect(&self, wire: u64, want: u64, field: &str) -> std::result::Result<(), String> {
        if wire == want {
            Ok(())
        } else {
            Err(self.err(format!(
                "field `{field}` has wire type {wire}, expected {want}"
            )))
        }
    }
}

fn string(b: &[u8], field: &str) -> std::result::Result<String, String> {
    String::from_utf8(b.to_vec()).map_err(|e| format!("field `{field}` is not UTF-8: {e}"))
}

/// Protobuf int32 fields are sign-extended to 64 bits on the wire.
fn int32(v: u64) -> i32 {
    v as i64 as i32
}

fn parse_piece(buf: &[u8]) -> std::result::Result<Piece, String> {
    let mut r = Reader::new(buf, "SentencePiece");
    let mut piece = Piece {
        piece: String::new(),
        score: 0.0,
        kind: PieceType::Normal,
    };
    while !r.done() {
        let (field, wire) = r.tag()?;
        match field {
            1 => {
                r.expect(wire, WIRE_LEN, "piece")?;
                piece.piece = string(r.len_delimited()?, "piece")?;
            }
            2 => {
                r.expect(wire, WIRE_FIXED32, "score")?;
                let b = r.bytes(4)?;
                piece.score = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            3 => {
                r.expect(wire, WIRE_VARINT, "type")?;
                let v = r.varint()?;
                piece.kind =
                    PieceType::from_proto(v).ok_or_else(|| r.err(format!("unknown type {v}")))?;
            }
            _ => r.skip(wire)?,
        }
    }
    Ok(piece)
}

impl SpmModel {
    /// Reads and decodes a `.model` file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes).map_err(|e| match e {
            Error::Msg(m) => Error::checkpoint(path, format!("not a SentencePiece model: {m}")),
            e => e,
        })
    }

    /// Decodes a serialized `ModelProto`.
    pub fn from_bytes(buf: &[u8]) -> Result<Self> {
        Self::parse(buf).map_err(Error::msg)
    }

    fn parse(buf: &[u8]) -> std::result::Result<Self, String> {
        // Defaults of sentencepiece_model.proto for fields that may be absent.
        let mut m = SpmModel {
            pieces: Vec::new(),
            model_type: MODEL_TYPE_UNIGRAM,
            byte_fallback: false,
            unk_id: 0,
            bos_id: 1,
            eos_id: 2,
            pad_id: -1,
            normalizer_name: String::new(),
            precompiled_charsmap: Vec::new(),
            add_dummy_prefix: true,
            remove_extra_whitespaces: true,
        };
        let mut r = Reader::new(buf, "ModelProto");
        let mut seen_trainer = false;
        while !r.done() {
            let (field, wire) = r.tag()?;
            match field {
                1 => {
                    r.expect(wire, WIRE_LEN, "pieces")?;
                    m.pieces.push(parse_piece(r.len_delimited()?)?);
                }
                2 => {
                    r.expect(wire, WIRE_LEN, "trainer_spec")?;
                    seen_trainer = true;
                    let mut t = Reader::new(r.len_delimited()?, "TrainerSpec");
                    while !t.done() {
                        let (f, w) = t.tag()?;
                        match (f, w) {
                            (3, WIRE_VARINT) => m.model_type = int32(t.varint()?),
                            (35, WIRE_VARINT) => m.byte_fallback = t.varint()? != 0,
                            (40, WIRE_VARINT) => m.unk_id = int32(t.varint()?),
                            (41, WIRE_VARINT) => m.bos_id = int32(t.varint()?),
                            (42, WIRE_VARINT) => m.eos_id = int32(t.varint()?),
                            (43, WIRE_VARINT) => m.pad_id = int32(t.varint()?),
                            _ => t.skip(w)?,
                        }
                    }
                }
                3 => {
                    r.expect(wire, WIRE_LEN, "normalizer_spec")?;
                    let mut n = Reader::new(r.len_delimited()?, "NormalizerSpec");
                    while !n.done() {
                        let (f, w) = n.tag()?;
                        match (f, w) {
                            (1, WIRE_LEN) => {
                                m.normalizer_name = string(n.len_delimited()?, "name")?
                            }
                            (2, WIRE_LEN) => m.precompiled_charsmap = n.len_delimited()?.to_vec(),
                            (3, WIRE_VARINT) => m.add_dummy_prefix = n.varint()? != 0,
                            (4, WIRE_VARINT) => m.remove_extra_whitespaces = n.varint()? != 0,
                            _ => n.skip(w)?,
                        }
                    }
                }
                _ => r.skip(wire)?,
            }
        }
        if m.pieces.is_empty() {
            return Err("no vocabulary pieces (field 1) found".into());
        }
        if !seen_trainer {
            return Err("no trainer_spec (field 2) found".into());
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn varint(mut v: u64, out: &mut Vec<u8>) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return;
            }
            out.push(b | 0x80);
        }
    }

    fn field_len(field: u64, data: &[u8], out: &mut Vec<u8>) {
        varint(field << 3 | WIRE_LEN, out);
        varint(data.len() as u64, out);
        out.extend_from_slice(data);
    }

    fn piece(s: &str, score: f32, kind: u64) -> Vec<u8> {
        let mut p = Vec::new();
        field_len(1, s.as_bytes(), &mut p);
        varint(2 << 3 | WIRE_FIXED32, &mut p);
        p.extend_from_slice(&score.to_le_bytes());
        varint(3 << 3 | WIRE_VARINT, &mut p);
        varint(kind, &mut p);
        p
    }

    fn model() -> Vec<u8> {
        let mut m = Vec::new();
        field_len(1, &piece("<pad>", 0.0, 3), &mut m);
        field_len(1, &piece("▁a", -1.5, 1), &mut m);
        let mut t = Vec::new();
        varint(3 << 3, &mut t);
        varint(1, &mut t);
        varint(41 << 3, &mut t);
        varint(-1i64 as u64, &mut t); // bos_id = -1, a 10-byte varint
        varint(99 << 3 | WIRE_FIXED64, &mut t); // an unknown field to skip
        t.extend_from_slice(&[0; 8]);
        field_len(2, &t, &mut m);
        let mut n = Vec::new();
        field_len(1, b"nmt_nfkc", &mut n);
        field_len(2, &[1, 2, 3], &mut n);
        varint(3 << 3, &mut n);
        varint(0, &mut n);
        field_len(3, &n, &mut m);
        m
    }

    #[test]
    fn decodes_fields_and_defaults() {
        let m = SpmModel::from_bytes(&model()).unwrap();
        assert_eq!(m.pieces.len(), 2);
        assert_eq!(m.pieces[1].piece, "▁a");
        assert_eq!(m.pieces[1].score, -1.5);
        assert_eq!(m.pieces[0].kind, PieceType::Control);
        assert_eq!(m.bos_id, -1);
        assert_eq!(m.eos_id, 2); // proto default
        assert_eq!(m.normalizer_name, "nmt_nfkc");
        assert_eq!(m.precompiled_charsmap, vec![1, 2, 3]);
        assert!(!m.add_dummy_prefix);
        assert!(m.remove_extra_whitespaces);
    }

    #[test]
    fn truncated_input_is_an_error() {
        let b = model();
        for cut in [1, 5, b.len() / 2, b.len() - 1] {
            let e = SpmModel::from_bytes(&b[..cut]);
            assert!(e.is_err(), "cut at {cut} parsed");
        }
        assert!(SpmModel::from_bytes(b"{\"not\": \"proto\"}").is_err());
    }
}
