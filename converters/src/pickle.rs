//! A safe unpickler: pickle protocols 0–5 as data only.
//!
//! Nothing is ever imported or executed. `GLOBAL` / `STACK_GLOBAL` resolve
//! only the names in [`Global`] (what torch checkpoints need); any other name
//! is [`ConvertError::ForbiddenGlobal`]. `REDUCE` applies only those
//! globals, with our own pure implementations. Every length read from the
//! stream is checked against the bytes that remain before allocating, and
//! containers share their contents (`Rc`) so memo references cannot blow up
//! memory; nesting is bounded so drops and walks cannot overflow the stack.
//! Work that copies values the stream did not spell out (modifying a list or
//! dict that is also on the stack or in the memo, which copies it; building
//! an OrderedDict or bytes from an existing value) is bounded by
//! [`MAX_COPIED`], so a few kilobytes of `DUP`/`GET` + `APPEND` cannot take
//! quadratic time and memory.

use std::collections::HashMap;
use std::rc::Rc;

use crate::ConvertError;

/// Deepest container nesting we accept (torch checkpoints need < 10).
pub const MAX_DEPTH: u32 = 200;

/// Most values (or bytes) one pickle may copy out of values it already
/// holds (about 100 MB). Real checkpoints copy almost nothing: the only copy
/// is of a container that was memoized while still empty.
pub const MAX_COPIED: usize = 1 << 21;

/// Element type of a torch storage class (`torch.FloatStorage`, …).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageDtype {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            StorageDtype::F64 | StorageDtype::I64 => 8,
            StorageDtype::F32 | StorageDtype::I32 => 4,
            StorageDtype::F16 | StorageDtype::BF16 | StorageDtype::I16 => 2,
            StorageDtype::I8 | StorageDtype::U8 | StorageDtype::Bool => 1,
        }
    }
    /// Whether the element type is a float (converted to the output).
    pub fn is_float(self) -> bool {
        matches!(
            self,
            StorageDtype::F32 | StorageDtype::F16 | StorageDtype::BF16 | StorageDtype::F64
        )
    }
    fn from_class(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => StorageDtype::F32,
            "HalfStorage" => StorageDtype::F16,
            "BFloat16Storage" => StorageDtype::BF16,
            "DoubleStorage" => StorageDtype::F64,
            "LongStorage" => StorageDtype::I64,
            "IntStorage" => StorageDtype::I32,
            "ShortStorage" => StorageDtype::I16,
            "CharStorage" => StorageDtype::I8,
            "ByteStorage" => StorageDtype::U8,
            "BoolStorage" => StorageDtype::Bool,
            _ => return None,
        })
    }
}

/// The only globals a checkpoint may name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Global {
    /// `collections.OrderedDict` (a dict here).
    OrderedDict,
    /// `torch._utils._rebuild_tensor_v2`.
    RebuildTensorV2,
    /// `torch._utils._rebuild_tensor` (old checkpoints).
    RebuildTensor,
    /// `torch._utils._rebuild_parameter`.
    RebuildParameter,
    /// `torch._utils._rebuild_parameter_with_state`.
    RebuildParameterWithState,
    /// `torch._tensor._rebuild_from_type_v2` (tensor subclasses, torch ≥ 1.12).
    RebuildFromTypeV2,
    /// `torch.Tensor` / `torch.nn.parameter.Parameter` as a type argument.
    TensorType,
    /// `torch.FloatStorage` and friends.
    Storage(StorageDtype),
    /// `_codecs.encode` (how protocol 2 pickles `bytes`).
    CodecsEncode,
}

impl Global {
    fn resolve(module: &str, name: &str) -> Option<Self> {
        Some(match (module, name) {
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
            ("torch._tensor", "_rebuild_from_type_v2") => Global::RebuildFromTypeV2,
            ("torch", "Tensor") | ("torch.nn.parameter", "Parameter") => Global::TensorType,
            ("_codecs", "encode") => Global::CodecsEncode,
            ("torch", n) => Global::Storage(StorageDtype::from_class(n)?),
            _ => return None,
        })
    }
}

/// A storage reference produced by the persistent-load hook.
#[derive(Clone, Debug, PartialEq)]
pub struct StorageRef {
    pub dtype: StorageDtype,
    /// Key of the storage in the container (zip entry name / legacy key).
    pub key: String,
    /// Elements of the storage as declared by the pickle.
    pub numel: u64,
    /// Legacy storage views of the root `key`: `(view key, element offset, size)`.
    pub view: Option<(String, u64, u64)>,
}

/// A tensor rebuilt from `_rebuild_tensor_v2` arguments (not yet checked
/// against its storage).
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    pub storage: Rc<StorageRef>,
    pub offset: i64,
    pub shape: Vec<i64>,
    pub stride: Vec<i64>,
}

/// A list, tuple or dict with its nesting depth.
#[derive(Clone, Debug, PartialEq)]
pub struct Seq<T> {
    pub depth: u32,
    pub items: Vec<T>,
}

/// An unpickled value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond i64 (little-endian two's complement bytes).
    BigInt(Rc<[u8]>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    List(Rc<Seq<Value>>),
    Tuple(Rc<Seq<Value>>),
    /// Dicts and OrderedDicts, in insertion order (later keys win).
    Dict(Rc<Seq<(Value, Value)>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    fn depth(&self) -> u32 {
        match self {
            Value::List(s) | Value::Tuple(s) => s.depth,
            Value::Dict(s) => s.depth,
            _ => 0,
        }
    }
    fn seq(items: Vec<Value>) -> Rc<Seq<Value>> {
        let depth = 1 + items.iter().map(Value::depth).max().unwrap_or(0);
        Rc::new(Seq { depth, items })
    }
    /// A short description of the value's type for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }
    /// The string, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    /// Items of a list or tuple.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::List(s) | Value::Tuple(s) => Some(&s.items),
            _ => None,
        }
    }
    /// Entries of a dict.
    pub fn as_dict(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Dict(s) => Some(&s.items),
            _ => None,
        }
    }
    /// The value stored under string key `key` of a dict (last one wins).
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.as_dict()?
            .iter()
            .rev()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
    }
}

/// Turns a persistent id into a value (the container's storage lookup).
pub trait PersistentLoad {
    fn persistent_load(&mut self, pid: Value) -> Result<Value, ConvertError>;
}

/// Unpickles one pickle from the start of `data`; returns the value and the
/// number of bytes consumed (up to and including `STOP`).
pub fn unpickle(data: &[u8], pl: &mut dyn PersistentLoad) -> Result<(Value, usize), ConvertError> {
    Machine {
        data,
        pos: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        copied: 0,
        pl,
    }
    .run()
}

struct Machine<'a, 'p> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    /// Values copied so far (see [`MAX_COPIED`]).
    copied: usize,
    pl: &'p mut dyn PersistentLoad,
}

fn bad(at: usize, reason: impl Into<String>) -> ConvertError {
    ConvertError::Pickle {
        at,
        reason: reason.into(),
    }
}

impl Machine<'_, '_> {
    /// Accounts for copying `n` values; refuses past [`MAX_COPIED`].
    fn charge(&mut self, at: usize, n: usize) -> Result<(), ConvertError> {
        self.copied = self.copied.saturating_add(n);
        if self.copied > MAX_COPIED {
            return Err(bad(
                at,
                format!(
                    "more than {MAX_COPIED} values copied (a list, dict or string that is shared via DUP/GET and then modified or rebuilt over and over); refusing a pickle whose size would grow quadratically"
                ),
            ));
        }
        Ok(())
    }
    fn take(&mut self, n: usize) -> Result<&[u8], ConvertError> {
        if n > self.data.len() - self.pos {
            return Err(ConvertError::Truncated {
                what: format!(
                    "pickle stream: {n} bytes needed at byte {}, {} left",
                    self.pos,
                    self.data.len() - self.pos
                ),
            });
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, ConvertError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, ConvertError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, ConvertError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, ConvertError> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }
    /// Length-prefixed bytes; the length is checked before anything is copied.
    fn bytes_len(&mut self, n: u64) -> Result<&[u8], ConvertError> {
        let n = usize::try_from(n).map_err(|_| ConvertError::Truncated {
            what: format!("pickle stream: a {n}-byte string"),
        })?;
        self.take(n)
    }
    fn line(&mut self) -> Result<&str, ConvertError> {
        let rest = &self.data[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| ConvertError::Truncated {
                what: format!("pickle stream: unterminated line at byte {}", self.pos),
            })?;
        let at = self.pos;
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).map_err(|_| bad(at, "line is not UTF-8"))
    }
    fn utf8(at: usize, b: &[u8]) -> Result<Value, ConvertError> {
        std::str::from_utf8(b)
            .map(|s| Value::Str(Rc::from(s)))
            .map_err(|_| bad(at, "string is not valid UTF-8"))
    }
    fn pop(&mut self, at: usize) -> Result<Value, ConvertError> {
        self.stack.pop().ok_or_else(|| bad(at, "stack underflow"))
    }
    fn top(&mut self, at: usize) -> Result<&mut Value, ConvertError> {
        self.stack
            .last_mut()
            .ok_or_else(|| bad(at, "stack underflow"))
    }
    fn pop_mark(&mut self, at: usize) -> Result<Vec<Value>, ConvertError> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| bad(at, "no MARK on the stack"))?;
        if m > self.stack.len() {
            return Err(bad(at, "MARK above the stack"));
        }
        Ok(self.stack.split_off(m))
    }
    fn push(&mut self, at: usize, v: Value) -> Result<(), ConvertError> {
        if v.depth() > MAX_DEPTH {
            return Err(bad(
                at,
                format!("containers nested deeper than {MAX_DEPTH}"),
            ));
        }
        self.stack.push(v);
        Ok(())
    }
    fn memo_get(&self, at: usize, i: u32) -> Result<Value, ConvertError> {
        self.memo
            .get(&i)
            .cloned()
            .ok_or_else(|| bad(at, format!("memo entry {i} was never stored")))
    }
    fn memo_put(&mut self, at: usize, i: u32) -> Result<(), ConvertError> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| bad(at, "stack underflow"))?;
        self.memo.insert(i, v);
        Ok(())
    }
    fn global(&mut self, at: usize, module: &str, name: &str) -> Result<(), ConvertError> {
        let g = Global::resolve(module, name).ok_or_else(|| ConvertError::ForbiddenGlobal {
            at,
            module: module.to_string(),
            name: name.to_string(),
        })?;
        self.push(at, Value::Global(g))
    }
    fn append(&mut self, at: usize, items: Vec<Value>) -> Result<(), ConvertError> {
        // `Rc::make_mut` below copies a list that is shared.
        let copy = match self.stack.last() {
            Some(Value::List(l)) if Rc::strong_count(l) > 1 => l.items.len(),
            _ => 0,
        };
        self.charge(at, copy)?;
        let top = self.top(at)?;
        let Value::List(l) = top else {
            return Err(bad(at, format!("APPEND to a {}", top.kind())));
        };
        let l = Rc::make_mut(l);
        for v in items {
            l.depth = l.depth.max(v.depth() + 1);
            l.items.push(v);
        }
        if l.depth > MAX_DEPTH {
            return Err(bad(
                at,
                format!("containers nested deeper than {MAX_DEPTH}"),
            ));
        }
        Ok(())
    }
    fn set_items(&mut self, at: usize, items: Vec<Value>) -> Result<(), ConvertError> {
        if !items.len().is_multiple_of(2) {
            return Err(bad(at, "SETITEMS with an odd number of items"));
        }
        let copy = match self.stack.last() {
            Some(Value::Dict(d)) if Rc::strong_count(d) > 1 => d.items.len(),
            _ => 0,
        };
        self.charge(at, copy)?;
        let top = self.top(at)?;
        let Value::Dict(d) = top else {
            return Err(bad(at, format!("SETITEM on a {}", top.kind())));
        };
        let d = Rc::make_mut(d);
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.depth = d.depth.max(k.depth().max(v.depth()) + 1);
            d.items.push((k, v));
        }
        if d.depth > MAX_DEPTH {
            return Err(bad(
                at,
                format!("containers nested deeper than {MAX_DEPTH}"),
            ));
        }
        Ok(())
    }

    fn run(mut self) -> Result<(Value, usize), ConvertError> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                // --- structure ---
                b'(' => self.marks.push(self.stack.len()),
                b'.' => {
                    let v = self.pop(at)?;
                    return Ok((v, self.pos));
                }
                b'0' => {
                    self.pop(at)?;
                }
                b'1' => {
                    self.pop_mark(at)?;
                }
                b'2' => {
                    let v = self.top(at)?.clone();
                    self.push(at, v)?;
                }
                0x80 => {
                    let p = self.u8()?;
                    if p > 5 {
                        return Err(bad(at, format!("unsupported pickle protocol {p}")));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                // --- scalars ---
                b'N' => self.push(at, Value::None)?,
                0x88 => self.push(at, Value::Bool(true))?,
                0x89 => self.push(at, Value::Bool(false))?,
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.push(at, Value::Int(v))?
                }
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push(at, Value::Int(v))?
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.push(at, Value::Int(v))?
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as u64
                    } else {
                        self.u32()? as u64
                    };
                    let b = self.bytes_len(n)?;
                    let v = long_value(b);
                    self.push(at, v)?
                }
                b'I' | b'L' => {
                    let l = self.line()?.trim_end_matches('L').to_string();
                    let v = match l.as_str() {
                        "00" if op == b'I' => Value::Bool(false),
                        "01" if op == b'I' => Value::Bool(true),
                        s => Value::Int(
                            s.parse()
                                .map_err(|_| bad(at, format!("bad integer literal `{s}`")))?,
                        ),
                    };
                    self.push(at, v)?
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                    self.push(at, Value::Float(v))?
                }
                b'F' => {
                    let l = self.line()?.to_string();
                    let v = l
                        .parse()
                        .map_err(|_| bad(at, format!("bad float literal `{l}`")))?;
                    self.push(at, Value::Float(v))?
                }
                // --- strings and bytes ---
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => self.u32()? as u64,
                        0x8c => self.u8()? as u64,
                        _ => self.u64()?,
                    };
                    let b = self.bytes_len(n)?;
                    let v = Self::utf8(at, b)?;
                    self.push(at, v)?
                }
                b'B' | b'C' | 0x8e | 0x96 | b'T' | b'U' => {
                    let n = match op {
                        b'B' | b'T' => self.u32()? as u64,
                        b'C' | b'U' => self.u8()? as u64,
                        _ => self.u64()?,
                    };
                    let b: Rc<[u8]> = Rc::from(self.bytes_len(n)?);
                    // Python 2 str (BINSTRING) becomes bytes too.
                    self.push(at, Value::Bytes(b))?
                }
                b'S' | b'V' => {
                    let name = if op == b'S' { "STRING" } else { "UNICODE" };
                    return Err(ConvertError::UnsupportedOpcode {
                        at,
                        name: name.into(),
                    });
                }
                // --- containers ---
                b']' => self.push(at, Value::List(Value::seq(Vec::new())))?,
                b')' => self.push(at, Value::Tuple(Value::seq(Vec::new())))?,
                b'}' => self.push(
                    at,
                    Value::Dict(Rc::new(Seq {
                        depth: 1,
                        items: Vec::new(),
                    })),
                )?,
                0x8f => self.push(at, Value::List(Value::seq(Vec::new())))?, // EMPTY_SET
                b'l' => {
                    let items = self.pop_mark(at)?;
                    self.push(at, Value::List(Value::seq(items)))?
                }
                b't' | 0x91 => {
                    let items = self.pop_mark(at)?;
                    self.push(at, Value::Tuple(Value::seq(items)))?
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(bad(at, "stack underflow"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push(at, Value::Tuple(Value::seq(items)))?
                }
                b'd' => {
                    let items = self.pop_mark(at)?;
                    self.push(
                        at,
                        Value::Dict(Rc::new(Seq {
                            depth: 1,
                            items: Vec::new(),
                        })),
                    )?;
                    self.set_items(at, items)?
                }
                b'a' => {
                    let v = self.pop(at)?;
                    self.append(at, vec![v])?
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark(at)?;
                    self.append(at, items)?
                }
                b's' => {
                    let v = self.pop(at)?;
                    let k = self.pop(at)?;
                    self.set_items(at, vec![k, v])?
                }
                b'u' => {
                    let items = self.pop_mark(at)?;
                    self.set_items(at, items)?
                }
                // --- memo ---
                b'g' => {
                    let i = self.line()?.to_string();
                    let i = i.parse().map_err(|_| bad(at, "bad GET index"))?;
                    let v = self.memo_get(at, i)?;
                    self.push(at, v)?
                }
                b'h' => {
                    let i = self.u8()? as u32;
                    let v = self.memo_get(at, i)?;
                    self.push(at, v)?
                }
                b'j' => {
                    let i = self.u32()?;
                    let v = self.memo_get(at, i)?;
                    self.push(at, v)?
                }
                b'p' => {
                    let i = self.line()?.to_string();
                    let i = i.parse().map_err(|_| bad(at, "bad PUT index"))?;
                    self.memo_put(at, i)?
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    self.memo_put(at, i)?
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(at, i)?
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    self.memo_put(at, i)?
                }
                // --- globals and calls ---
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.global(at, &module, &name)?
                }
                0x93 => {
                    let name = self.pop(at)?;
                    let module = self.pop(at)?;
                    match (module.as_str(), name.as_str()) {
                        (Some(m), Some(n)) => {
                            let (m, n) = (m.to_string(), n.to_string());
                            self.global(at, &m, &n)?
                        }
                        _ => return Err(bad(at, "STACK_GLOBAL needs two strings")),
                    }
                }
                b'R' | 0x81 => {
                    let args = self.pop(at)?;
                    let f = self.pop(at)?;
                    let v = self.call(at, f, args)?;
                    self.push(at, v)?
                }
                0x92 => {
                    let _kwargs = self.pop(at)?;
                    let args = self.pop(at)?;
                    let f = self.pop(at)?;
                    let v = self.call(at, f, args)?;
                    self.push(at, v)?
                }
                b'o' => {
                    let mut items = self.pop_mark(at)?;
                    if items.is_empty() {
                        return Err(bad(at, "OBJ without a class"));
                    }
                    let f = items.remove(0);
                    let v = self.call(at, f, Value::Tuple(Value::seq(items)))?;
                    self.push(at, v)?
                }
                b'i' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    let items = self.pop_mark(at)?;
                    let g = Global::resolve(&module, &name).ok_or_else(|| {
                        ConvertError::ForbiddenGlobal {
                            at,
                            module: module.clone(),
                            name: name.clone(),
                        }
                    })?;
                    let v = self.call(at, Value::Global(g), Value::Tuple(Value::seq(items)))?;
                    self.push(at, v)?
                }
                b'b' => {
                    // BUILD: object state (e.g. an OrderedDict's `_metadata`).
                    // Allowed objects keep no attributes, so it is dropped.
                    let _state = self.pop(at)?;
                    let top = self.top(at)?;
                    if !matches!(top, Value::Dict(_) | Value::Tensor(_)) {
                        return Err(bad(at, format!("BUILD on a {}", top.kind())));
                    }
                }
                b'P' => {
                    let pid = self.line()?.to_string();
                    let v = self
                        .pl
                        .persistent_load(Value::Str(Rc::from(pid.as_str())))?;
                    self.push(at, v)?
                }
                b'Q' => {
                    let pid = self.pop(at)?;
                    let v = self.pl.persistent_load(pid)?;
                    self.push(at, v)?
                }
                0x98 => {} // READONLY_BUFFER: no-op on our bytes
                0x82..=0x84 => {
                    return Err(ConvertError::UnsupportedOpcode {
                        at,
                        name: "EXT (copyreg extension registry)".into(),
                    })
                }
                0x97 => {
                    return Err(ConvertError::UnsupportedOpcode {
                        at,
                        name: "NEXT_BUFFER (out-of-band data)".into(),
                    })
                }
                _ => return Err(ConvertError::UnknownOpcode { at, opcode: op }),
            }
        }
    }

    /// `REDUCE` of an allowlisted global, with our own implementation.
    fn call(&mut self, at: usize, f: Value, args: Value) -> Result<Value, ConvertError> {
        let Value::Global(g) = f else {
            return Err(bad(at, format!("call of a {}, not a global", f.kind())));
        };
        let Value::Tuple(args) = args else {
            return Err(bad(at, format!("call arguments are a {}", args.kind())));
        };
        let a = &args.items;
        let arg = |i: usize| {
            a.get(i)
                .ok_or_else(|| bad(at, format!("{g:?} needs at least {} arguments", i + 1)))
        };
        match g {
            Global::OrderedDict => {
                let mut items = Vec::new();
                if let Some(init) = a.first() {
                    let init = init
                        .as_seq()
                        .ok_or_else(|| bad(at, "OrderedDict of a non-sequence"))?;
                    self.charge(at, init.len())?;
                    for pair in init {
                        match pair.as_seq() {
                            Some([k, v]) => items.push((k.clone(), v.clone())),
                            _ => return Err(bad(at, "OrderedDict item is not a pair")),
                        }
                    }
                }
                let depth = 1 + items
                    .iter()
                    .map(|(k, v)| k.depth().max(v.depth()))
                    .max()
                    .unwrap_or(0);
                Ok(Value::Dict(Rc::new(Seq { depth, items })))
            }
            Global::RebuildTensorV2 | Global::RebuildTensor => {
                let Value::Storage(s) = arg(0)? else {
                    return Err(bad(at, "tensor rebuilt from a non-storage"));
                };
                let int = |v: &Value| match v {
                    Value::Int(i) => Ok(*i),
                    _ => Err(bad(
                        at,
                        format!("tensor size/stride/offset is a {}", v.kind()),
                    )),
                };
                let ints = |v: &Value| -> Result<Vec<i64>, ConvertError> {
                    v.as_seq()
                        .ok_or_else(|| bad(at, "tensor size/stride is not a tuple"))?
                        .iter()
                        .map(int)
                        .collect()
                };
                let offset = int(arg(1)?)?;
                let shape = ints(arg(2)?)?;
                let stride = ints(arg(3)?)?;
                self.charge(at, shape.len() + stride.len())?;
                if shape.len() != stride.len() {
                    return Err(bad(
                        at,
                        format!(
                            "tensor of {} dims with {} strides",
                            shape.len(),
                            stride.len()
                        ),
                    ));
                }
                Ok(Value::Tensor(Rc::new(TensorRef {
                    storage: s.clone(),
                    offset,
                    shape,
                    stride,
                })))
            }
            Global::RebuildParameter | Global::RebuildParameterWithState => match arg(0)? {
                t @ Value::Tensor(_) => Ok(t.clone()),
                v => Err(bad(at, format!("parameter of a {}", v.kind()))),
            },
            Global::RebuildFromTypeV2 => {
                let func = arg(0)?.clone();
                if !matches!(arg(1)?, Value::Global(Global::TensorType)) {
                    return Err(bad(at, "_rebuild_from_type_v2 of a type other than Tensor"));
                }
                let inner = arg(2)?.clone();
                self.call(at, func, inner)
            }
            Global::CodecsEncode => {
                let s = arg(0)?
                    .as_str()
                    .ok_or_else(|| bad(at, "_codecs.encode of a non-string"))?;
                self.charge(at, s.len())?;
                // latin-1: each char is one byte.
                let b = s
                    .chars()
                    .map(|c| u8::try_from(c as u32))
                    .collect::<Result<Vec<u8>, _>>()
                    .map_err(|_| bad(at, "_codecs.encode: not latin-1"))?;
                Ok(Value::Bytes(Rc::from(b)))
            }
            Global::TensorType | Global::Storage(_) => {
                Err(bad(at, format!("{g:?} is a type here, not callable")))
            }
        }
    }
}

/// LONG1/LONG4 payload: i64 if it fits, else the raw bytes.
fn long_value(b: &[u8]) -> Value {
    if b.is_empty() {
        return Value::Int(0);
    }
    if b.len() <= 8 {
        let neg = b[b.len() - 1] & 0x80 != 0;
        let mut buf = [if neg { 0xff } else { 0 }; 8];
        buf[..b.len()].copy_from_slice(b);
        return Value::Int(i64::from_le_bytes(buf));
    }
    Value::BigInt(Rc::from(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    struct NoPersist;
    impl PersistentLoad for NoPersist {
        fn persistent_load(&mut self, _: Value) -> Result<Value, ConvertError> {
            Err(bad(0, "no persistent ids here"))
        }
    }

    fn load(b: &[u8]) -> Result<Value, ConvertError> {
        unpickle(b, &mut NoPersist).map(|(v, _)| v)
    }

    #[test]
    fn dict_of_ints_and_strings() {
        // pickle.dumps({'a': 1, 'b': [2, 'x']}, protocol=2)
        let b = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01K\x01X\x01\x00\x00\x00bq\x02]q\x03(K\x02X\x01\x00\x00\x00xq\x04eu.";
        let v = load(b).unwrap();
        assert_eq!(v.get("a"), Some(&Value::Int(1)));
        let l = v.get("b").unwrap().as_seq().unwrap();
        assert_eq!(l[1].as_str(), Some("x"));
    }

    #[test]
    fn forbidden_global_is_named() {
        let b = b"\x80\x02cposix\nsystem\nX\x02\x00\x00\x00lsq\x00\x85R.";
        match load(b) {
            Err(ConvertError::ForbiddenGlobal { module, name, .. }) => {
                assert_eq!((module.as_str(), name.as_str()), ("posix", "system"))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn huge_declared_string_is_truncation_not_allocation() {
        let b = b"\x80\x04\x8d\xff\xff\xff\xff\xff\xff\xff\x7f";
        assert!(matches!(load(b), Err(ConvertError::Truncated { .. })));
    }

    #[test]
    fn memo_doubling_stays_linear() {
        // l = []; repeat 64 times: l = [l, l]  — 2^64 leaves if copied.
        let mut b = b"\x80\x02]q\x00".to_vec();
        for i in 0..64u8 {
            b.extend_from_slice(&[b'h', i, b'h', i, 0x86, b'q', i + 1]);
        }
        b.push(b'.');
        let v = load(&b).unwrap();
        assert_eq!(v.depth(), 65);
    }

    /// Refused as too much copying, before time or memory grow.
    fn assert_copy_bomb(b: &[u8]) {
        match load(b) {
            Err(ConvertError::Pickle { reason, .. }) => {
                assert!(reason.contains("copied"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn dup_then_append_stays_linear() {
        // l = []; repeat: keep l on the stack and append to a copy of it —
        // n lists of sizes 1..n (quadratic memory) if copies were free.
        let mut b = b"\x80\x02]".to_vec();
        for _ in 0..5000 {
            b.extend_from_slice(b"2K\x01a");
        }
        b.push(b'.');
        assert_copy_bomb(&b);
        // The same through the memo (PUT after every APPEND), and for dicts.
        let mut b = b"\x80\x02]q\x00".to_vec();
        for _ in 0..5000 {
            b.extend_from_slice(b"K\x01aq\x00h\x00");
        }
        b.push(b'.');
        assert_copy_bomb(&b);
        let mut b = b"\x80\x02}".to_vec();
        for i in 0..5000u32 {
            b.push(b'2');
            b.push(b'J');
            b.extend_from_slice(&i.to_le_bytes());
            b.extend_from_slice(b"K\x01s");
        }
        b.push(b'.');
        assert_copy_bomb(&b);
    }

    #[test]
    fn rebuilding_shared_values_stays_linear() {
        // OrderedDict(pairs) over and over from one memoized list of pairs.
        let mut b = b"\x80\x02](".to_vec();
        for _ in 0..2000 {
            b.extend_from_slice(b"K\x01K\x02\x86");
        }
        b.extend_from_slice(b"eq\x00ccollections\nOrderedDict\nq\x01");
        for _ in 0..2000 {
            b.extend_from_slice(b"h\x01h\x00\x85R");
        }
        b.push(b'.');
        assert_copy_bomb(&b);
        // _codecs.encode of one memoized 64 KiB string, over and over.
        let mut b = b"\x80\x02c_codecs\nencode\nq\x00X\x00\x00\x01\x00".to_vec();
        b.extend(std::iter::repeat_n(b'a', 1 << 16));
        b.extend_from_slice(b"q\x01");
        for _ in 0..100 {
            b.extend_from_slice(b"h\x00h\x01\x85R");
        }
        b.push(b'.');
        assert_copy_bomb(&b);
    }

    #[test]
    fn memoized_empty_containers_cost_nothing() {
        // What pickle writes for every list and dict: PUT while empty, then
        // fill in batches — far more items than MAX_COPIED would allow to copy.
        let n = MAX_COPIED + 10;
        let mut b = b"\x80\x02]q\x00".to_vec();
        for chunk in 0..n.div_ceil(1000) {
            b.push(b'(');
            b.extend(std::iter::repeat_n(b'N', 1000.min(n - chunk * 1000)));
            b.push(b'e');
        }
        b.push(b'.');
        assert_eq!(load(&b).unwrap().as_seq().unwrap().len(), n);
    }

    #[test]
    fn deep_nesting_is_refused() {
        let mut b = b"\x80\x02".to_vec();
        b.extend(std::iter::repeat_n(b']', 10_000));
        b.extend(std::iter::repeat_n(b'a', 9_999));
        b.push(b'.');
        assert!(matches!(load(&b), Err(ConvertError::Pickle { .. })));
    }

    #[test]
    fn unknown_opcode() {
        assert!(matches!(
            load(b"\x80\x02\xff."),
            Err(ConvertError::UnknownOpcode { opcode: 0xff, .. })
        ));
    }
}
