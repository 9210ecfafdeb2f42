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
    fn resolve(module: &str, name: &str) -> Result<Self, String> {
        let known = match (module, name) {
            ("torch._utils", "_rebuild_tensor_v2") => Some(Self::RebuildTensor),
            ("torch._utils", "_rebuild_parameter") => Some(Self::RebuildParameter),
            ("collections", "OrderedDict") => Some(Self::OrderedDict),
            ("torch", s) => storage_dtype(s).map(Self::Storage),
            _ => None,
        };
        known.ok_or_else(|| {
            format!(
                "the pickle names the global {module}.{name}, which a tensor checkpoint never needs; refused (nothing in the file is executed)"
            )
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

    fn seq(items: Vec<Value>) -> Result<Node<Vec<Value>>, String> {
        let depth = items.iter().map(Value::depth).max().unwrap_or(0) + 1;
        if depth > MAX_DEPTH {
            return Err(format!("containers nested deeper than {MAX_DEPTH}"));
        }
        Ok(Node { depth, items })
    }

    fn tuple(items: Vec<Value>) -> Result<Value, String> {
        Ok(Value::Tuple(Rc::new(Self::seq(items)?)))
    }

    fn as_int(&self, what: &str) -> Result<i64, String> {
        match self {
            Value::Int(i) => Ok(*i),
            Value::Bool(b) => Ok(i64::from(*b)),
            v => Err(format!("{what}: expected an int, found a {}", v.kind())),
        }
    }

    fn as_usizes(&self, what: &str) -> Result<Vec<usize>, String> {
        match self {
            Value::Tuple(t) | Value::List(t) => t
                .items
                .iter()
                .map(|v| {
                    let i = v.as_int(what)?;
                    usize::try_from(i).map_err(|_| format!("{what}: negative entry {i}"))
                })
                .collect(),
            v => Err(format!("{what}: expected a tuple, found a {}", v.kind())),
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
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let code: &'a [u8] = self.code;
        let s = self
            .at
            .checked_add(n)
            .and_then(|end| code.get(self.at..end))
            .ok_or_else(|| format!("the pickle ends inside an opcode at byte {}", self.at))?;
        self.at += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, String> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
    }

    fn pop(&mut self) -> Result<Value, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(format!("stack underflow at byte {}", self.at));
        }
        self.stack
            .pop()
            .ok_or_else(|| format!("stack underflow at byte {}", self.at))
    }

    fn top(&mut self) -> Result<&mut Value, String> {
        let at = self.at;
        self.stack
            .last_mut()
            .ok_or_else(|| format!("stack underflow at byte {at}"))
    }

    /// Everything above the last MARK, the mark removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>, String> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| format!("no MARK before byte {}", self.at))?;
        Ok(self.stack.split_off(m))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    fn string(&mut self, n: usize) -> Result<Value, String> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| "a string is not UTF-8".to_string())?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn line(&mut self) -> Result<&'a str, String> {
        let code: &'a [u8] = self.code;
        let rest = &code[self.at.min(code.len())..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or("a GLOBAL name runs to the end of the pickle")?;
        self.at += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| "a GLOBAL name is not UTF-8".to_string())
    }

    fn memo_get(&self, i: u32) -> Result<Value, String> {
        self.memo
            .get(&i)
            .cloned()
            .ok_or_else(|| format!("memo entry {i} read before it was written"))
    }

    fn memo_put(&mut self, i: u32) -> Result<(), String> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| format!("memoizing an empty stack at byte {}", self.at))?;
        self.memo.insert(i, v);
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), String> {
        if !items.len().is_multiple_of(2) {
            return Err("SETITEMS with an odd number of values".into());
        }
        let Value::Dict(d) = self.top()? else {
            return Err("SETITEM(S) on something that is not a dict".into());
        };
        let d = Rc::make_mut(d);
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.depth = d.depth.max(k.depth().max(v.depth()) + 1);
            if d.depth > MAX_DEPTH {
                return Err(format!("containers nested deeper than {MAX_DEPTH}"));
            }
            d.items.push((k, v));
        }
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), String> {
        let Value::List(l) = self.top()? else {
            return Err("APPEND(S) on something that is not a list".into());
        };
        let l = Rc::make_mut(l);
        for v in items {
            l.depth = l.depth.max(v.depth() + 1);
            if l.depth > MAX_DEPTH {
                return Err(format!("containers nested deeper than {MAX_DEPTH}"));
            }
            l.items.push(v);
        }
        Ok(())
    }

    fn reduce(&mut self) -> Result<(), String> {
        let args = self.pop()?;
        let f = self.pop()?;
        let Value::Tuple(args) = args else {
            return Err(format!("REDUCE with {} arguments", args.kind()));
        };
        let a = &args.items;
        let v = match f {
            Value::Global(Global::OrderedDict) => Value::Dict(Rc::new(Node {
                depth: 1,
                items: Vec::new(),
            })),
            Value::Global(Global::RebuildTensor) => {
                if a.len() < 4 {
                    return Err("_rebuild_tensor_v2 with fewer than 4 arguments".into());
                }
                let Value::Storage(storage) = &a[0] else {
                    return Err(format!(
                        "_rebuild_tensor_v2 over a {}, not a storage",
                        a[0].kind()
                    ));
                };
                let offset = a[1].as_int("tensor offset")?;
                let shape = a[2].as_usizes("tensor size")?;
                let strides = a[3].as_usizes("tensor stride")?;
                if shape.len() != strides.len() {
                    return Err(format!(
                        "a tensor of {} dims with {} strides",
                        shape.len(),
                        strides.len()
                    ));
                }
                Value::Tensor(Rc::new(TensorRef {
                    storage: (**storage).clone(),
                    offset: u64::try_from(offset)
                        .map_err(|_| format!("negative tensor offset {offset}"))?,
                    shape,
                    strides,
                }))
            }
            Value::Global(Global::RebuildParameter) => match a.first() {
                Some(t @ Value::Tensor(_)) => t.clone(),
                _ => return Err("_rebuild_parameter without a tensor".into()),
            },
            other => {
                return Err(format!(
                    "REDUCE calls a {}, which is not callable here",
                    other.kind()
                ))
            }
        };
        self.push(v);
        Ok(())
    }

    fn persistent(&mut self) -> Result<(), String> {
        let pid = self.pop()?;
        let Value::Tuple(t) = &pid else {
            return Err(format!("a persistent id that is a {}", pid.kind()));
        };
        let t = &t.items;
        match (t.first(), t.get(1), t.get(2), t.get(4)) {
            (
                Some(Value::Str(tag)),
                Some(Value::Global(Global::Storage(dtype))),
                Some(Value::Str(key)),
                Some(numel),
            ) if &**tag == "storage" => {
                let numel = numel.as_int("storage size")?;
                self.push(Value::Storage(Rc::new(StorageRef {
                    dtype: dtype.clone(),
                    key: key.to_string(),
                    numel: u64::try_from(numel)
                        .map_err(|_| format!("negative storage size {numel}"))?,
                })));
                Ok(())
            }
            _ => Err(
                "a persistent id that is not ('storage', torch.*Storage, key, location, size)"
                    .into(),
            ),
        }
    }

    fn run(mut self) -> Result<Value, String> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(format!("pickle protocol {proto} (known: up to 5)"));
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
                b')' => self.push(Value::tuple(Vec::new())?),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::tuple(items)?);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(Rc::new(Value::seq(items)?)));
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
                        return Err(format!("stack underflow at byte {}", self.at));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push(Value::tuple(items)?);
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
                    let n = usize::try_from(self.u64()?).map_err(|_| "a huge string")?;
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
                        return Err(format!("an integer of {n} bytes (at most 8 here)"));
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
                    let (Value::Str(m), Value::Str(n)) = (&module, &name) else {
                        return Err("STACK_GLOBAL without two strings".into());
                    };
                    self.push(Value::Global(Global::resolve(m, n)?));
                }
                b'R' => self.reduce()?,
                b'Q' => self.persistent()?,
                b'b' => {
                    // BUILD: an object's state. State dicts carry `_metadata` this way; it holds
                    // no tensor, so it is dropped.
                    let _state = self.pop()?;
                    match self.top()? {
                        Value::Dict(_) | Value::Tensor(_) => {}
                        v => return Err(format!("BUILD on a {}", v.kind())),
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
                    return Err(format!(
                        "pickle opcode 0x{other:02x} at byte {} is not one torch.save writes",
                        self.at - 1
                    ))
                }
            }
        }
    }
}

/// Evaluates a pickle into its value.
pub fn load(code: &[u8]) -> Result<Value, String> {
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
        let e = load(code).unwrap_err();
        assert!(e.contains("os.system") && e.contains("refused"), "{e}");
        // The same through STACK_GLOBAL (protocol 4).
        let code = b"\x80\x04\x8c\x02os\x8c\x06system\x93\x8c\x01x\x85R.";
        let e = load(code).unwrap_err();
        assert!(e.contains("os.system"), "{e}");
        let code = b"\x80\x02cbuiltins\neval\n.";
        assert!(load(code).unwrap_err().contains("builtins.eval"));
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
        assert!(load(b"u.").is_err());
        assert!(load(b"h\x05.").is_err());
        assert!(load(b"\x80\x02\x01.").unwrap_err().contains("0x01"));
    }

    #[test]
    fn deep_nesting_is_refused_and_shared_memo_entries_cost_nothing() {
        let mut deep = b"\x80\x02)".to_vec();
        deep.extend(std::iter::repeat_n(0x85u8, 10_000));
        deep.push(b'.');
        assert!(load(&deep).unwrap_err().contains("nested"));
        // t = (t, t) thirty times: 2^30 leaves, shared.
        let mut wide = b"\x80\x02)q\x00".to_vec();
        for _ in 0..30 {
            wide.extend_from_slice(b"h\x00h\x00\x86q\x00");
        }
        wide.push(b'.');
        assert!(load(&wide).is_ok());
    }
}
