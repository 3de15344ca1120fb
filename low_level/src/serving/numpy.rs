//! openpi's msgpack-numpy wire format (`openpi_client/msgpack_numpy.py`), on rmp's dynamic
//! msgpack values. Arrays travel as maps with **bin** keys `{b"__ndarray__": True, b"data":
//! C-order bytes, b"dtype": "<f4", b"shape": [..]}`, numpy scalars as `{b"__npgeneric__": True,
//! b"data": value, b"dtype": ..}`; everything else is plain msgpack. Decoding never trusts a
//! length: shapes are multiplied with overflow checks and must match the bytes present, and
//! object, void and complex dtypes are refused, as openpi does.

use std::collections::BTreeMap;

use rmpv::Value;

/// Frames larger than this are refused before decoding.
pub const MAX_FRAME_BYTES: usize = 64 << 20;
const MAX_NDIM: usize = 16;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct WireError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, WireError> {
    Err(WireError(msg.into()))
}

/// The numpy dtypes the protocol carries (little-endian, as numpy writes them on x86 and ARM).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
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

impl Dtype {
    pub fn parse(s: &str) -> Result<Dtype, WireError> {
        Ok(match s {
            "|b1" => Dtype::Bool,
            "|u1" => Dtype::U8,
            "|i1" => Dtype::I8,
            "<u2" => Dtype::U16,
            "<i2" => Dtype::I16,
            "<u4" => Dtype::U32,
            "<i4" => Dtype::I32,
            "<u8" => Dtype::U64,
            "<i8" => Dtype::I64,
            "<f2" => Dtype::F16,
            "<f4" => Dtype::F32,
            "<f8" => Dtype::F64,
            s if s.contains('O') => {
                return err(format!("dtype {s:?} (object arrays) is not supported"))
            }
            s if s.contains('V') => {
                return err(format!(
                    "dtype {s:?} (void/structured arrays) is not supported"
                ))
            }
            s if s.contains('c') => {
                return err(format!("dtype {s:?} (complex arrays) is not supported"))
            }
            s if s.starts_with('>') => {
                return err(format!(
                    "dtype {s:?} is big-endian; send little-endian arrays"
                ))
            }
            s => return err(format!("unknown dtype {s:?}")),
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Bool => "|b1",
            Dtype::U8 => "|u1",
            Dtype::I8 => "|i1",
            Dtype::U16 => "<u2",
            Dtype::I16 => "<i2",
            Dtype::U32 => "<u4",
            Dtype::I32 => "<i4",
            Dtype::U64 => "<u8",
            Dtype::I64 => "<i8",
            Dtype::F16 => "<f2",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

/// A numpy array: dtype, shape, C-order little-endian bytes (whose length matches the shape).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn new(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> Result<NdArray, WireError> {
        if shape.len() > MAX_NDIM {
            return err(format!("{} dimensions; at most {MAX_NDIM}", shape.len()));
        }
        let n = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.size()));
        match n {
            Some(n) if n == data.len() => Ok(NdArray { dtype, shape, data }),
            Some(n) => err(format!(
                "shape {shape:?} of {} needs {n} bytes, the data has {}",
                dtype.as_str(),
                data.len()
            )),
            None => err(format!("shape {shape:?} overflows")),
        }
    }

    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<NdArray, WireError> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        NdArray::new(Dtype::F32, shape, data)
    }

    pub fn from_u8(shape: Vec<usize>, values: Vec<u8>) -> Result<NdArray, WireError> {
        NdArray::new(Dtype::U8, shape, values)
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The values as f32, whatever the numeric dtype.
    pub fn to_f32(&self) -> Vec<f32> {
        let d = &self.data;
        let sz = self.dtype.size();
        (0..self.len())
            .map(|i| {
                let b = &d[i * sz..(i + 1) * sz];
                match self.dtype {
                    Dtype::Bool | Dtype::U8 => b[0] as f32,
                    Dtype::I8 => b[0] as i8 as f32,
                    Dtype::U16 => u16::from_le_bytes([b[0], b[1]]) as f32,
                    Dtype::I16 => i16::from_le_bytes([b[0], b[1]]) as f32,
                    Dtype::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
                    Dtype::U32 => u32::from_le_bytes(b.try_into().expect("4 bytes")) as f32,
                    Dtype::I32 => i32::from_le_bytes(b.try_into().expect("4 bytes")) as f32,
                    Dtype::F32 => f32::from_le_bytes(b.try_into().expect("4 bytes")),
                    Dtype::U64 => u64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
                    Dtype::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
                    Dtype::F64 => f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
                }
            })
            .collect()
    }
}

/// A decoded message: msgpack values with arrays and numpy scalars recognised.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    Nil,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Item>),
    Map(BTreeMap<String, Item>),
    Array(NdArray),
}

impl Item {
    pub fn map(entries: impl IntoIterator<Item = (&'static str, Item)>) -> Item {
        Item::Map(
            entries
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        )
    }

    pub fn kind(&self) -> &'static str {
        match self {
            Item::Nil => "nil",
            Item::Bool(_) => "a bool",
            Item::Int(_) => "an integer",
            Item::Float(_) => "a float",
            Item::Str(_) => "a string",
            Item::Bytes(_) => "bytes",
            Item::List(_) => "a list",
            Item::Map(_) => "a map",
            Item::Array(_) => "an ndarray",
        }
    }

    /// From JSON (metadata dicts); numbers stay numbers.
    pub fn from_json(v: &serde_json::Value) -> Item {
        match v {
            serde_json::Value::Null => Item::Nil,
            serde_json::Value::Bool(b) => Item::Bool(*b),
            serde_json::Value::Number(n) => match n.as_i64() {
                Some(i) => Item::Int(i),
                None => Item::Float(n.as_f64().unwrap_or(f64::NAN)),
            },
            serde_json::Value::String(s) => Item::Str(s.clone()),
            serde_json::Value::Array(a) => Item::List(a.iter().map(Item::from_json).collect()),
            serde_json::Value::Object(o) => Item::Map(
                o.iter()
                    .map(|(k, v)| (k.clone(), Item::from_json(v)))
                    .collect(),
            ),
        }
    }
}

/// Decodes one frame.
pub fn decode(bytes: &[u8]) -> Result<Item, WireError> {
    if bytes.len() > MAX_FRAME_BYTES {
        return err(format!(
            "frame of {} bytes; at most {MAX_FRAME_BYTES}",
            bytes.len()
        ));
    }
    let mut rd = bytes;
    let v = rmpv::decode::read_value(&mut rd)
        .map_err(|e| WireError(format!("not a msgpack message: {e}")))?;
    if !rd.is_empty() {
        return err(format!("{} bytes after the msgpack message", rd.len()));
    }
    from_value(&v, "")
}

fn key_of(k: &Value) -> Option<&[u8]> {
    match k {
        Value::String(s) => Some(s.as_bytes()),
        Value::Binary(b) => Some(b),
        _ => None,
    }
}

fn get<'a>(entries: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    entries
        .iter()
        .find(|(k, _)| key_of(k) == Some(key.as_bytes()))
        .map(|(_, v)| v)
}

fn from_value(v: &Value, path: &str) -> Result<Item, WireError> {
    let at = |p: &str| {
        if p.is_empty() {
            "the message".to_string()
        } else {
            format!("`{p}`")
        }
    };
    Ok(match v {
        Value::Nil => Item::Nil,
        Value::Boolean(b) => Item::Bool(*b),
        Value::Integer(i) => match i.as_i64() {
            Some(i) => Item::Int(i),
            None => Item::Float(i.as_f64().unwrap_or(f64::NAN)),
        },
        Value::F32(f) => Item::Float(*f as f64),
        Value::F64(f) => Item::Float(*f),
        Value::String(s) => match s.as_str() {
            Some(s) => Item::Str(s.to_string()),
            None => return err(format!("{}: a string that is not UTF-8", at(path))),
        },
        Value::Binary(b) => Item::Bytes(b.clone()),
        Value::Array(a) => Item::List(
            a.iter()
                .enumerate()
                .map(|(i, x)| from_value(x, &format!("{path}[{i}]")))
                .collect::<Result<_, _>>()?,
        ),
        Value::Ext(..) => {
            return err(format!(
                "{}: msgpack extension types are not supported",
                at(path)
            ))
        }
        Value::Map(entries) => {
            if get(entries, "__ndarray__").is_some() {
                return ndarray(entries, path).map(Item::Array);
            }
            if get(entries, "__npgeneric__").is_some() {
                return npgeneric(entries, path);
            }
            let mut out = BTreeMap::new();
            for (k, x) in entries {
                let key = match key_of(k).map(std::str::from_utf8) {
                    Some(Ok(s)) => s.to_string(),
                    _ => return err(format!("{}: map keys must be strings", at(path))),
                };
                let sub = if path.is_empty() {
                    key.clone()
                } else {
                    format!("{path}.{key}")
                };
                out.insert(key, from_value(x, &sub)?);
            }
            Item::Map(out)
        }
    })
}

fn ndarray(entries: &[(Value, Value)], path: &str) -> Result<NdArray, WireError> {
    let field = |name: &str| {
        get(entries, name).ok_or_else(|| WireError(format!("ndarray `{path}` has no `{name}`")))
    };
    let data = match field("data")? {
        Value::Binary(b) => b.clone(),
        other => {
            return err(format!(
                "ndarray `{path}`: `data` must be bytes, not {other}"
            ))
        }
    };
    let dtype = match field("dtype")? {
        Value::String(s) => s.as_str().unwrap_or(""),
        other => {
            return err(format!(
                "ndarray `{path}`: `dtype` must be a string, not {other}"
            ))
        }
    };
    let dtype = Dtype::parse(dtype).map_err(|e| WireError(format!("ndarray `{path}`: {e}")))?;
    let shape = match field("shape")? {
        Value::Array(a) => a
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| {
                WireError(format!(
                    "ndarray `{path}`: `shape` must be non-negative integers"
                ))
            })?,
        other => {
            return err(format!(
                "ndarray `{path}`: `shape` must be a list, not {other}"
            ))
        }
    };
    NdArray::new(dtype, shape, data).map_err(|e| WireError(format!("ndarray `{path}`: {e}")))
}

fn npgeneric(entries: &[(Value, Value)], path: &str) -> Result<Item, WireError> {
    let data = get(entries, "data")
        .ok_or_else(|| WireError(format!("numpy scalar `{path}` has no `data`")))?;
    let dtype = match get(entries, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or(""),
        _ => return err(format!("numpy scalar `{path}` has no string `dtype`")),
    };
    Dtype::parse(dtype).map_err(|e| WireError(format!("numpy scalar `{path}`: {e}")))?;
    match from_value(data, path)? {
        x @ (Item::Bool(_) | Item::Int(_) | Item::Float(_)) => Ok(x),
        other => err(format!("numpy scalar `{path}` holds {}", other.kind())),
    }
}

/// Encodes one frame; arrays with openpi's bin keys.
pub fn encode(item: &Item) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    rmpv::encode::write_value(&mut out, &to_value(item)).expect("msgpack into memory");
    out
}

fn to_value(item: &Item) -> Value {
    let bin = |s: &str| Value::Binary(s.as_bytes().to_vec());
    match item {
        Item::Nil => Value::Nil,
        Item::Bool(b) => Value::Boolean(*b),
        Item::Int(i) => Value::from(*i),
        Item::Float(f) => Value::F64(*f),
        Item::Str(s) => Value::from(s.as_str()),
        Item::Bytes(b) => Value::Binary(b.clone()),
        Item::List(l) => Value::Array(l.iter().map(to_value).collect()),
        Item::Map(m) => Value::Map(
            m.iter()
                .map(|(k, v)| (Value::from(k.as_str()), to_value(v)))
                .collect(),
        ),
        Item::Array(a) => Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(a.data.clone())),
            (bin("dtype"), Value::from(a.dtype.as_str())),
            (
                bin("shape"),
                Value::Array(a.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn sample() -> Item {
        let img = NdArray::from_u8(vec![4, 5, 3], (0..60).collect()).unwrap();
        let state = NdArray::from_f32(vec![7], &[0.5, -1.0, 2.0, 0.0, 1.5, -0.25, 1.0]).unwrap();
        Item::map([
            ("observation/image", Item::Array(img)),
            ("observation/state", Item::Array(state)),
            ("prompt", Item::Str("pick up the red cup".into())),
            (
                "meta",
                Item::map([("n", Item::Int(3)), ("ok", Item::Bool(true))]),
            ),
        ])
    }

    #[test]
    fn round_trips_and_keeps_openpis_bin_keys() {
        let bytes = encode(&sample());
        assert_eq!(decode(&bytes).unwrap(), sample());
        // The ndarray marker is a msgpack bin (0xc4, len 11), as numpy-side `b"__ndarray__"`.
        let marker = [&[0xc4u8, 11][..], b"__ndarray__"].concat();
        assert!(bytes.windows(marker.len()).any(|w| w == marker));
    }

    #[test]
    fn str_keys_and_numpy_scalars_decode_too() {
        let v = Value::Map(vec![(
            Value::from("x"),
            Value::Map(vec![
                (Value::from("__npgeneric__"), Value::Boolean(true)),
                (Value::from("data"), Value::F64(0.5)),
                (Value::from("dtype"), Value::from("<f8")),
            ]),
        )]);
        let mut b = Vec::new();
        rmpv::encode::write_value(&mut b, &v).unwrap();
        assert_eq!(decode(&b).unwrap(), Item::map([("x", Item::Float(0.5))]));
    }

    fn array_frame(dtype: &str, shape: Vec<Value>, data: Vec<u8>) -> Vec<u8> {
        let v = Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (Value::Binary(b"shape".to_vec()), Value::Array(shape)),
        ]);
        let mut b = Vec::new();
        rmpv::encode::write_value(&mut b, &v).unwrap();
        b
    }

    #[test]
    fn bad_arrays_are_refused_with_a_reason() {
        let cases = [
            (
                array_frame("|O", vec![Value::from(1)], vec![0; 8]),
                "object",
            ),
            (array_frame("|V8", vec![Value::from(1)], vec![0; 8]), "void"),
            (
                array_frame("<c8", vec![Value::from(1)], vec![0; 8]),
                "complex",
            ),
            (
                array_frame(">f4", vec![Value::from(2)], vec![0; 8]),
                "big-endian",
            ),
            (
                array_frame("<f4", vec![Value::from(3)], vec![0; 8]),
                "needs 12 bytes",
            ),
            (
                array_frame(
                    "<f4",
                    vec![Value::from(u64::MAX), Value::from(u64::MAX)],
                    vec![0; 8],
                ),
                "overflows",
            ),
            (
                array_frame(
                    "<f4",
                    vec![Value::from(1 << 30), Value::from(1 << 30)],
                    vec![0; 8],
                ),
                "bytes",
            ),
            (
                array_frame("<f4", vec![Value::from(-1)], vec![0; 8]),
                "non-negative",
            ),
            (
                array_frame("<f4", vec![Value::from(1); 40], vec![0; 4]),
                "dimensions",
            ),
        ];
        for (bytes, why) in cases {
            let e = decode(&bytes).unwrap_err();
            assert!(e.0.contains(why), "{e} should say {why}");
        }
    }

    #[test]
    fn fuzzed_frames_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let good = encode(&sample());
        for n in 0..good.len() {
            assert!(
                decode(&good[..n]).is_err(),
                "a truncated frame of {n} bytes decoded"
            );
        }
        for _ in 0..20_000 {
            let mut b = good.clone();
            for _ in 0..rng.gen_range(1..8) {
                let i = rng.gen_range(0..b.len());
                b[i] = rng.gen();
            }
            let _ = decode(&b);
            let random: Vec<u8> = (0..rng.gen_range(0..64)).map(|_| rng.gen()).collect();
            let _ = decode(&random);
        }
        // Headers that claim huge containers.
        for header in [
            &[0xddu8, 0xff, 0xff, 0xff, 0xff][..],
            &[0xdf, 0xff, 0xff, 0xff, 0xff],
            &[0xc6, 0xff, 0xff, 0xff, 0xff],
        ] {
            assert!(decode(header).is_err());
        }
        // Deep nesting.
        assert!(decode(&vec![0x91u8; 100_000]).is_err());
    }
}
