//! openpi-client's `msgpack_numpy` in Rust: ndarrays travel as msgpack maps whose keys are msgpack
//! *bin* (`b"__ndarray__": true, b"data": raw C-order bytes, b"dtype": numpy dtype.str, b"shape":
//! [..]`), numpy scalars as `{b"__npgeneric__": true, b"data": item, b"dtype": str}`. We write bin
//! keys (what `unpack_array` tests for) and read bin or str keys (the vla-eval harness uses str).

use crate::{Error, Result};
use rmpv::Value;

/// Deepest nesting accepted when decoding (openpi observations are two or three levels deep).
pub const MAX_DEPTH: usize = 32;

/// A decoded numpy array: dtype string as numpy writes it (`|u1`, `<f4`), shape, raw bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// Whether a map key is `name`, as bin (openpi) or str (vla-eval harness).
pub fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b.as_slice() == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// The value under `name` in a msgpack map (bin or str key).
pub fn map_get<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

/// Short type name for error messages.
pub fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "int",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "str",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "array",
        Value::Map(m) if map_get(m, "__ndarray__").is_some() => "ndarray",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

/// Bytes per element of a numpy dtype string (`<f4` -> 4), or None for kinds we never accept
/// (object, void, complex, strings), as openpi's `pack_array` rejects them.
pub fn item_size(dtype: &str) -> Option<usize> {
    let body = dtype.trim_start_matches(['<', '>', '|', '=']);
    let (kind, size) = body.split_at(body.len().min(1));
    let size: usize = size.parse().ok()?;
    matches!(kind, "b" | "i" | "u" | "f").then_some(size)
}

/// Decodes one complete msgpack document (trailing bytes are an error).
pub fn decode(bytes: &[u8]) -> Result<Value> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| Error::msg(format!("not valid msgpack ({} bytes): {e}", bytes.len())))?;
    if !rd.is_empty() {
        return Err(Error::msg(format!(
            "msgpack frame has {} trailing bytes after the first value",
            rd.len()
        )));
    }
    Ok(v)
}

/// Encodes a value to msgpack bytes.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    rmpv::encode::write_value(&mut out, v).expect("msgpack into a Vec");
    out
}

/// `Some(array)` when `v` is an encoded ndarray, `None` when it is something else.
pub fn as_ndarray(v: &Value) -> Option<Result<NdArray>> {
    let m = v.as_map()?;
    map_get(m, "__ndarray__")?;
    Some(parse_ndarray(m))
}

fn parse_ndarray(m: &[(Value, Value)]) -> Result<NdArray> {
    let dtype = match map_get(m, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
        Some(Value::Binary(b)) => String::from_utf8_lossy(b).into_owned(),
        other => {
            return Err(Error::msg(format!(
                "ndarray `dtype` must be a str, found {}",
                other.map_or("nothing", type_name)
            )))
        }
    };
    let shape = match map_get(m, "shape") {
        Some(Value::Array(a)) => a
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| {
                Error::msg(format!(
                    "ndarray `shape` must be non-negative ints, found {a:?}"
                ))
            })?,
        other => {
            return Err(Error::msg(format!(
                "ndarray `shape` must be an array of ints, found {}",
                other.map_or("nothing", type_name)
            )))
        }
    };
    let data = match map_get(m, "data") {
        Some(Value::Binary(b)) => b.clone(),
        other => {
            return Err(Error::msg(format!(
                "ndarray `data` must be bytes, found {}",
                other.map_or("nothing", type_name)
            )))
        }
    };
    let size = item_size(&dtype).ok_or_else(|| {
        Error::msg(format!("unsupported ndarray dtype `{dtype}` (expected a bool, int, uint or float dtype such as |u1 or <f4)"))
    })?;
    let want = shape
        .iter()
        .try_fold(size, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| Error::msg(format!("ndarray shape {shape:?} overflows")))?;
    if want != data.len() {
        return Err(Error::msg(format!(
            "ndarray of dtype {dtype} and shape {shape:?} needs {want} bytes of data, found {}",
            data.len()
        )));
    }
    Ok(NdArray { dtype, shape, data })
}

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// An ndarray map with bin keys, as openpi's `pack_array` writes it.
pub fn ndarray_value(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from(dtype)),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A `<f4` ndarray `[rows, cols]` from equal-length rows.
pub fn f32_matrix(rows: &[Vec<f32>]) -> Value {
    let cols = rows.first().map_or(0, Vec::len);
    let data = rows
        .iter()
        .flatten()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    ndarray_value("<f4", &[rows.len(), cols], data)
}

/// The integer in `v`: a msgpack int, or a numpy integer scalar (`__npgeneric__`).
pub fn as_i128(v: &Value) -> Option<i128> {
    match v {
        Value::Integer(i) => i.as_i64().map(i128::from).or(i.as_u64().map(i128::from)),
        Value::Map(m) if map_get(m, "__npgeneric__").is_some() => {
            map_get(m, "data").and_then(as_i128)
        }
        _ => None,
    }
}

/// The text in `v`: a msgpack str, UTF-8 bytes, or a numpy str scalar.
pub fn as_text(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => s.as_str().map(str::to_string),
        Value::Binary(b) => String::from_utf8(b.clone()).ok(),
        Value::Map(m) if map_get(m, "__npgeneric__").is_some() => {
            map_get(m, "data").and_then(as_text)
        }
        _ => None,
    }
}

/// JSON -> msgpack with str keys (for metadata and timing maps).
pub fn from_json(v: &serde_json::Value) -> Value {
    use serde_json::Value as J;
    match v {
        J::Null => Value::Nil,
        J::Bool(b) => Value::Boolean(*b),
        J::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => Value::from(u),
            (_, Some(i)) => Value::from(i),
            _ => Value::F64(n.as_f64().unwrap_or(f64::NAN)),
        },
        J::String(s) => Value::from(s.as_str()),
        J::Array(a) => Value::Array(a.iter().map(from_json).collect()),
        J::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), from_json(v)))
                .collect(),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_openpi_bytes() {
        // eval.md §2.1: msgpack_numpy.packb({"actions": np.arange(6, dtype=float32).reshape(2, 3)}).
        let rows = vec![vec![0.0f32, 1.0, 2.0], vec![3.0, 4.0, 5.0]];
        let v = Value::Map(vec![(Value::from("actions"), f32_matrix(&rows))]);
        let b = encode(&v);
        let mut want = vec![0x81, 0xa7];
        want.extend_from_slice(b"actions");
        want.extend_from_slice(&[0x84, 0xc4, 0x0b]);
        want.extend_from_slice(b"__ndarray__");
        want.extend_from_slice(&[0xc3, 0xc4, 0x04]);
        want.extend_from_slice(b"data");
        want.extend_from_slice(&[0xc4, 0x18]);
        want.extend((0..6).flat_map(|i| (i as f32).to_le_bytes()));
        want.extend_from_slice(&[0xc4, 0x05]);
        want.extend_from_slice(b"dtype");
        want.extend_from_slice(&[0xa3]);
        want.extend_from_slice(b"<f4");
        want.extend_from_slice(&[0xc4, 0x05]);
        want.extend_from_slice(b"shape");
        want.extend_from_slice(&[0x92, 0x02, 0x03]);
        assert_eq!(b, want);
        let back = decode(&b).unwrap();
        let a = as_ndarray(map_get(back.as_map().unwrap(), "actions").unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(
            (a.dtype.as_str(), a.shape.as_slice()),
            ("<f4", &[2usize, 3][..])
        );
    }

    #[test]
    fn bad_arrays_are_errors() {
        let short = ndarray_value("|u1", &[2, 2, 3], vec![0; 11]);
        let e = as_ndarray(&short).unwrap().unwrap_err().to_string();
        assert!(e.contains("12 bytes") && e.contains("found 11"), "{e}");
        let obj = ndarray_value("|O", &[1], vec![0; 8]);
        assert!(as_ndarray(&obj)
            .unwrap()
            .unwrap_err()
            .to_string()
            .contains("|O"));
        assert!(as_ndarray(&Value::from(3)).is_none());
        assert!(decode(&[0x92, 0x01])
            .unwrap_err()
            .to_string()
            .contains("not valid msgpack"));
        assert!(decode(&[0x01, 0x02])
            .unwrap_err()
            .to_string()
            .contains("trailing"));
        assert_eq!(item_size("<f8"), Some(8));
        assert_eq!(item_size("<c8"), None);
    }
}
