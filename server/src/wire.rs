//! openpi's wire format (`openpi_client/msgpack_numpy.py`): msgpack with numpy arrays as
//! maps whose keys are msgpack **bin** strings,
//!
//! ```text
//! {b"__ndarray__": true, b"data": bin (C order), b"dtype": "<f4" (numpy dtype.str), b"shape": [..]}
//! {b"__npgeneric__": true, b"data": <python item>, b"dtype": "<f4"}      (numpy scalars)
//! ```
//!
//! and everything else plain msgpack (str-keyed maps, str, float64, int, arrays). Decoding
//! also accepts str marker keys; encoding writes bin keys, as the Python client requires
//! (it returns a str-keyed array map as a plain dict).

use rmpv::Value;

/// Nesting allowed in a request (openpi's requests are two maps deep).
const MAX_DEPTH: usize = 32;

/// A request the server cannot take; the text goes to the client.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("not a msgpack message: {0}")]
    Msgpack(String),
    #[error("{0}")]
    Value(String),
}

/// Element types of the arrays a request may carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
}

impl DType {
    /// numpy's `dtype.str` (`<f4`, `|u1`, …); big-endian (`>`) is accepted with a flag.
    fn parse(s: &str) -> Result<(DType, bool), WireError> {
        let bad = || {
            WireError::Value(format!(
                "unsupported array dtype {s:?} (numeric and bool only)"
            ))
        };
        let (order, code) = s.split_at_checked(1).ok_or_else(bad)?;
        let big = match order {
            "<" | "|" | "=" => false,
            ">" => true,
            _ => return Err(bad()),
        };
        let t = match code {
            "b1" => DType::Bool,
            "u1" => DType::U8,
            "i1" => DType::I8,
            "u2" => DType::U16,
            "i2" => DType::I16,
            "u4" => DType::U32,
            "i4" => DType::I32,
            "u8" => DType::U64,
            "i8" => DType::I64,
            "f2" => DType::F16,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => return Err(bad()),
        };
        Ok((t, big))
    }

    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }
}

/// A decoded numpy array: little-endian element bytes in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Every element as f64, in C order.
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                DType::Bool => f64::from(u8::from(b[0] != 0)),
                DType::U8 => b[0] as f64,
                DType::I8 => b[0] as i8 as f64,
                DType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                DType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                DType::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f64(),
                DType::U32 => u32::from_le_bytes(b.try_into().expect("4 bytes")) as f64,
                DType::I32 => i32::from_le_bytes(b.try_into().expect("4 bytes")) as f64,
                DType::F32 => f32::from_le_bytes(b.try_into().expect("4 bytes")) as f64,
                DType::U64 => u64::from_le_bytes(b.try_into().expect("8 bytes")) as f64,
                DType::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f64,
                DType::F64 => f64::from_le_bytes(b.try_into().expect("8 bytes")),
            })
            .collect()
    }

    /// An f32 array `[rows, cols]` in openpi's encoding.
    pub fn encode_f32(values: &[f32], shape: &[usize]) -> Value {
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }
}

/// The entry `name` of a map whose keys are bin or str.
fn entry<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| match k {
            Value::Binary(b) => b.as_slice() == name.as_bytes(),
            Value::String(s) => s.as_str() == Some(name),
            _ => false,
        })
        .map(|(_, v)| v)
}

/// Decodes one frame; an error for anything that is not one complete msgpack value.
pub fn decode(frame: &[u8]) -> Result<Value, WireError> {
    let mut rest = frame;
    let value = rmpv::decode::read_value_with_max_depth(&mut rest, MAX_DEPTH)
        .map_err(|e| WireError::Msgpack(e.to_string()))?;
    if !rest.is_empty() {
        return Err(WireError::Msgpack(format!(
            "{} bytes after the message",
            rest.len()
        )));
    }
    Ok(value)
}

pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

/// `value` as an array: an openpi ndarray map, a numpy scalar (`__npgeneric__`, a 0-d
/// array), a plain number, or a list of numbers. `what` names it in errors.
pub fn as_array(value: &Value, what: &str) -> Result<NdArray, WireError> {
    let bad = |detail: String| WireError::Value(format!("`{what}`: {detail}"));
    match value {
        Value::Map(m) if entry(m, "__ndarray__").is_some() => {
            let dtype_v = entry(m, "dtype").ok_or_else(|| bad("ndarray without dtype".into()))?;
            let dtype_s = match dtype_v {
                Value::String(s) => s.as_str().unwrap_or("").to_string(),
                Value::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                other => return Err(bad(format!("dtype {other} is not a string"))),
            };
            let (dtype, big) = DType::parse(&dtype_s).map_err(|e| bad(e.to_string()))?;
            let shape = match entry(m, "shape") {
                Some(Value::Array(a)) => a
                    .iter()
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| bad("shape holds a non-integer".into()))?,
                _ => return Err(bad("ndarray without an integer-array shape".into())),
            };
            let mut data = match entry(m, "data") {
                Some(Value::Binary(b)) => b.clone(),
                _ => return Err(bad("ndarray without bin data".into())),
            };
            let numel = shape
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
            if numel.checked_mul(dtype.size()) != Some(data.len()) {
                return Err(bad(format!(
                    "shape {shape:?} of {dtype_s} needs {} bytes, the data has {}",
                    numel.saturating_mul(dtype.size()),
                    data.len()
                )));
            }
            if big {
                data.chunks_exact_mut(dtype.size())
                    .for_each(<[u8]>::reverse);
            }
            Ok(NdArray { dtype, shape, data })
        }
        Value::Map(m) if entry(m, "__npgeneric__").is_some() => {
            let item = entry(m, "data").ok_or_else(|| bad("numpy scalar without data".into()))?;
            let v = item
                .as_f64()
                .or_else(|| item.as_i64().map(|i| i as f64))
                .or_else(|| item.as_u64().map(|i| i as f64))
                .or_else(|| item.as_bool().map(|b| f64::from(u8::from(b))))
                .ok_or_else(|| bad(format!("numpy scalar {item} is not a number")))?;
            Ok(NdArray {
                dtype: DType::F64,
                shape: Vec::new(),
                data: v.to_le_bytes().to_vec(),
            })
        }
        Value::Array(items) => {
            let vals = items
                .iter()
                .map(|x| x.as_f64().or_else(|| x.as_i64().map(|i| i as f64)))
                .collect::<Option<Vec<f64>>>()
                .ok_or_else(|| bad("a list that is not all numbers".into()))?;
            Ok(NdArray {
                dtype: DType::F64,
                shape: vec![vals.len()],
                data: vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
            })
        }
        other => {
            let v = other
                .as_f64()
                .or_else(|| other.as_i64().map(|i| i as f64))
                .ok_or_else(|| bad(format!("expected an array, found {}", kind(other))))?;
            Ok(NdArray {
                dtype: DType::F64,
                shape: Vec::new(),
                data: v.to_le_bytes().to_vec(),
            })
        }
    }
}

/// A short name of a msgpack value's kind, for errors.
pub fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a bool",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "a list",
        Value::Map(_) => "a map",
        Value::Ext(..) => "a msgpack ext value",
    }
}

/// The value at `path` in a str-keyed request map: the key itself, else (for `a.b`) key `b`
/// of the map under `a`.
pub fn lookup<'a>(root: &'a Value, path: &str) -> Option<&'a Value> {
    let Value::Map(m) = root else { return None };
    if let Some(v) = entry(m, path) {
        return Some(v);
    }
    let (head, tail) = path.split_once('.')?;
    lookup(entry(m, head)?, tail)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `msgpack_numpy.packb(np.array([1.0, 2.0], dtype=np.float32))`.
    const PYTHON_F32: &[u8] = &[
        0x84, 0xc4, 0x0b, b'_', b'_', b'n', b'd', b'a', b'r', b'r', b'a', b'y', b'_', b'_', 0xc3,
        0xc4, 0x04, b'd', b'a', b't', b'a', 0xc4, 0x08, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00,
        0x40, 0xc4, 0x05, b'd', b't', b'y', b'p', b'e', 0xa3, b'<', b'f', b'4', 0xc4, 0x05, b's',
        b'h', b'a', b'p', b'e', 0x91, 0x02,
    ];

    #[test]
    fn encodes_f32_arrays_byte_for_byte_as_python() {
        assert_eq!(encode(&NdArray::encode_f32(&[1.0, 2.0], &[2])), PYTHON_F32);
        let a = as_array(&decode(PYTHON_F32).unwrap(), "x").unwrap();
        assert_eq!((a.dtype, a.shape.clone()), (DType::F32, vec![2]));
        assert_eq!(a.to_f64(), [1.0, 2.0]);
    }

    #[test]
    fn big_endian_half_and_lists_decode() {
        let v = Value::Map(vec![
            (Value::from("__ndarray__"), Value::Boolean(true)),
            (
                Value::from("data"),
                Value::Binary(vec![0x3c, 0x00, 0xc0, 0x00]),
            ),
            (Value::from("dtype"), Value::from(">f2")),
            (Value::from("shape"), Value::Array(vec![Value::from(2)])),
        ]);
        assert_eq!(as_array(&v, "x").unwrap().to_f64(), [1.0, -2.0]);
        let l = Value::Array(vec![Value::from(1), Value::from(2.5)]);
        assert_eq!(as_array(&l, "x").unwrap().to_f64(), [1.0, 2.5]);
    }

    #[test]
    fn malformed_arrays_are_named() {
        let arr = |dtype: &str, shape: Vec<Value>, data: Vec<u8>| {
            Value::Map(vec![
                (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                (Value::Binary(b"data".to_vec()), Value::Binary(data)),
                (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
                (Value::Binary(b"shape".to_vec()), Value::Array(shape)),
            ])
        };
        let e = as_array(&arr("<f4", vec![Value::from(3)], vec![0; 8]), "state").unwrap_err();
        assert!(
            e.to_string().contains("`state`") && e.to_string().contains("12 bytes"),
            "{e}"
        );
        let e = as_array(&arr("<V2", vec![Value::from(1)], vec![0; 2]), "img").unwrap_err();
        assert!(e.to_string().contains("<V2"), "{e}");
        let huge = vec![Value::from(u64::MAX), Value::from(u64::MAX)];
        assert!(as_array(&arr("|u1", huge, vec![]), "img").is_err());
        assert!(decode(&[0x92, 0x01]).is_err(), "truncated");
        assert!(decode(&[0x90, 0x90])
            .unwrap_err()
            .to_string()
            .contains("after"));
        let deep: Vec<u8> = std::iter::repeat_n(0x91u8, 100).chain([0x90]).collect();
        assert!(decode(&deep).is_err());
    }

    #[test]
    fn lookup_reads_flat_and_nested_keys() {
        let inner = Value::Map(vec![(Value::from("cam_high"), Value::from(1))]);
        let root = Value::Map(vec![
            (Value::from("observation/image"), Value::from(2)),
            (Value::from("images"), inner),
        ]);
        assert_eq!(lookup(&root, "observation/image"), Some(&Value::from(2)));
        assert_eq!(lookup(&root, "images.cam_high"), Some(&Value::from(1)));
        assert_eq!(lookup(&root, "images.cam_low"), None);
    }
}
