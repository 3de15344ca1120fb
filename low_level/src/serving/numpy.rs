//! openpi's msgpack-numpy wire format (`openpi_client/msgpack_numpy.py`), on rmp's dynamic
//! msgpack values. Arrays travel as maps with **bin** keys `{b"__ndarray__": True, b"data":
//! C-order bytes, b"dtype": "<f4", b"shape": [..]}`, numpy scalars as `{b"__npgeneric__": True,
//! b"data": value, b"dtype": ..}`; everything else is plain msgpack. Decoding never trusts a
//! length: a container or string header is checked against the input left and the message's
//! [`Limits`] (values, nesting, decoded bytes) before anything is reserved for it, shapes are
//! multiplied with overflow checks and must match the bytes present, and object, void and
//! complex dtypes are refused, as openpi does. Encoding (of what this process built) uses rmpv.

use std::collections::BTreeMap;

use rmpv::Value;

const MAX_NDIM: usize = 16;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct WireError {
    pub message: String,
    /// Refused for its size (the frame or a decoding budget), not for what it says: a server
    /// closes with 1009 (message too big) rather than 1011.
    pub too_big: bool,
}

impl WireError {
    fn too_big(message: String) -> WireError {
        WireError {
            message,
            too_big: true,
        }
    }
}

fn err<T>(msg: impl Into<String>) -> Result<T, WireError> {
    Err(WireError {
        message: msg.into(),
        too_big: false,
    })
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

/// How much one message may hold. Each limit is checked while decoding, before the allocation
/// it guards: a msgpack nil is one byte on the wire but an [`Item`] in memory, so it is the
/// element budget, not the frame size, that bounds what a frame can make the server hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_frame_bytes: usize,
    /// Values in the whole message: every list item, map key and map value counts one.
    pub max_elements: usize,
    /// Lists and maps inside one another.
    pub max_depth: usize,
    /// What the decoded message may occupy: string and byte payloads plus [`ELEMENT_COST`] per
    /// element.
    pub max_decoded_bytes: usize,
}

/// Frames larger than this are refused before decoding.
pub const MAX_FRAME_BYTES: usize = 64 << 20;
/// An openpi observation holds tens of values (a few ndarray dicts and a prompt); pixels and
/// state travel as ndarray bytes, which count one element each.
pub const MAX_ELEMENTS: usize = 1 << 16;
/// openpi's dicts nest two or three levels (`images` → camera → ndarray dict).
pub const MAX_DEPTH: usize = 32;
/// What one decoded element is charged: at least an [`Item`] and a map key's `String`, with
/// room for the containers' own slack (`decoded_element_cost_covers_an_item` checks it).
pub const ELEMENT_COST: usize = 128;
/// The payload bytes a frame can carry plus the structure of [`MAX_ELEMENTS`] elements.
pub const MAX_DECODED_BYTES: usize = MAX_FRAME_BYTES + MAX_ELEMENTS * ELEMENT_COST;

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_frame_bytes: MAX_FRAME_BYTES,
            max_elements: MAX_ELEMENTS,
            max_depth: MAX_DEPTH,
            max_decoded_bytes: MAX_DECODED_BYTES,
        }
    }
}

/// Decodes one frame within the default [`Limits`].
pub fn decode(bytes: &[u8]) -> Result<Item, WireError> {
    decode_with(bytes, &Limits::default())
}

/// Decodes one frame within `limits`.
pub fn decode_with(bytes: &[u8], limits: &Limits) -> Result<Item, WireError> {
    if bytes.len() > limits.max_frame_bytes {
        return Err(WireError::too_big(format!(
            "a frame of {} bytes is over the limit of {} bytes",
            bytes.len(),
            limits.max_frame_bytes
        )));
    }
    let mut rd = Reader {
        input: bytes,
        pos: 0,
        limits: *limits,
        elements: 0,
        decoded_bytes: 0,
    };
    let item = rd.value(0).map_err(Fail::into_error)?;
    if rd.pos != bytes.len() {
        return err(format!(
            "{} bytes after the msgpack message",
            bytes.len() - rd.pos
        ));
    }
    Ok(item)
}

/// Where in the message a failure happened, innermost first: errors gather their path on the
/// way out, so decoding builds no path strings for the values that are fine.
enum Seg {
    Key(String),
    Index(usize),
}

struct Fail {
    message: String,
    too_big: bool,
    path: Vec<Seg>,
}

impl Fail {
    fn new(message: impl Into<String>) -> Fail {
        Fail {
            message: message.into(),
            too_big: false,
            path: Vec::new(),
        }
    }

    fn at(mut self, seg: Seg) -> Fail {
        self.path.push(seg);
        self
    }

    fn into_error(self) -> WireError {
        let mut path = String::new();
        for seg in self.path.iter().rev() {
            match seg {
                Seg::Key(k) if path.is_empty() => path.push_str(k),
                Seg::Key(k) => {
                    path.push('.');
                    path.push_str(k);
                }
                Seg::Index(i) => path.push_str(&format!("[{i}]")),
            }
        }
        let message = if path.is_empty() {
            self.message
        } else {
            format!("`{path}`: {}", self.message)
        };
        WireError {
            message,
            too_big: self.too_big,
        }
    }
}

fn fail<T>(message: impl Into<String>) -> Result<T, Fail> {
    Err(Fail::new(message))
}

struct Reader<'a> {
    input: &'a [u8],
    pos: usize,
    limits: Limits,
    elements: usize,
    decoded_bytes: usize,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.input.len() - self.pos
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], Fail> {
        if n > self.remaining() {
            return fail(format!(
                "not a whole msgpack message: it ends inside {what} at byte {} ({n} bytes needed, {} left)",
                self.pos,
                self.remaining()
            ));
        }
        let s = &self.input[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be<const N: usize>(&mut self, what: &str) -> Result<[u8; N], Fail> {
        let mut b = [0u8; N];
        b.copy_from_slice(self.take(N, what)?);
        Ok(b)
    }

    fn len(&mut self, width: usize, what: &str) -> Result<usize, Fail> {
        Ok(match width {
            1 => self.be::<1>(what)?[0] as usize,
            2 => u16::from_be_bytes(self.be(what)?) as usize,
            _ => u32::from_be_bytes(self.be(what)?) as usize,
        })
    }

    /// Pays for `elements` values and `payload` bytes, or refuses: called before whatever
    /// the payment is for is allocated.
    fn charge(&mut self, elements: usize, payload: usize) -> Result<(), Fail> {
        let l = self.limits;
        let n = self.elements.saturating_add(elements);
        if n > l.max_elements {
            return Err(Fail {
                message: format!(
                    "the message holds more than the limit of {} values (list items, map keys and values)",
                    l.max_elements
                ),
                too_big: true,
                path: Vec::new(),
            });
        }
        let b = self
            .decoded_bytes
            .saturating_add(payload)
            .saturating_add(elements.saturating_mul(ELEMENT_COST));
        if b > l.max_decoded_bytes {
            return Err(Fail {
                message: format!(
                    "the message decodes to more than {} bytes, the limit",
                    l.max_decoded_bytes
                ),
                too_big: true,
                path: Vec::new(),
            });
        }
        self.elements = n;
        self.decoded_bytes = b;
        Ok(())
    }

    /// Checks a container's header before anything is reserved for it: each of its `values`
    /// takes at least one byte of the input that is left, and must fit the budgets.
    fn open(&mut self, values: usize, depth: usize, what: &str) -> Result<(), Fail> {
        if depth >= self.limits.max_depth {
            return fail(format!(
                "lists and maps nested deeper than {} levels",
                self.limits.max_depth
            ));
        }
        if values > self.remaining() {
            return fail(format!(
                "not a whole msgpack message: a {what} at byte {} claims {values} values but {} bytes are left",
                self.pos,
                self.remaining()
            ));
        }
        let l = self.limits;
        if self.elements.saturating_add(values) > l.max_elements {
            return Err(Fail {
                message: format!(
                    "a {what} of {values} values is over the limit of {} values in a message",
                    l.max_elements
                ),
                too_big: true,
                path: Vec::new(),
            });
        }
        Ok(())
    }

    fn bytes(&mut self, n: usize, what: &str) -> Result<Vec<u8>, Fail> {
        if n > self.remaining() {
            return fail(format!(
                "not a whole msgpack message: {what} of {n} bytes at byte {} but {} bytes are left",
                self.pos,
                self.remaining()
            ));
        }
        self.charge(0, n)?;
        Ok(self.take(n, what)?.to_vec())
    }

    fn string(&mut self, n: usize) -> Result<Item, Fail> {
        let b = self.bytes(n, "a string")?;
        match String::from_utf8(b) {
            Ok(s) => Ok(Item::Str(s)),
            Err(_) => fail("a string that is not UTF-8"),
        }
    }

    fn value(&mut self, depth: usize) -> Result<Item, Fail> {
        self.charge(1, 0)?;
        let at = self.pos;
        let b = self.be::<1>("a value")?[0];
        Ok(match b {
            0x00..=0x7f => Item::Int(b as i64),
            0xe0..=0xff => Item::Int(b as i8 as i64),
            0x80..=0x8f => return self.map((b & 0x0f) as usize, depth),
            0x90..=0x9f => return self.list((b & 0x0f) as usize, depth),
            0xa0..=0xbf => return self.string((b & 0x1f) as usize),
            0xc0 => Item::Nil,
            0xc1 => {
                return fail(format!(
                    "not a msgpack message: byte 0xc1 at {at} is reserved and starts no value"
                ))
            }
            0xc2 => Item::Bool(false),
            0xc3 => Item::Bool(true),
            0xc4..=0xc6 => {
                let n = self.len(1 << (b - 0xc4), "a bin header")?;
                Item::Bytes(self.bytes(n, "bytes")?)
            }
            0xc7..=0xc9 | 0xd4..=0xd8 => return fail("msgpack extension types are not supported"),
            0xca => Item::Float(f32::from_be_bytes(self.be("a float32")?) as f64),
            0xcb => Item::Float(f64::from_be_bytes(self.be("a float64")?)),
            0xcc => Item::Int(self.be::<1>("a uint8")?[0] as i64),
            0xcd => Item::Int(u16::from_be_bytes(self.be("a uint16")?) as i64),
            0xce => Item::Int(u32::from_be_bytes(self.be("a uint32")?) as i64),
            0xcf => {
                let u = u64::from_be_bytes(self.be("a uint64")?);
                // Past i64, as rmpv reads it: a number, kept as a float.
                i64::try_from(u).map_or(Item::Float(u as f64), Item::Int)
            }
            0xd0 => Item::Int(self.be::<1>("an int8")?[0] as i8 as i64),
            0xd1 => Item::Int(i16::from_be_bytes(self.be("an int16")?) as i64),
            0xd2 => Item::Int(i32::from_be_bytes(self.be("an int32")?) as i64),
            0xd3 => Item::Int(i64::from_be_bytes(self.be("an int64")?)),
            0xd9..=0xdb => {
                let n = self.len(1 << (b - 0xd9), "a string header")?;
                return self.string(n);
            }
            0xdc | 0xdd => {
                let n = self.len(if b == 0xdc { 2 } else { 4 }, "a list header")?;
                return self.list(n, depth);
            }
            0xde | 0xdf => {
                let n = self.len(if b == 0xde { 2 } else { 4 }, "a map header")?;
                return self.map(n, depth);
            }
        })
    }

    fn list(&mut self, n: usize, depth: usize) -> Result<Item, Fail> {
        self.open(n, depth, "list")?;
        // Bounded by `open`: n is at most the input left and the element budget.
        let mut items = Vec::with_capacity(n);
        for i in 0..n {
            items.push(self.value(depth + 1).map_err(|f| f.at(Seg::Index(i)))?);
        }
        Ok(Item::List(items))
    }

    fn key(&mut self) -> Result<Vec<u8>, Fail> {
        self.charge(1, 0)?;
        let b = self.be::<1>("a map key")?[0];
        let n = match b {
            0xa0..=0xbf => (b & 0x1f) as usize,
            0xd9..=0xdb => self.len(1 << (b - 0xd9), "a string header")?,
            0xc4..=0xc6 => self.len(1 << (b - 0xc4), "a bin header")?,
            _ => return fail("map keys must be strings"),
        };
        self.bytes(n, "a map key")
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Item, Fail> {
        self.open(n.saturating_mul(2), depth, "map")?;
        let mut entries: Vec<(Vec<u8>, Item)> = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.key()?;
            let v = match self.value(depth + 1) {
                Ok(v) => v,
                Err(f) => return Err(f.at(Seg::Key(String::from_utf8_lossy(&k).into_owned()))),
            };
            entries.push((k, v));
        }
        let has = |key: &[u8]| entries.iter().any(|(k, _)| k == key);
        if has(b"__ndarray__") {
            return ndarray(entries).map(Item::Array).map_err(Fail::new);
        }
        if has(b"__npgeneric__") {
            return npgeneric(entries).map_err(Fail::new);
        }
        let mut out = BTreeMap::new();
        for (k, v) in entries {
            let Ok(k) = String::from_utf8(k) else {
                return fail("map keys must be UTF-8 strings");
            };
            if out.contains_key(&k) {
                return fail(format!("key `{k}` appears twice"));
            }
            out.insert(k, v);
        }
        Ok(Item::Map(out))
    }
}

fn take_field(entries: &mut Vec<(Vec<u8>, Item)>, name: &str) -> Option<Item> {
    let i = entries.iter().position(|(k, _)| k == name.as_bytes())?;
    Some(entries.swap_remove(i).1)
}

fn ndarray(mut entries: Vec<(Vec<u8>, Item)>) -> Result<NdArray, String> {
    let mut field = |name: &str| {
        take_field(&mut entries, name).ok_or_else(|| format!("ndarray has no `{name}`"))
    };
    let data = match field("data")? {
        Item::Bytes(b) => b,
        other => {
            return Err(format!(
                "ndarray `data` must be bytes, not {}",
                other.kind()
            ))
        }
    };
    let dtype = match field("dtype")? {
        Item::Str(s) => Dtype::parse(&s).map_err(|e| format!("ndarray: {e}"))?,
        other => {
            return Err(format!(
                "ndarray `dtype` must be a string, not {}",
                other.kind()
            ))
        }
    };
    let shape = match field("shape")? {
        Item::List(dims) => dims
            .iter()
            .map(|d| match d {
                Item::Int(i) => usize::try_from(*i)
                    .map_err(|_| "ndarray `shape` must be non-negative integers".to_string()),
                // Only a uint64 past i64 decodes as a float here: no array is that long.
                Item::Float(f) if *f >= i64::MAX as f64 => {
                    Err(format!("ndarray shape dimension {f} overflows"))
                }
                _ => Err("ndarray `shape` must be non-negative integers".to_string()),
            })
            .collect::<Result<Vec<usize>, String>>()?,
        other => {
            return Err(format!(
                "ndarray `shape` must be a list, not {}",
                other.kind()
            ))
        }
    };
    NdArray::new(dtype, shape, data).map_err(|e| format!("ndarray: {e}"))
}

fn npgeneric(mut entries: Vec<(Vec<u8>, Item)>) -> Result<Item, String> {
    let data = take_field(&mut entries, "data").ok_or("numpy scalar has no `data`")?;
    match take_field(&mut entries, "dtype") {
        Some(Item::Str(s)) => Dtype::parse(&s).map_err(|e| format!("numpy scalar: {e}"))?,
        _ => return Err("numpy scalar has no string `dtype`".into()),
    };
    match data {
        x @ (Item::Bool(_) | Item::Int(_) | Item::Float(_)) => Ok(x),
        other => Err(format!("numpy scalar holds {}", other.kind())),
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
            assert!(e.message.contains(why), "{e} should say {why}");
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

    /// A list header with its count, then `n` values of `fill`.
    fn big_list(n: u32, fill: u8) -> Vec<u8> {
        let mut b = vec![0xdd];
        b.extend_from_slice(&n.to_be_bytes());
        b.resize(5 + n as usize, fill);
        b
    }

    #[test]
    fn a_nil_array_is_refused_at_its_header() {
        // Issue 30's frame: 40 MB of nils, each a 1-byte value that would be an `Item`.
        let frame = big_list(40 << 20, 0xc0);
        let t = std::time::Instant::now();
        let e = decode(&frame).unwrap_err();
        assert!(t.elapsed().as_secs_f64() < 0.5, "took {:?}", t.elapsed());
        assert!(e.too_big, "{e}");
        assert!(
            e.message.contains(&format!("list of {} values", 40 << 20))
                && e.message.contains(&format!("limit of {MAX_ELEMENTS}")),
            "{e}"
        );
        // Just under the budget decodes: the limit is the element count, not the shape.
        assert!(matches!(
            decode(&big_list(MAX_ELEMENTS as u32 - 1, 0xc0)),
            Ok(Item::List(l)) if l.len() == MAX_ELEMENTS - 1
        ));
    }

    #[test]
    fn each_limit_is_checked_while_decoding() {
        let small = Limits {
            max_frame_bytes: 1 << 20,
            max_elements: 100,
            max_depth: 4,
            max_decoded_bytes: 10_000,
        };
        // Elements: many small lists, none of them over the limit alone.
        let mut b = vec![0xdc, 0, 20];
        for _ in 0..20 {
            b.extend_from_slice(&[0x95, 1, 2, 3, 4, 5]);
        }
        let roomy = Limits {
            max_decoded_bytes: 1 << 20,
            ..small
        };
        let e = decode_with(&b, &roomy).unwrap_err();
        assert!(
            e.too_big && e.message.contains("limit of 100 values"),
            "{e}"
        );
        // Decoded bytes: a few strings that together exceed the byte budget.
        let mut b = vec![0x94];
        for _ in 0..4 {
            b.extend_from_slice(&[0xda, 0x0b, 0xb8]);
            b.extend(std::iter::repeat_n(b'x', 3000));
        }
        let e = decode_with(&b, &small).unwrap_err();
        assert!(
            e.too_big && e.message.contains("more than 10000 bytes"),
            "{e}"
        );
        // Nesting, with the path of where it happened.
        let e = decode_with(&[0x91, 0x91, 0x91, 0x91, 0x91, 0xc0], &small).unwrap_err();
        assert!(
            e.message.contains("deeper than 4") && e.message.starts_with("`[0][0][0][0]`"),
            "{e}"
        );
        // The frame.
        let e = decode_with(&vec![0xc4; (1 << 20) + 1], &small).unwrap_err();
        assert!(e.too_big && e.message.contains("over the limit"), "{e}");
    }

    #[test]
    fn headers_are_checked_against_the_input_left() {
        // Claims far more values than bytes follow: refused before reserving anything.
        let mut b = vec![0xdf, 0x00, 0x00, 0x10, 0x00];
        b.extend_from_slice(&[0xa1, b'a', 0xc0]);
        let e = decode(&b).unwrap_err();
        assert!(
            !e.too_big && e.message.contains("claims 8192 values"),
            "{e}"
        );
        let e = decode(&[0xc6, 0x7f, 0xff, 0xff, 0xff, 1, 2]).unwrap_err();
        assert!(e.message.contains("bytes are left"), "{e}");
    }

    #[test]
    fn malformed_values_say_where() {
        let v = Value::Map(vec![(
            Value::from("images"),
            Value::Map(vec![
                (Value::from("a"), Value::Nil),
                (Value::from("a"), Value::Nil),
            ]),
        )]);
        let mut b = Vec::new();
        rmpv::encode::write_value(&mut b, &v).unwrap();
        assert_eq!(
            decode(&b).unwrap_err().message,
            "`images`: key `a` appears twice"
        );
        assert!(decode(&[0xc1]).unwrap_err().message.contains("0xc1"));
        let e = decode(&[0x81, 0xa1, b'k', 0xd4, 0, 0]).unwrap_err();
        assert_eq!(e.message, "`k`: msgpack extension types are not supported");
        let e = decode(&[0x81, 0x01, 0xc0]).unwrap_err();
        assert!(e.message.contains("map keys must be strings"), "{e}");
    }

    #[test]
    fn decoded_element_cost_covers_an_item() {
        assert!(
            std::mem::size_of::<Item>() + std::mem::size_of::<String>() <= ELEMENT_COST,
            "an Item is {} bytes",
            std::mem::size_of::<Item>()
        );
    }
}
