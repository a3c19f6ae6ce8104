//! A restricted pickle reader for `torch.save` state dicts.
//!
//! It interprets the opcodes `torch.save` emits (protocol 2, plus the harmless framing and
//! binary-string opcodes of later protocols) and builds only plain data: `None`, bools,
//! ints, floats, strings, bytes, tuples, lists, dicts, and tensor descriptions. The only
//! globals it resolves are the ones a state dict needs, each mapped to a fixed Rust
//! behaviour: `collections.OrderedDict` (an empty dict), `torch._utils._rebuild_tensor_v2`
//! and `torch._utils._rebuild_parameter` (a [`TensorRef`]), and the typed storage classes
//! such as `torch.FloatStorage` (a dtype tag inside a persistent id). Any other global, and
//! every opcode not listed in [`Machine::step`], is refused with an error that names it and
//! its byte offset. Nothing is ever executed.
//!
//! Mutable containers (lists, dicts) live in arenas and are referenced by index, so the
//! memo shares them the way Python does (a dict memoized before its items are set is the
//! same dict later) and copying a value is cheap.

use std::collections::HashMap;
use std::rc::Rc;

use ecovla_kernels::tensor::DType;

/// A storage referenced by a persistent id `('storage', <type>, key, location, numel)`.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct StorageRef {
    /// The record name under `<archive>/data/`.
    pub key: String,
    pub dtype: DType,
    /// Element count of the whole storage.
    pub numel: u64,
}

/// `_rebuild_tensor_v2(storage, offset, size, stride, …)`: a strided view of a storage.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct TensorRef {
    pub storage: Rc<StorageRef>,
    /// Offset into the storage, in elements.
    pub offset: u64,
    pub shape: Vec<usize>,
    /// Strides in elements.
    pub stride: Vec<usize>,
}

/// The only callables a pickle may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Callable {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    StorageType(DType),
}

/// Index of a list in [`Pickle::lists`] or of a dict in [`Pickle::dicts`]. Only the
/// machine creates ids, each for a container it has just pushed, so every id is valid.
pub(crate) type ObjectId = usize;

/// A pickled value. Leaves a state dict never needs (bools, floats, bytes) keep only
/// their kind; ints and strings keep their value (sizes, offsets, keys).
#[derive(Debug, Clone)]
pub(crate) enum Value {
    None,
    Bool,
    Int(i64),
    Float,
    Str(Rc<str>),
    Bytes,
    Tuple(Rc<[Value]>),
    List(ObjectId),
    Dict(ObjectId),
    Callable(Callable),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool => "bool",
            Value::Int(_) => "int",
            Value::Float => "float",
            Value::Str(_) => "str",
            Value::Bytes => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Callable(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }
}

/// A dict in insertion order; assigning an existing string key replaces its value.
#[derive(Debug, Default)]
pub(crate) struct Dict {
    pub items: Vec<(Value, Value)>,
    str_keys: HashMap<Rc<str>, usize>,
}

impl Dict {
    fn set(&mut self, key: Value, value: Value) {
        if let Value::Str(s) = &key {
            if let Some(&i) = self.str_keys.get(s) {
                self.items[i].1 = value;
                return;
            }
            self.str_keys.insert(Rc::clone(s), self.items.len());
        }
        self.items.push((key, value));
    }
}

/// The result of reading a pickle: its top-level value and the containers it refers to.
#[derive(Debug)]
pub(crate) struct Pickle {
    pub root: Value,
    pub dicts: Vec<Dict>,
}

impl Pickle {
    /// The items of a dict value, `None` for anything else.
    pub fn dict_items(&self, value: &Value) -> Option<&[(Value, Value)]> {
        match value {
            Value::Dict(id) => self.dicts.get(*id).map(|d| &d.items[..]),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum PickleErrorKind {
    UnsupportedOpcode { opcode: u8, name: &'static str },
    DisallowedGlobal { module: String, name: String },
    Malformed(String),
}

/// A refusal or a format error at byte `offset` of the pickle stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct PickleError {
    pub offset: u64,
    pub kind: PickleErrorKind,
}

/// Reads a pickle stream into plain values.
pub(crate) fn parse(data: &[u8]) -> Result<Pickle, PickleError> {
    let mut machine = Machine {
        data,
        pos: 0,
        op_start: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        lists: Vec::new(),
        dicts: Vec::new(),
        pushed: 0,
    };
    loop {
        machine.op_start = machine.pos;
        if let Some(root) = machine.step()? {
            return Ok(Pickle {
                root,
                dicts: machine.dicts,
            });
        }
    }
}

/// The opcode names of the pickle format, for error messages.
fn opcode_name(op: u8) -> &'static str {
    match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "an unknown opcode",
    }
}

/// The allow-list: `module.name` → what it means here.
fn resolve_global(module: &str, name: &str) -> Option<Callable> {
    let storage = |dtype| Some(Callable::StorageType(dtype));
    match (module, name) {
        ("collections", "OrderedDict") => Some(Callable::OrderedDict),
        ("torch._utils", "_rebuild_tensor_v2") => Some(Callable::RebuildTensorV2),
        ("torch._utils", "_rebuild_parameter") => Some(Callable::RebuildParameter),
        ("torch", "DoubleStorage") => storage(DType::F64),
        ("torch", "FloatStorage") => storage(DType::F32),
        ("torch", "HalfStorage") => storage(DType::F16),
        ("torch", "BFloat16Storage") => storage(DType::BF16),
        ("torch", "LongStorage") => storage(DType::I64),
        ("torch", "IntStorage") => storage(DType::I32),
        ("torch", "ShortStorage") => storage(DType::I16),
        ("torch", "CharStorage") => storage(DType::I8),
        ("torch", "ByteStorage") => storage(DType::U8),
        ("torch", "BoolStorage") => storage(DType::Bool),
        _ => None,
    }
}

/// Deepest MARK nesting accepted; real state dicts nest a handful of levels.
const MAX_MARKS: usize = 10_000;
/// Most values a pickle may create (every push onto the stack counts). A state dict needs
/// about 30 per tensor — CogACT's whole-model file, with some 1,100 tensors, needs ~40,000 —
/// while a crafted stream of one-byte opcodes could otherwise make ~100 bytes of values per
/// byte of input.
const MAX_VALUES: usize = 1 << 21;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    op_start: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    lists: Vec<Vec<Value>>,
    dicts: Vec<Dict>,
    /// Values pushed or memoized so far (see [`MAX_VALUES`]).
    pushed: usize,
}

impl Machine<'_> {
    fn error(&self, kind: PickleErrorKind) -> PickleError {
        PickleError {
            offset: self.op_start as u64,
            kind,
        }
    }

    fn malformed(&self, detail: impl Into<String>) -> PickleError {
        self.error(PickleErrorKind::Malformed(detail.into()))
    }

    fn take(&mut self, n: u64) -> Result<&[u8], PickleError> {
        let available = (self.data.len() - self.pos) as u64;
        if n > available {
            return Err(self.malformed(format!("needs {n} more bytes, only {available} remain")));
        }
        let start = self.pos;
        self.pos += n as usize;
        Ok(&self.data[start..self.pos])
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn le_u64(&mut self, width: u64) -> Result<u64, PickleError> {
        let bytes = self.take(width)?;
        Ok(bytes
            .iter()
            .rev()
            .fold(0u64, |acc, &b| (acc << 8) | u64::from(b)))
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(len) = rest.iter().position(|&b| b == b'\n') else {
            return Err(self.malformed("GLOBAL name is not terminated by a newline"));
        };
        let text = std::str::from_utf8(&rest[..len])
            .map_err(|_| self.malformed("GLOBAL name is not UTF-8"))?
            .to_string();
        self.pos += len + 1;
        Ok(text)
    }

    fn string(&mut self, len: u64) -> Result<Value, PickleError> {
        let bytes = self.take(len)?;
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Value::Str(Rc::from(s))),
            Err(_) => Err(self.malformed("string is not valid UTF-8")),
        }
    }

    fn bytes(&mut self, len: u64) -> Result<Value, PickleError> {
        self.take(len)?;
        Ok(Value::Bytes)
    }

    /// LONG1/LONG4: little-endian two's complement, up to 64 bits.
    fn long(&mut self, len: u64) -> Result<Value, PickleError> {
        if len > 8 {
            return Err(self.malformed(format!("integer of {len} bytes exceeds 64 bits")));
        }
        if len == 0 {
            return Ok(Value::Int(0));
        }
        let raw = self.le_u64(len)?;
        let shift = 64 - 8 * len as u32;
        Ok(Value::Int(((raw << shift) as i64) >> shift))
    }

    /// Counts one more value made (pushed, or memoized) against [`MAX_VALUES`].
    fn count_value(&mut self) -> Result<(), PickleError> {
        self.pushed += 1;
        if self.pushed > MAX_VALUES {
            return Err(self.malformed(format!(
                "more than {MAX_VALUES} values, far more than a state dict holds"
            )));
        }
        Ok(())
    }

    fn push(&mut self, v: Value) -> Result<(), PickleError> {
        self.count_value()?;
        self.stack.push(v);
        Ok(())
    }

    /// The bottom of the part of the stack the current opcode may consume.
    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        if self.stack.len() <= self.floor() {
            return Err(self.malformed("stack underflow"));
        }
        Ok(self.stack.pop().unwrap_or(Value::None))
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Value>, PickleError> {
        if self.stack.len() < self.floor() + n {
            return Err(self.malformed("stack underflow"));
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    /// Pops everything above the top MARK, and the mark.
    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let Some(mark) = self.marks.pop() else {
            return Err(self.malformed("no MARK on the stack"));
        };
        Ok(self.stack.split_off(mark))
    }

    fn top(&self) -> Result<&Value, PickleError> {
        match self.stack.last() {
            Some(v) if self.stack.len() > self.floor() => Ok(v),
            _ => Err(self.malformed("stack underflow")),
        }
    }

    fn new_dict(&mut self) -> Value {
        self.dicts.push(Dict::default());
        Value::Dict(self.dicts.len() - 1)
    }

    fn new_list(&mut self) -> Value {
        self.lists.push(Vec::new());
        Value::List(self.lists.len() - 1)
    }

    fn dict_mut(&mut self, target: &Value) -> Result<&mut Dict, PickleError> {
        match target {
            Value::Dict(id) => Ok(&mut self.dicts[*id]),
            other => Err(self.malformed(format!("SETITEM(S) on a {}, not a dict", other.kind()))),
        }
    }

    fn list_mut(&mut self, target: &Value) -> Result<&mut Vec<Value>, PickleError> {
        match target {
            Value::List(id) => Ok(&mut self.lists[*id]),
            other => Err(self.malformed(format!("APPEND(S) on a {}, not a list", other.kind()))),
        }
    }

    fn memo_put(&mut self, key: u32) -> Result<(), PickleError> {
        self.count_value()?;
        let v = self.top()?.clone();
        self.memo.insert(key, v);
        Ok(())
    }

    fn memo_get(&mut self, key: u32) -> Result<(), PickleError> {
        let v = self
            .memo
            .get(&key)
            .cloned()
            .ok_or_else(|| self.malformed(format!("memo entry {key} was never stored")))?;
        self.push(v)?;
        Ok(())
    }

    fn global(&mut self, module: &str, name: &str) -> Result<(), PickleError> {
        match resolve_global(module, name) {
            Some(c) => {
                self.push(Value::Callable(c))?;
                Ok(())
            }
            None => Err(self.error(PickleErrorKind::DisallowedGlobal {
                module: module.to_string(),
                name: name.to_string(),
            })),
        }
    }

    fn int_arg(&self, v: &Value, what: &str) -> Result<u64, PickleError> {
        match v {
            Value::Int(i) if *i >= 0 => Ok(*i as u64),
            other => Err(self.malformed(format!(
                "{what}: expected a non-negative int, found {}",
                other.kind()
            ))),
        }
    }

    fn dims_arg(&self, v: &Value, what: &str) -> Result<Vec<usize>, PickleError> {
        let Value::Tuple(items) = v else {
            return Err(self.malformed(format!("{what}: expected a tuple, found {}", v.kind())));
        };
        items
            .iter()
            .map(|d| {
                let n = self.int_arg(d, what)?;
                usize::try_from(n).map_err(|_| self.malformed(format!("{what}: {n} is too large")))
            })
            .collect()
    }

    fn reduce(&mut self, callable: Callable, args: &[Value]) -> Result<Value, PickleError> {
        match callable {
            Callable::OrderedDict => {
                if !args.is_empty() {
                    return Err(self.malformed("OrderedDict called with arguments"));
                }
                Ok(self.new_dict())
            }
            Callable::RebuildTensorV2 => {
                if !(6..=7).contains(&args.len()) {
                    return Err(self.malformed(format!(
                        "_rebuild_tensor_v2 takes 6 or 7 arguments, found {}",
                        args.len()
                    )));
                }
                let Value::Storage(storage) = &args[0] else {
                    return Err(self.malformed(format!(
                        "_rebuild_tensor_v2: expected a storage, found {}",
                        args[0].kind()
                    )));
                };
                let offset = self.int_arg(&args[1], "tensor storage offset")?;
                let shape = self.dims_arg(&args[2], "tensor size")?;
                let stride = self.dims_arg(&args[3], "tensor stride")?;
                if shape.len() != stride.len() {
                    return Err(self.malformed(format!(
                        "tensor size {shape:?} and stride {stride:?} differ in rank"
                    )));
                }
                Ok(Value::Tensor(Rc::new(TensorRef {
                    storage: Rc::clone(storage),
                    offset,
                    shape,
                    stride,
                })))
            }
            Callable::RebuildParameter => match args.first() {
                Some(t @ Value::Tensor(_)) if args.len() == 3 => Ok(t.clone()),
                _ => Err(self.malformed("_rebuild_parameter expects (tensor, bool, hooks)")),
            },
            Callable::StorageType(dtype) => Err(self.malformed(format!(
                "the {dtype} storage type can only appear in a persistent id"
            ))),
        }
    }

    fn persistent_load(&self, pid: &Value) -> Result<Value, PickleError> {
        let bad = || self.malformed("persistent id is not ('storage', type, key, location, numel)");
        let Value::Tuple(items) = pid else {
            return Err(bad());
        };
        match &items[..] {
            [Value::Str(tag), Value::Callable(Callable::StorageType(dtype)), key, Value::Str(_), numel]
                if &**tag == "storage" =>
            {
                let key = match key {
                    Value::Str(s) => s.to_string(),
                    Value::Int(i) => i.to_string(),
                    _ => return Err(bad()),
                };
                let numel = self.int_arg(numel, "storage size")?;
                Ok(Value::Storage(Rc::new(StorageRef {
                    key,
                    dtype: *dtype,
                    numel,
                })))
            }
            _ => Err(bad()),
        }
    }

    /// Executes one opcode; returns the result at STOP.
    fn step(&mut self) -> Result<Option<Value>, PickleError> {
        let op = self.u8()?;
        match op {
            0x80 => {
                let version = self.u8()?;
                if version > 5 {
                    return Err(self.malformed(format!("pickle protocol {version} is unknown")));
                }
            }
            0x95 => {
                let len = self.le_u64(8)?;
                let remaining = (self.data.len() - self.pos) as u64;
                if len > remaining {
                    return Err(
                        self.malformed(format!("FRAME of {len} bytes, only {remaining} remain"))
                    );
                }
            }
            b'}' => {
                let v = self.new_dict();
                self.push(v)?;
            }
            b']' => {
                let v = self.new_list();
                self.push(v)?;
            }
            b')' => self.push(Value::Tuple(Rc::from(Vec::new())))?,
            b'(' => {
                if self.marks.len() >= MAX_MARKS {
                    return Err(self.malformed("MARKs nested too deeply"))?;
                }
                self.marks.push(self.stack.len());
            }
            b'X' => {
                let len = self.le_u64(4)?;
                let v = self.string(len)?;
                self.push(v)?;
            }
            0x8c => {
                let len = u64::from(self.u8()?);
                let v = self.string(len)?;
                self.push(v)?;
            }
            0x8d => {
                let len = self.le_u64(8)?;
                let v = self.string(len)?;
                self.push(v)?;
            }
            b'B' => {
                let len = self.le_u64(4)?;
                let v = self.bytes(len)?;
                self.push(v)?;
            }
            b'C' => {
                let len = u64::from(self.u8()?);
                let v = self.bytes(len)?;
                self.push(v)?;
            }
            0x8e => {
                let len = self.le_u64(8)?;
                let v = self.bytes(len)?;
                self.push(v)?;
            }
            b'J' => {
                let v = self.le_u64(4)? as u32 as i32;
                self.push(Value::Int(i64::from(v)))?;
            }
            b'K' => {
                let v = self.u8()?;
                self.push(Value::Int(i64::from(v)))?;
            }
            b'M' => {
                let v = self.le_u64(2)?;
                self.push(Value::Int(v as i64))?;
            }
            0x8a => {
                let len = u64::from(self.u8()?);
                let v = self.long(len)?;
                self.push(v)?;
            }
            0x8b => {
                let len = self.le_u64(4)?;
                let v = self.long(len)?;
                self.push(v)?;
            }
            b'G' => {
                self.take(8)?;
                self.push(Value::Float)?;
            }
            0x88 | 0x89 => self.push(Value::Bool)?,
            b'N' => self.push(Value::None)?,
            0x85..=0x87 => {
                let items = self.pop_n(usize::from(op - 0x84))?;
                self.push(Value::Tuple(Rc::from(items)))?;
            }
            b't' => {
                let items = self.pop_mark()?;
                self.push(Value::Tuple(Rc::from(items)))?;
            }
            b's' => {
                let value = self.pop()?;
                let key = self.pop()?;
                let target = self.top()?.clone();
                self.dict_mut(&target)?.set(key, value);
            }
            b'u' => {
                let items = self.pop_mark()?;
                if items.len() % 2 != 0 {
                    return Err(self.malformed("SETITEMS with an odd number of items"));
                }
                let target = self.top()?.clone();
                let dict = self.dict_mut(&target)?;
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    dict.set(k, v);
                }
            }
            b'a' => {
                let value = self.pop()?;
                let target = self.top()?.clone();
                self.list_mut(&target)?.push(value);
            }
            b'e' => {
                let items = self.pop_mark()?;
                let target = self.top()?.clone();
                self.list_mut(&target)?.extend(items);
            }
            b'q' => {
                let key = u32::from(self.u8()?);
                self.memo_put(key)?;
            }
            b'r' => {
                let key = self.le_u64(4)? as u32;
                self.memo_put(key)?;
            }
            0x94 => {
                let key =
                    u32::try_from(self.memo.len()).map_err(|_| self.malformed("memo is full"))?;
                self.memo_put(key)?;
            }
            b'h' => {
                let key = u32::from(self.u8()?);
                self.memo_get(key)?;
            }
            b'j' => {
                let key = self.le_u64(4)? as u32;
                self.memo_get(key)?;
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.global(&module, &name)?;
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (&module, &name) {
                    (Value::Str(m), Value::Str(n)) => self.global(m, n)?,
                    _ => return Err(self.malformed("STACK_GLOBAL needs two strings")),
                }
            }
            b'R' => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let (Value::Callable(c), Value::Tuple(args)) = (&callable, &args) else {
                    return Err(self.malformed(format!(
                        "REDUCE needs a global and a tuple, found {} and {}",
                        callable.kind(),
                        args.kind()
                    )));
                };
                let v = self.reduce(*c, args)?;
                self.push(v)?;
            }
            b'b' => {
                // `OrderedDict.__setstate__`: torch stores the state dict's `_metadata`
                // attribute this way. Attributes carry no tensors; the state is dropped.
                let state = self.pop()?;
                let target = self.top()?;
                match (target, &state) {
                    (Value::Dict(_), Value::Dict(_) | Value::None) => {}
                    _ => {
                        return Err(self.malformed(format!(
                            "BUILD on a {} with a {} state is not supported",
                            target.kind(),
                            state.kind()
                        )))
                    }
                }
            }
            b'Q' => {
                let pid = self.pop()?;
                let v = self.persistent_load(&pid)?;
                self.push(v)?;
            }
            b'0' => {
                self.pop()?;
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let v = self.top()?.clone();
                self.push(v)?;
            }
            b'.' => {
                let root = self.pop()?;
                return Ok(Some(root));
            }
            _ => {
                return Err(self.error(PickleErrorKind::UnsupportedOpcode {
                    opcode: op,
                    name: opcode_name(op),
                }))
            }
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(data: &[u8]) -> PickleError {
        parse(data).expect_err("should be refused")
    }

    #[test]
    fn builds_dicts_with_shared_memo() {
        // {"a": 1, "b": [True, None, 2.5]} with the dict memoized before its items are set.
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'('];
        p.extend([0x8c, 1, b'a', b'K', 1]);
        p.extend([0x8c, 1, b'b', b']', b'(', 0x88, b'N', b'G']);
        p.extend(2.5f64.to_be_bytes());
        p.extend([b'e', b'u', b'0', b'h', 0, b'.']);
        let pickle = parse(&p).unwrap();
        let items = pickle.dict_items(&pickle.root).unwrap();
        assert_eq!(items.len(), 2);
        assert!(matches!(&items[0], (Value::Str(k), Value::Int(1)) if &**k == "a"));
        assert!(matches!(items[1], (Value::Str(ref k), Value::List(_)) if &**k == "b"));
    }

    #[test]
    fn long1_is_sign_extended() {
        let p = [0x80, 2, 0x8a, 2, 0xfe, 0xff, b'.'];
        assert!(matches!(parse(&p).unwrap().root, Value::Int(-2)));
        let p = [0x8a, 6, 0, 0, 0, 0, 0, 1, b'.'];
        assert!(matches!(parse(&p).unwrap().root, Value::Int(v) if v == 1 << 40));
        let p = [0x8a, 9, 0, 0, 0, 0, 0, 0, 0, 0, 1, b'.'];
        assert!(matches!(err(&p).kind, PickleErrorKind::Malformed(_)));
    }

    #[test]
    fn refuses_os_system() {
        let p = b"\x80\x02cos\nsystem\nq\x00X\x02\x00\x00\x00lsq\x01\x85R.";
        let e = err(p);
        assert_eq!(e.offset, 2);
        assert_eq!(
            e.kind,
            PickleErrorKind::DisallowedGlobal {
                module: "os".into(),
                name: "system".into()
            }
        );
    }

    #[test]
    fn refuses_stack_global_outside_the_allow_list() {
        let p = b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93.";
        assert!(matches!(
            err(p).kind,
            PickleErrorKind::DisallowedGlobal { ref name, .. } if name == "eval"
        ));
    }

    #[test]
    fn refuses_unsupported_opcodes_by_name() {
        for (p, name, offset) in [
            (&b"\x80\x02\x82\x01."[..], "EXT1", 2),
            (&b"(ios\nsystem\n."[..], "INST", 1),
            (&b"\x80\x02(o."[..], "OBJ", 3),
            (&b"\x80\x02\x81."[..], "NEWOBJ", 2),
            (&b"\xff"[..], "an unknown opcode", 0),
        ] {
            let e = err(p);
            assert_eq!(e.offset, offset, "{name}");
            assert!(
                matches!(e.kind, PickleErrorKind::UnsupportedOpcode { name: n, .. } if n == name),
                "{name}: {e:?}"
            );
        }
    }

    #[test]
    fn malformed_streams_are_errors() {
        for p in [
            &b""[..],
            b"\x80\x02",
            b"\x80\x02s.",
            b"\x80\x02X\xff\xff\xff\x7fabc",
            b"\x80\x02h\x05.",
            b"\x80\x02(K\x01\x86.",
            b"\x80\x02K\x01K\x02R.",
            b"\x80\x02\x95\xff\xff\xff\xff\xff\xff\xff\xff.",
            b"\x80\x02t.",
            b"\x80\x02]K\x01s.",
            b"\x80\x02cos",
        ] {
            assert!(
                matches!(err(p).kind, PickleErrorKind::Malformed(_)),
                "{p:?}"
            );
        }
    }

    #[test]
    fn a_flood_of_values_is_refused_at_the_value_limit() {
        // `]` (EMPTY_LIST) is one byte that makes a list: MAX_VALUES + 1 of them.
        let mut p = vec![0x80, 2];
        p.resize(2 + MAX_VALUES + 1, b']');
        let e = err(&p);
        assert_eq!(e.offset, 2 + MAX_VALUES as u64, "{e:?}");
        assert!(
            matches!(&e.kind, PickleErrorKind::Malformed(d) if d.contains("2097152 values")),
            "{e:?}"
        );
        // Memoizing counts too: one value, then BINPUT into ever new slots.
        let mut p = vec![0x80, 2, b'N'];
        for i in 0..MAX_VALUES as u32 {
            p.push(b'r');
            p.extend(i.to_le_bytes());
        }
        assert!(matches!(err(&p).kind, PickleErrorKind::Malformed(_)));
    }

    #[test]
    fn rebuilds_a_tensor_reference() {
        let mut p = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
        p.extend(b"(X\x07\x00\x00\x00storagectorch\nHalfStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x06tQ");
        p.extend(b"K\x01K\x02K\x02\x86K\x02K\x01\x86\x89ccollections\nOrderedDict\n)RtR.");
        let root = parse(&p).unwrap().root;
        let Value::Tensor(t) = root else {
            panic!("not a tensor: {root:?}")
        };
        assert_eq!(t.storage.dtype, DType::F16);
        assert_eq!(t.storage.numel, 6);
        assert_eq!(t.storage.key, "0");
        assert_eq!(
            (t.offset, &t.shape[..], &t.stride[..]),
            (1, &[2, 2][..], &[2, 1][..])
        );
    }
}
