//! `tf.train.Example` decoding (and encoding, for the tests), hand-written.
//!
//! The messages are tiny (`tensorflow/core/example/{example,feature}.proto`):
//! `Example{features=1}`, `Features{map<string,Feature> feature=1}`,
//! `Feature{oneof bytes_list=1 | float_list=2 | int64_list=3}`, each list `repeated value=1`
//! (floats/ints packed or not). A ~100-line wire-format parser avoids protoc and codegen.

use crate::{Error, Result};
use std::collections::HashMap;

/// One feature's value list.
#[derive(Debug, Clone, PartialEq)]
pub enum Feature {
    Bytes(Vec<Vec<u8>>),
    Float(Vec<f32>),
    Int64(Vec<i64>),
}

impl Feature {
    pub fn len(&self) -> usize {
        match self {
            Feature::Bytes(v) => v.len(),
            Feature::Float(v) => v.len(),
            Feature::Int64(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn kind(&self) -> &'static str {
        match self {
            Feature::Bytes(_) => "bytes_list",
            Feature::Float(_) => "float_list",
            Feature::Int64(_) => "int64_list",
        }
    }
}

/// A decoded `tf.train.Example`: feature name → values.
pub type Example = HashMap<String, Feature>;

const WIRE_VARINT: u64 = 0;
const WIRE_I64: u64 = 1;
const WIRE_LEN: u64 = 2;
const WIRE_I32: u64 = 5;

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
}

fn bad(what: &str, pos: usize) -> Error {
    Error::msg(format!("malformed tf.train.Example: {what} at byte {pos}"))
}

impl<'a> Cursor<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }
    fn done(&self) -> bool {
        self.pos >= self.buf.len()
    }
    fn varint(&mut self) -> Result<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self
                .buf
                .get(self.pos)
                .ok_or_else(|| bad("truncated varint", self.pos))?;
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(bad("varint longer than 10 bytes", self.pos))
    }
    fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.varint()? as usize;
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| bad("length-delimited field past the end", self.pos))?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn fixed32(&mut self) -> Result<u32> {
        let s = self
            .buf
            .get(self.pos..self.pos + 4)
            .ok_or_else(|| bad("truncated fixed32", self.pos))?;
        self.pos += 4;
        Ok(u32::from_le_bytes(s.try_into().expect("4 bytes")))
    }
    fn skip(&mut self, wire: u64) -> Result<()> {
        match wire {
            WIRE_VARINT => {
                self.varint()?;
            }
            WIRE_I64 => self.pos += 8,
            WIRE_LEN => {
                self.bytes()?;
            }
            WIRE_I32 => self.pos += 4,
            w => return Err(bad(&format!("unsupported wire type {w}"), self.pos)),
        }
        if self.pos > self.buf.len() {
            return Err(bad("field past the end", self.pos));
        }
        Ok(())
    }
    fn tag(&mut self) -> Result<(u64, u64)> {
        let t = self.varint()?;
        Ok((t >> 3, t & 7))
    }
}

fn parse_feature(buf: &[u8]) -> Result<Feature> {
    let mut c = Cursor::new(buf);
    // An empty Feature (no oneof set) reads as an empty bytes list, like TF's parser.
    let mut out = Feature::Bytes(Vec::new());
    while !c.done() {
        let (field, wire) = c.tag()?;
        match (field, wire) {
            (1, WIRE_LEN) => {
                let mut l = Cursor::new(c.bytes()?);
                let mut v = Vec::new();
                while !l.done() {
                    match l.tag()? {
                        (1, WIRE_LEN) => v.push(l.bytes()?.to_vec()),
                        (_, w) => l.skip(w)?,
                    }
                }
                out = Feature::Bytes(v);
            }
            (2, WIRE_LEN) => {
                let mut l = Cursor::new(c.bytes()?);
                let mut v = Vec::new();
                while !l.done() {
                    match l.tag()? {
                        (1, WIRE_LEN) => {
                            let packed = l.bytes()?;
                            if packed.len() % 4 != 0 {
                                return Err(bad("packed float list not a multiple of 4", l.pos));
                            }
                            v.reserve(packed.len() / 4);
                            v.extend(
                                packed
                                    .chunks_exact(4)
                                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))),
                            );
                        }
                        (1, WIRE_I32) => v.push(f32::from_bits(l.fixed32()?)),
                        (_, w) => l.skip(w)?,
                    }
                }
                out = Feature::Float(v);
            }
            (3, WIRE_LEN) => {
                let mut l = Cursor::new(c.bytes()?);
                let mut v = Vec::new();
                while !l.done() {
                    match l.tag()? {
                        (1, WIRE_LEN) => {
                            let mut p = Cursor::new(l.bytes()?);
                            while !p.done() {
                                v.push(p.varint()? as i64);
                            }
                        }
                        (1, WIRE_VARINT) => v.push(l.varint()? as i64),
                        (_, w) => l.skip(w)?,
                    }
                }
                out = Feature::Int64(v);
            }
            (_, w) => c.skip(w)?,
        }
    }
    Ok(out)
}

/// Parses a serialized `tf.train.Example`.
pub fn parse_example(buf: &[u8]) -> Result<Example> {
    let mut out = Example::new();
    let mut c = Cursor::new(buf);
    while !c.done() {
        match c.tag()? {
            (1, WIRE_LEN) => {
                let mut f = Cursor::new(c.bytes()?);
                while !f.done() {
                    match f.tag()? {
                        (1, WIRE_LEN) => {
                            let mut e = Cursor::new(f.bytes()?);
                            let (mut key, mut val) = (String::new(), None);
                            while !e.done() {
                                match e.tag()? {
                                    (1, WIRE_LEN) => {
                                        key = String::from_utf8(e.bytes()?.to_vec())
                                            .map_err(|_| bad("feature name not UTF-8", e.pos))?
                                    }
                                    (2, WIRE_LEN) => val = Some(parse_feature(e.bytes()?)?),
                                    (_, w) => e.skip(w)?,
                                }
                            }
                            out.insert(key, val.unwrap_or(Feature::Bytes(Vec::new())));
                        }
                        (_, w) => f.skip(w)?,
                    }
                }
            }
            (_, w) => c.skip(w)?,
        }
    }
    Ok(out)
}

#[cfg(test)]
fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

#[cfg(test)]
fn put_len(out: &mut Vec<u8>, field: u64, data: &[u8]) {
    put_varint(out, (field << 3) | WIRE_LEN);
    put_varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

/// Serializes an Example (keys sorted, lists packed, as TF's own serializer writes them);
/// the decoder's tests round-trip through it.
#[cfg(test)]
pub fn encode_example(ex: &Example) -> Vec<u8> {
    let mut keys: Vec<&String> = ex.keys().collect();
    keys.sort();
    let mut features = Vec::new();
    for k in keys {
        let mut list = Vec::new();
        let field = match &ex[k] {
            Feature::Bytes(v) => {
                for b in v {
                    put_len(&mut list, 1, b);
                }
                1
            }
            Feature::Float(v) => {
                let packed: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
                if !v.is_empty() {
                    put_len(&mut list, 1, &packed);
                }
                2
            }
            Feature::Int64(v) => {
                let mut packed = Vec::new();
                for &x in v {
                    put_varint(&mut packed, x as u64);
                }
                if !v.is_empty() {
                    put_len(&mut list, 1, &packed);
                }
                3
            }
        };
        let mut feat = Vec::new();
        put_len(&mut feat, field, &list);
        let mut entry = Vec::new();
        put_len(&mut entry, 1, k.as_bytes());
        put_len(&mut entry, 2, &feat);
        put_len(&mut features, 1, &entry);
    }
    let mut out = Vec::new();
    put_len(&mut out, 1, &features);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip() {
        let mut ex = Example::new();
        ex.insert("a/b".into(), Feature::Float(vec![1.5, -2.0, 3.25]));
        ex.insert("n".into(), Feature::Int64(vec![0, -1, 1 << 40]));
        ex.insert("s".into(), Feature::Bytes(vec![b"xy".to_vec(), vec![]]));
        ex.insert("e".into(), Feature::Float(vec![]));
        let buf = encode_example(&ex);
        assert_eq!(parse_example(&buf).unwrap(), ex);
        assert!(parse_example(&buf[..buf.len() - 3]).is_err());
    }

    #[test]
    fn unpacked_lists() {
        // float_list with two unpacked fixed32 entries; int64_list with unpacked varints.
        let mut fl = Vec::new();
        for x in [1.0f32, 2.0] {
            put_varint(&mut fl, (1 << 3) | WIRE_I32);
            fl.extend_from_slice(&x.to_le_bytes());
        }
        let mut feat = Vec::new();
        put_len(&mut feat, 2, &fl);
        assert_eq!(
            parse_feature(&feat).unwrap(),
            Feature::Float(vec![1.0, 2.0])
        );
        let mut il = Vec::new();
        put_varint(&mut il, 1 << 3);
        put_varint(&mut il, 7);
        let mut feat = Vec::new();
        put_len(&mut feat, 3, &il);
        assert_eq!(parse_feature(&feat).unwrap(), Feature::Int64(vec![7]));
    }
}
