//! The subset of Python's pickle that `torch.save` emits (protocol 2, and the protocol 4/5
//! opcodes newer PyTorch versions may use), evaluated without executing anything.
//!
//! A pickle is a program for a stack machine whose `GLOBAL` opcode imports any Python callable
//! and `REDUCE` calls it: a file can run `os.system`. Here `GLOBAL` resolves only the names that
//! `torch.save` of tensors and state dicts writes ([`Global`]); any other name refuses the file,
//! naming it. `REDUCE` then applies one of those few in Rust. Containers are reference-counted, so
//! a memo entry fetched many times costs nothing; nesting deeper than [`MAX_DEPTH`] is refused
//! (so that neither evaluation nor dropping the result can overflow the stack).

use crate::weights::Dtype;
use std::rc::Rc;

/// Nesting limit of containers (state dicts nest 2-4 deep).
pub const MAX_DEPTH: u32 = 200;

/// Evaluating a pickle failed. The variants of a malformed pickle name the byte offset the
/// machine had reached (`at`) and, where one applies, the opcode, callable or field and what was
/// found there; a refused global names itself.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PickleError {
    /// The pickle ends inside an opcode or its argument.
    #[error("the pickle ends inside an opcode at byte {at}")]
    Truncated { at: usize },
    /// An opcode that `torch.save` never writes.
    #[error("pickle opcode 0x{opcode:02x} at byte {at} is not one torch.save writes")]
    UnknownOpcode { opcode: u8, at: usize },
    /// A `PROTO` above 5, the newest protocol this reader knows.
    #[error("pickle protocol {protocol} (known: up to 5)")]
    UnsupportedProtocol { protocol: u8 },
    /// A `GLOBAL` or `STACK_GLOBAL` naming a callable that is not one of [`Global`]'s.
    #[error("the pickle names the global {module}.{name}, which a tensor checkpoint never needs; refused (nothing in the file is executed)")]
    UnsupportedGlobal { module: String, name: String },
    /// An opcode pops more values than the stack holds above its last `MARK`.
    #[error("stack underflow at byte {at}")]
    StackUnderflow { at: usize },
    /// An opcode that closes a `MARK` when there is none.
    #[error("no MARK before byte {at}")]
    NoMark { at: usize },
    /// A memo entry fetched before any `PUT` wrote it.
    #[error("memo entry {index} read before it was written (at byte {at})")]
    MemoUnset { index: u32, at: usize },
    /// A `PUT` or `MEMOIZE` with nothing on the stack to store.
    #[error("memoizing an empty stack at byte {at}")]
    MemoEmptyStack { at: usize },
    /// Containers nested deeper than [`MAX_DEPTH`].
    #[error("containers nested deeper than {MAX_DEPTH} at byte {at}")]
    TooDeep { at: usize },
    /// A value of the wrong type: `what` (an opcode's operand or a callable's argument)
    /// expected `expected` and found a value of type `found`.
    #[error("{what} at byte {at}: expected {expected}, found a {found}")]
    TypeMismatch {
        what: &'static str,
        expected: &'static str,
        found: &'static str,
        at: usize,
    },
    /// An integer field (`what`: a tensor's size or stride, an offset, a storage size) is
    /// negative.
    #[error("negative {what} {value} at byte {at}")]
    Negative {
        what: &'static str,
        value: i64,
        at: usize,
    },
    /// A callable of [`Global`] given fewer arguments than it takes.
    #[error("{callable} with {found} arguments, fewer than {expected} (at byte {at})")]
    TooFewArguments {
        callable: &'static str,
        expected: usize,
        found: usize,
        at: usize,
    },
    /// `REDUCE` applied to a value that is not one of [`Global`]'s callables.
    #[error("REDUCE at byte {at} calls a {found}, which is not callable here")]
    NotCallable { found: &'static str, at: usize },
    /// `_rebuild_tensor_v2` given a shape and strides of different lengths.
    #[error("a tensor of {dims} dims with {strides} strides (at byte {at})")]
    StrideCount {
        dims: usize,
        strides: usize,
        at: usize,
    },
    /// A persistent id that is not `('storage', torch.*Storage, key, location, size)`.
    #[error(
        "a persistent id at byte {at} that is not ('storage', torch.*Storage, key, location, size)"
    )]
    PersistentId { at: usize },
    /// `SETITEMS` (or a `DICT`) with a key and no value.
    #[error("SETITEMS with an odd number of values ({count}, at byte {at})")]
    OddSetItems { count: usize, at: usize },
    /// A `LONG1` integer wider than 8 bytes.
    #[error("an integer of {bytes} bytes at byte {at} (at most 8 here)")]
    LongInteger { bytes: usize, at: usize },
    /// A string whose length does not fit this machine's `usize`.
    #[error("a string of {len} bytes at byte {at}, more than this machine addresses")]
    HugeString { len: u64, at: usize },
    /// A string (`what`: a string value or a `GLOBAL` name) that is not UTF-8.
    #[error("{what} at byte {at} is not UTF-8")]
    NotUtf8 { what: &'static str, at: usize },
    /// A `GLOBAL` name without its closing newline.
    #[error("a GLOBAL name at byte {at} runs to the end of the pickle")]
    UnterminatedGlobal { at: usize },
}

/// The element type of a torch storage type's name (`FloatStorage` etc.).
fn storage_dtype(name: &str) -> Option<Dtype> {
    Some(match name {
        "DoubleStorage" => Dtype::F64,
        "FloatStorage" => Dtype::F32,
        "HalfStorage" => Dtype::F16,
        "BFloat16Storage" => Dtype::BF16,
        "LongStorage" => Dtype::I64,
        "IntStorage" => Dtype::I32,
        "ShortStorage" => Dtype::I16,
        "CharStorage" => Dtype::I8,
        "ByteStorage" => Dtype::U8,
        "BoolStorage" => Dtype::Bool,
        _ => return None,
    })
}

/// The callables a torch pickle may name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Global {
    /// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks[, metadata])`.
    RebuildTensor,
    /// `torch._utils._rebuild_parameter(tensor, requires_grad, hooks)`: an `nn.Parameter`.
    RebuildParameter,
    /// `collections.OrderedDict()`: state dicts.
    OrderedDict,
    /// `torch.FloatStorage` etc., named inside a persistent id.
    Storage(Dtype),
}

impl Global {
    fn resolve(module: &str, name: &str) -> Result<Self, PickleError> {
        let known = match (module, name) {
            ("torch._utils", "_rebuild_tensor_v2") => Some(Self::RebuildTensor),
            ("torch._utils", "_rebuild_parameter") => Some(Self::RebuildParameter),
            ("collections", "OrderedDict") => Some(Self::OrderedDict),
            ("torch", s) => storage_dtype(s).map(Self::Storage),
            _ => None,
        };
        known.ok_or_else(|| PickleError::UnsupportedGlobal {
            module: module.to_string(),
            name: name.to_string(),
        })
    }
}

/// A storage named by a persistent id: `('storage', type, key, location, numel)`.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub dtype: Dtype,
    /// The archive entry `<prefix>/data/<key>`.
    pub key: String,
    pub numel: u64,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a view into a storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: StorageRef,
    /// In elements.
    pub offset: u64,
    pub shape: Vec<usize>,
    /// In elements.
    pub strides: Vec<usize>,
}

/// A container with its nesting depth (leaves are 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Node<T> {
    pub depth: u32,
    pub items: T,
}

/// A value on the machine's stack.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Rc<Node<Vec<Value>>>),
    List(Rc<Node<Vec<Value>>>),
    Dict(Rc<Node<Vec<(Value, Value)>>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    fn depth(&self) -> u32 {
        match self {
            Value::Tuple(n) | Value::List(n) => n.depth,
            Value::Dict(n) => n.depth,
            _ => 0,
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }

    /// The [`PickleError::TypeMismatch`] of this value where `what` expected `expected`.
    fn mismatch(&self, what: &'static str, expected: &'static str, at: usize) -> PickleError {
        PickleError::TypeMismatch {
            what,
            expected,
            found: self.kind(),
            at,
        }
    }

    fn as_int(&self, what: &'static str, at: usize) -> Result<i64, PickleError> {
        match self {
            Value::Int(i) => Ok(*i),
            Value::Bool(b) => Ok(i64::from(*b)),
            v => Err(v.mismatch(what, "an int", at)),
        }
    }

    /// A non-negative int `what`.
    fn as_u64(&self, what: &'static str, at: usize) -> Result<u64, PickleError> {
        let value = self.as_int(what, at)?;
        u64::try_from(value).map_err(|_| PickleError::Negative { what, value, at })
    }

    fn as_usizes(&self, what: &'static str, at: usize) -> Result<Vec<usize>, PickleError> {
        match self {
            Value::Tuple(t) | Value::List(t) => t
                .items
                .iter()
                .map(|v| {
                    let value = v.as_int(what, at)?;
                    usize::try_from(value).map_err(|_| PickleError::Negative { what, value, at })
                })
                .collect(),
            v => Err(v.mismatch(what, "a tuple", at)),
        }
    }
}

struct Machine<'a> {
    code: &'a [u8],
    at: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: std::collections::HashMap<u32, Value>,
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let code: &'a [u8] = self.code;
        let s = self
            .at
            .checked_add(n)
            .and_then(|end| code.get(self.at..end))
            .ok_or(PickleError::Truncated { at: self.at })?;
        self.at += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        let underflow = PickleError::StackUnderflow { at: self.at };
        if self.stack.len() <= floor {
            return Err(underflow);
        }
        self.stack.pop().ok_or(underflow)
    }

    fn top(&mut self) -> Result<&mut Value, PickleError> {
        let at = self.at;
        self.stack
            .last_mut()
            .ok_or(PickleError::StackUnderflow { at })
    }

    /// Everything above the last MARK, the mark removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let m = self
            .marks
            .pop()
            .ok_or(PickleError::NoMark { at: self.at })?;
        Ok(self.stack.split_off(m))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    /// A sequence node of `items`, one deeper than the deepest of them.
    fn seq(&self, items: Vec<Value>) -> Result<Node<Vec<Value>>, PickleError> {
        let depth = items.iter().map(Value::depth).max().unwrap_or(0) + 1;
        if depth > MAX_DEPTH {
            return Err(PickleError::TooDeep { at: self.at });
        }
        Ok(Node { depth, items })
    }

    fn tuple(&self, items: Vec<Value>) -> Result<Value, PickleError> {
        Ok(Value::Tuple(Rc::new(self.seq(items)?)))
    }

    fn string(&mut self, n: usize) -> Result<Value, PickleError> {
        let at = self.at;
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| PickleError::NotUtf8 {
            what: "a string",
            at,
        })?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let code: &'a [u8] = self.code;
        let at = self.at;
        let rest = &code[at.min(code.len())..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or(PickleError::UnterminatedGlobal { at })?;
        self.at += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| PickleError::NotUtf8 {
            what: "a GLOBAL name",
            at,
        })
    }

    fn memo_get(&self, i: u32) -> Result<Value, PickleError> {
        self.memo.get(&i).cloned().ok_or(PickleError::MemoUnset {
            index: i,
            at: self.at,
        })
    }

    fn memo_put(&mut self, i: u32) -> Result<(), PickleError> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or(PickleError::MemoEmptyStack { at: self.at })?;
        self.memo.insert(i, v);
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        let at = self.at;
        if !items.len().is_multiple_of(2) {
            return Err(PickleError::OddSetItems {
                count: items.len(),
                at,
            });
        }
        let d = match self.top()? {
            Value::Dict(d) => d,
            v => return Err(v.mismatch("SETITEM(S)", "a dict", at)),
        };
        let d = Rc::make_mut(d);
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.depth = d.depth.max(k.depth().max(v.depth()) + 1);
            if d.depth > MAX_DEPTH {
                return Err(PickleError::TooDeep { at });
            }
            d.items.push((k, v));
        }
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        let at = self.at;
        let l = match self.top()? {
            Value::List(l) => l,
            v => return Err(v.mismatch("APPEND(S)", "a list", at)),
        };
        let l = Rc::make_mut(l);
        for v in items {
            l.depth = l.depth.max(v.depth() + 1);
            if l.depth > MAX_DEPTH {
                return Err(PickleError::TooDeep { at });
            }
            l.items.push(v);
        }
        Ok(())
    }

    fn reduce(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let f = self.pop()?;
        let at = self.at;
        let Value::Tuple(args) = args else {
            return Err(args.mismatch("REDUCE's arguments", "a tuple", at));
        };
        let a = &args.items;
        let v = match f {
            Value::Global(Global::OrderedDict) => Value::Dict(Rc::new(Node {
                depth: 1,
                items: Vec::new(),
            })),
            Value::Global(Global::RebuildTensor) => {
                if a.len() < 4 {
                    return Err(PickleError::TooFewArguments {
                        callable: "_rebuild_tensor_v2",
                        expected: 4,
                        found: a.len(),
                        at,
                    });
                }
                let Value::Storage(storage) = &a[0] else {
                    return Err(a[0].mismatch("_rebuild_tensor_v2's storage", "a storage", at));
                };
                let offset = a[1].as_u64("tensor offset", at)?;
                let shape = a[2].as_usizes("tensor size", at)?;
                let strides = a[3].as_usizes("tensor stride", at)?;
                if shape.len() != strides.len() {
                    return Err(PickleError::StrideCount {
                        dims: shape.len(),
                        strides: strides.len(),
                        at,
                    });
                }
                Value::Tensor(Rc::new(TensorRef {
                    storage: (**storage).clone(),
                    offset,
                    shape,
                    strides,
                }))
            }
            Value::Global(Global::RebuildParameter) => match a.first() {
                Some(t @ Value::Tensor(_)) => t.clone(),
                Some(v) => return Err(v.mismatch("_rebuild_parameter's tensor", "a tensor", at)),
                None => {
                    return Err(PickleError::TooFewArguments {
                        callable: "_rebuild_parameter",
                        expected: 1,
                        found: 0,
                        at,
                    })
                }
            },
            other => {
                return Err(PickleError::NotCallable {
                    found: other.kind(),
                    at,
                })
            }
        };
        self.push(v);
        Ok(())
    }

    fn persistent(&mut self) -> Result<(), PickleError> {
        let pid = self.pop()?;
        let at = self.at;
        let Value::Tuple(t) = &pid else {
            return Err(pid.mismatch("a persistent id", "a tuple", at));
        };
        let t = &t.items;
        match (t.first(), t.get(1), t.get(2), t.get(4)) {
            (
                Some(Value::Str(tag)),
                Some(Value::Global(Global::Storage(dtype))),
                Some(Value::Str(key)),
                Some(numel),
            ) if &**tag == "storage" => {
                let numel = numel.as_u64("storage size", at)?;
                self.push(Value::Storage(Rc::new(StorageRef {
                    dtype: dtype.clone(),
                    key: key.to_string(),
                    numel,
                })));
                Ok(())
            }
            _ => Err(PickleError::PersistentId { at }),
        }
    }

    fn run(mut self) -> Result<Value, PickleError> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(PickleError::UnsupportedProtocol { protocol: proto });
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint
                }
                b'.' => {
                    let v = self.pop()?;
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'}' => self.push(Value::Dict(Rc::new(Node {
                    depth: 1,
                    items: Vec::new(),
                }))),
                b']' => self.push(Value::List(Rc::new(Node {
                    depth: 1,
                    items: Vec::new(),
                }))),
                b')' => {
                    let empty = self.tuple(Vec::new())?;
                    self.push(empty);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let t = self.tuple(items)?;
                    self.push(t);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let l = self.seq(items)?;
                    self.push(Value::List(Rc::new(l)));
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Dict(Rc::new(Node {
                        depth: 1,
                        items: Vec::new(),
                    })));
                    self.set_items(items)?;
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let floor = self.marks.last().copied().unwrap_or(0);
                    if self.stack.len() < floor + n {
                        return Err(PickleError::StackUnderflow { at: self.at });
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    let t = self.tuple(items)?;
                    self.push(t);
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.string(n)?;
                    self.push(v);
                }
                0x8c => {
                    let n = usize::from(self.u8()?);
                    let v = self.string(n)?;
                    self.push(v);
                }
                0x8d => {
                    let at = self.at;
                    let len = self.u64()?;
                    let n =
                        usize::try_from(len).map_err(|_| PickleError::HugeString { len, at })?;
                    let v = self.string(n)?;
                    self.push(v);
                }
                b'U' | b'C' => {
                    let n = usize::from(self.u8()?);
                    let b = self.take(n)?;
                    self.push(Value::Bytes(Rc::from(b)));
                }
                b'T' | b'B' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?;
                    self.push(Value::Bytes(Rc::from(b)));
                }
                b'J' => {
                    let b = self.take(4)?;
                    self.push(Value::Int(i64::from(i32::from_le_bytes([
                        b[0], b[1], b[2], b[3],
                    ]))));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)));
                }
                b'M' => {
                    let b = self.take(2)?;
                    self.push(Value::Int(i64::from(u16::from_le_bytes([b[0], b[1]]))));
                }
                0x8a => {
                    let n = usize::from(self.u8()?);
                    let b = self.take(n)?;
                    if n > 8 {
                        return Err(PickleError::LongInteger {
                            bytes: n,
                            at: self.at,
                        });
                    }
                    let mut v: i64 = 0;
                    for (i, &x) in b.iter().enumerate() {
                        v |= i64::from(x) << (8 * i);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n); // sign
                    }
                    self.push(Value::Int(v));
                }
                b'G' => {
                    let b = self.take(8)?;
                    self.push(Value::Float(f64::from_be_bytes(
                        b.try_into().unwrap_or([0; 8]),
                    )));
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'q' => {
                    let i = u32::from(self.u8()?);
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = u32::from(self.u8()?);
                    let v = self.memo_get(i)?;
                    self.push(v);
                }
                b'j' => {
                    let i = self.u32()?;
                    let v = self.memo_get(i)?;
                    self.push(v);
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global(Global::resolve(module, name)?));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (m, n) = match (&module, &name) {
                        (Value::Str(m), Value::Str(n)) => (m, n),
                        (Value::Str(_), other) | (other, _) => {
                            return Err(other.mismatch(
                                "STACK_GLOBAL's module and name",
                                "a str",
                                self.at,
                            ))
                        }
                    };
                    self.push(Value::Global(Global::resolve(m, n)?));
                }
                b'R' => self.reduce()?,
                b'Q' => self.persistent()?,
                b'b' => {
                    // BUILD: an object's state. State dicts carry `_metadata` this way; it holds
                    // no tensor, so it is dropped.
                    let _state = self.pop()?;
                    let at = self.at;
                    match self.top()? {
                        Value::Dict(_) | Value::Tensor(_) => {}
                        v => return Err(v.mismatch("BUILD", "a dict or a tensor", at)),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b'0' => {
                    self.pop()?;
                }
                b'2' => {
                    let v = self.pop()?;
                    self.push(v.clone());
                    self.push(v);
                }
                other => {
                    return Err(PickleError::UnknownOpcode {
                        opcode: other,
                        at: self.at - 1,
                    })
                }
            }
        }
    }
}

/// Evaluates a pickle into its value.
pub fn load(code: &[u8]) -> Result<Value, PickleError> {
    Machine {
        code,
        at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: Default::default(),
    }
    .run()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pickle_that_names_os_system_is_refused_with_its_name() {
        // pickle.dumps of an object whose __reduce__ is (os.system, ("echo pwned",)), protocol 2.
        let code = b"\x80\x02cos\nsystem\nq\x00X\x0a\x00\x00\x00echo pwnedq\x01\x85q\x02Rq\x03.";
        let os_system = PickleError::UnsupportedGlobal {
            module: "os".into(),
            name: "system".into(),
        };
        let e = load(code).unwrap_err();
        assert_eq!(e, os_system);
        let e = e.to_string();
        assert!(e.contains("os.system") && e.contains("refused"), "{e}");
        // The same through STACK_GLOBAL (protocol 4).
        let code = b"\x80\x04\x8c\x02os\x8c\x06system\x93\x8c\x01x\x85R.";
        assert_eq!(load(code).unwrap_err(), os_system);
        let code = b"\x80\x02cbuiltins\neval\n.";
        assert!(load(code)
            .unwrap_err()
            .to_string()
            .contains("builtins.eval"));
    }

    #[test]
    fn truncated_and_malformed_pickles_are_errors_not_panics() {
        let good = b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x05X\x01\x00\x00\x00b\x8a\x02\xff\x7fu.";
        let v = load(good).unwrap();
        let Value::Dict(d) = v else { panic!() };
        assert_eq!(d.items[0].1, Value::Int(5));
        assert_eq!(d.items[1].1, Value::Int(0x7fff));
        for cut in 0..good.len() {
            assert!(load(&good[..cut]).is_err(), "cut at {cut}");
        }
        assert_eq!(load(b"u."), Err(PickleError::NoMark { at: 1 }));
        assert_eq!(
            load(b"h\x05."),
            Err(PickleError::MemoUnset { index: 5, at: 2 })
        );
        let e = load(b"\x80\x02\x01.").unwrap_err();
        assert_eq!(e, PickleError::UnknownOpcode { opcode: 1, at: 2 });
        assert!(e.to_string().contains("0x01"), "{e}");
        assert_eq!(load(b"\x80\x02"), Err(PickleError::Truncated { at: 2 }));
        assert_eq!(
            load(b"\x80\x02K\x01K\x02s."),
            Err(PickleError::StackUnderflow { at: 7 })
        );
        assert_eq!(
            load(b"\x80\x02]K\x01K\x02s."),
            Err(PickleError::TypeMismatch {
                what: "SETITEM(S)",
                expected: "a dict",
                found: "list",
                at: 8,
            })
        );
    }

    #[test]
    fn deep_nesting_is_refused_and_shared_memo_entries_cost_nothing() {
        let mut deep = b"\x80\x02)".to_vec();
        deep.extend(std::iter::repeat_n(0x85u8, 10_000));
        deep.push(b'.');
        let e = load(&deep).unwrap_err();
        assert!(matches!(e, PickleError::TooDeep { .. }), "{e}");
        assert!(e.to_string().contains("nested"), "{e}");
        // t = (t, t) thirty times: 2^30 leaves, shared.
        let mut wide = b"\x80\x02)q\x00".to_vec();
        for _ in 0..30 {
            wide.extend_from_slice(b"h\x00h\x00\x86q\x00");
        }
        wide.push(b'.');
        assert!(load(&wide).is_ok());
    }
}
