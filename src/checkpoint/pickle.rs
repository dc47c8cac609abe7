//! A pickle reader for `torch.save`'s `data.pkl` that only builds values: it knows the opcodes a
//! saved dict of tensors uses and a short list of globals, and refuses every other by name. No
//! global is ever imported or called; the allow-listed ones become markers that REDUCE, NEWOBJ and
//! BUILD interpret (an OrderedDict, a tensor view of a storage) or inert values (the authors'
//! `config` object, a path), which the reader never looks into.

use std::cell::RefCell;
use std::rc::Rc;

use super::CheckpointError;

/// Bounds on what one pickle may make the reader hold.
pub const MAX_OPS: usize = 10_000_000;
pub const MAX_STACK: usize = 100_000;
pub const MAX_MEMO: usize = 1 << 17;
pub const MAX_STRING: usize = 1 << 20;
pub const MAX_ITEMS: usize = 1_000_000;

/// The element type of a tensor storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    fn from_storage(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => DType::F32,
            "DoubleStorage" => DType::F64,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }
}

/// The globals a checkpoint may name.
#[derive(Debug, Clone, PartialEq)]
pub enum Global {
    OrderedDict,
    RebuildTensorV2,
    Storage(DType),
    /// A class or function whose result is kept as an inert value (never constructed).
    Inert(&'static str),
}

/// Globals whose objects the reader keeps as inert values: the authors' checkpoints pickle their
/// training configuration (`parse_config.ConfigParser`, holding `pathlib` paths) beside the weights.
const INERT: [&str; 3] = ["parse_config.ConfigParser", "pathlib.PosixPath", "pathlib.WindowsPath"];

fn global(module: &str, name: &str) -> Result<Global, CheckpointError> {
    let full = format!("{module}.{name}");
    Ok(match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch", s) if DType::from_storage(s).is_some() => {
            Global::Storage(DType::from_storage(s).unwrap_or(DType::F32))
        }
        _ => match INERT.iter().find(|i| **i == full) {
            Some(i) => Global::Inert(i),
            None => return Err(CheckpointError::Refused(full)),
        },
    })
}

/// A storage named by a persistent id: `archive/data/KEY`, `numel` elements of `dtype`.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub dtype: DType,
    pub key: String,
    pub numel: u64,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a view of a storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: StorageRef,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

pub type Items = Rc<RefCell<Vec<(Value, Value)>>>;
pub type List = Rc<RefCell<Vec<Value>>>;

#[derive(Debug, Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Tuple(Rc<Vec<Value>>),
    List(List),
    Dict(Items),
    Global(Global),
    Storage(StorageRef),
    Tensor(Rc<TensorRef>),
    /// An object of an [`INERT`] global (or a bytes value), never looked into.
    Inert(&'static str),
}

impl Value {
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
            Value::Inert(_) => "object",
        }
    }
}

/// Containers are taken apart iteratively: a pickle may nest tuples millions deep, which a
/// recursive drop would overflow the stack on.
impl Drop for Value {
    fn drop(&mut self) {
        let mut work = Vec::new();
        take_children(self, &mut work);
        while let Some(mut v) = work.pop() {
            take_children(&mut v, &mut work);
        }
    }
}

fn take_children(v: &mut Value, work: &mut Vec<Value>) {
    match v {
        Value::Tuple(rc) => {
            if let Some(vec) = Rc::get_mut(rc) {
                work.append(vec);
            }
        }
        Value::List(rc) => {
            if let Some(cell) = Rc::get_mut(rc) {
                work.append(cell.get_mut());
            }
        }
        Value::Dict(rc) => {
            if let Some(cell) = Rc::get_mut(rc) {
                for (k, x) in cell.get_mut().drain(..) {
                    work.push(k);
                    work.push(x);
                }
            }
        }
        _ => {}
    }
}

enum Slot {
    Mark,
    V(Value),
}

struct Vm<'a> {
    b: &'a [u8],
    at: usize,
    stack: Vec<Slot>,
    memo: Vec<Option<Value>>,
    items: usize,
}

fn bad(offset: usize, msg: impl Into<String>) -> CheckpointError {
    CheckpointError::Pickle { offset, msg: msg.into() }
}

impl<'a> Vm<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], CheckpointError> {
        let end =
            self.at.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| bad(self.at, "truncated"))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, CheckpointError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, CheckpointError> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }

    fn u32(&mut self) -> Result<u32, CheckpointError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }

    fn line(&mut self) -> Result<&'a str, CheckpointError> {
        let rest = &self.b[self.at..];
        let n = rest
            .iter()
            .take(256)
            .position(|&c| c == b'\n')
            .ok_or_else(|| bad(self.at, "GLOBAL name without an end of line"))?;
        let s = self.take(n + 1)?;
        std::str::from_utf8(&s[..n]).map_err(|_| bad(self.at, "GLOBAL name is not UTF-8"))
    }

    fn push(&mut self, v: Value) -> Result<(), CheckpointError> {
        if self.stack.len() >= MAX_STACK {
            return Err(bad(self.at, format!("stack deeper than {MAX_STACK}")));
        }
        self.stack.push(Slot::V(v));
        Ok(())
    }

    fn pop(&mut self) -> Result<Value, CheckpointError> {
        match self.stack.pop() {
            Some(Slot::V(v)) => Ok(v),
            Some(Slot::Mark) => Err(bad(self.at, "a MARK where a value was expected")),
            None => Err(bad(self.at, "stack underflow")),
        }
    }

    fn top(&mut self) -> Result<&mut Value, CheckpointError> {
        match self.stack.last_mut() {
            Some(Slot::V(v)) => Ok(v),
            _ => Err(bad(self.at, "no value on the stack")),
        }
    }

    /// The values above the topmost MARK, which is removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>, CheckpointError> {
        let m = self
            .stack
            .iter()
            .rposition(|s| matches!(s, Slot::Mark))
            .ok_or_else(|| bad(self.at, "no MARK"))?;
        let vals = self.stack.split_off(m + 1);
        self.stack.pop();
        Ok(vals.into_iter().map(|s| if let Slot::V(v) = s { v } else { Value::None }).collect())
    }

    fn count(&mut self, n: usize) -> Result<(), CheckpointError> {
        self.items += n;
        if self.items > MAX_ITEMS {
            return Err(bad(self.at, format!("more than {MAX_ITEMS} container items")));
        }
        Ok(())
    }

    fn memo_put(&mut self, i: usize) -> Result<(), CheckpointError> {
        if i >= MAX_MEMO {
            return Err(bad(self.at, format!("memo index {i} (at most {MAX_MEMO})")));
        }
        let v = self.top()?.clone();
        if self.memo.len() <= i {
            self.memo.resize(i + 1, None);
        }
        self.memo[i] = Some(v);
        Ok(())
    }

    fn memo_get(&mut self, i: usize) -> Result<(), CheckpointError> {
        let v = self
            .memo
            .get(i)
            .cloned()
            .flatten()
            .ok_or_else(|| bad(self.at, format!("memo {i} was never set")))?;
        self.push(v)
    }

    fn string(&mut self, n: usize) -> Result<Value, CheckpointError> {
        if n > MAX_STRING {
            return Err(bad(self.at, format!("a string of {n} bytes (at most {MAX_STRING})")));
        }
        let s = self.take(n)?;
        let s = std::str::from_utf8(s).map_err(|_| bad(self.at, "string is not UTF-8"))?;
        Ok(Value::Str(s.into()))
    }

    fn set_items(&mut self, kv: Vec<Value>) -> Result<(), CheckpointError> {
        if !kv.len().is_multiple_of(2) {
            return Err(bad(self.at, "SETITEMS with an odd number of values"));
        }
        self.count(kv.len() / 2)?;
        let at = self.at;
        let Value::Dict(d) = self.top()? else {
            return Err(bad(at, "SETITEM(S) on a value that is not a dict"));
        };
        let d = d.clone();
        let mut it = kv.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.borrow_mut().push((k, v));
        }
        Ok(())
    }

    fn append(&mut self, vals: Vec<Value>) -> Result<(), CheckpointError> {
        self.count(vals.len())?;
        let at = self.at;
        let Value::List(l) = self.top()? else {
            return Err(bad(at, "APPEND(S) on a value that is not a list"));
        };
        l.borrow_mut().extend(vals);
        Ok(())
    }

    fn reduce(&mut self, f: Value, args: Value) -> Result<Value, CheckpointError> {
        let at = self.at;
        let Value::Tuple(args) = &args else { return Err(bad(at, "REDUCE arguments are not a tuple")) };
        match &f {
            Value::Global(Global::OrderedDict) if args.is_empty() => Ok(Value::Dict(Rc::default())),
            Value::Global(Global::RebuildTensorV2) => rebuild_tensor(args).map_err(|m| bad(at, m)),
            Value::Global(Global::Inert(name)) => Ok(Value::Inert(name)),
            other => Err(bad(at, format!("REDUCE of a {} is not allowed", other.kind()))),
        }
    }

    fn persistent(&mut self, pid: Value) -> Result<Value, CheckpointError> {
        let at = self.at;
        let err = || bad(at, "persistent id is not ('storage', torch.XStorage, key, location, numel)");
        let Value::Tuple(t) = &pid else { return Err(err()) };
        match t.as_slice() {
            [Value::Str(tag), Value::Global(Global::Storage(dtype)), Value::Str(key), Value::Str(_), Value::Int(n)]
                if &**tag == "storage" && *n >= 0 =>
            {
                if key.is_empty() || !key.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_') {
                    return Err(bad(at, format!("storage key {key:?} is not a plain name")));
                }
                Ok(Value::Storage(StorageRef { dtype: *dtype, key: key.to_string(), numel: *n as u64 }))
            }
            _ => Err(err()),
        }
    }

    fn run(&mut self) -> Result<Value, CheckpointError> {
        for _ in 0..MAX_OPS {
            let op_at = self.at;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let p = self.u8()?;
                    if p > 5 {
                        return Err(bad(op_at, format!("pickle protocol {p}")));
                    }
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Slot::Mark),
                b'}' => self.push(Value::Dict(Rc::default()))?,
                b']' => self.push(Value::List(Rc::default()))?,
                b')' => self.push(Value::Tuple(Rc::default()))?,
                b'N' => self.push(Value::None)?,
                0x88 => self.push(Value::Bool(true))?,
                0x89 => self.push(Value::Bool(false))?,
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push(Value::Int(v))?
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.push(Value::Int(v))?
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.push(Value::Int(v))?
                }
                0x8a => {
                    // LONG1: a little-endian two's complement integer of n bytes.
                    let n = self.u8()? as usize;
                    if n > 8 {
                        return Err(bad(op_at, format!("an integer of {n} bytes (at most 8)")));
                    }
                    let s = self.take(n)?;
                    let mut v: i64 = 0;
                    for (i, &c) in s.iter().enumerate() {
                        v |= (c as i64) << (8 * i);
                    }
                    if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.push(Value::Int(v))?
                }
                b'G' => {
                    let s = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(s);
                    self.push(Value::Float(f64::from_be_bytes(a)))?
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.string(n)?;
                    self.push(v)?
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.string(n)?;
                    self.push(v)?
                }
                b'C' => {
                    // SHORT_BINBYTES: kept inert (never looked into).
                    let n = self.u8()? as usize;
                    self.take(n)?;
                    self.push(Value::Inert("bytes"))?
                }
                b'q' => {
                    let i = self.u8()? as usize;
                    self.memo_put(i)?
                }
                b'r' => {
                    let i = self.u32()? as usize;
                    self.memo_put(i)?
                }
                b'h' => {
                    let i = self.u8()? as usize;
                    self.memo_get(i)?
                }
                b'j' => {
                    let i = self.u32()? as usize;
                    self.memo_get(i)?
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = global(module, name)?;
                    self.push(Value::Global(g))?
                }
                b't' => {
                    let v = self.pop_mark()?;
                    self.count(v.len())?;
                    self.push(Value::Tuple(Rc::new(v)))?
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(bad(op_at, "stack underflow"));
                    }
                    let mut v = Vec::with_capacity(n);
                    for _ in 0..n {
                        v.push(self.pop()?);
                    }
                    v.reverse();
                    self.push(Value::Tuple(Rc::new(v)))?
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent(pid)?;
                    self.push(v)?
                }
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let v = self.reduce(f, args)?;
                    self.push(v)?
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    match (&cls, &args) {
                        (Value::Global(Global::Inert(name)), Value::Tuple(_)) => {
                            self.push(Value::Inert(name))?
                        }
                        (Value::Global(Global::OrderedDict), Value::Tuple(a)) if a.is_empty() => {
                            self.push(Value::Dict(Rc::default()))?
                        }
                        (c, _) => return Err(bad(op_at, format!("NEWOBJ of a {} is not allowed", c.kind()))),
                    }
                }
                b'b' => {
                    // BUILD: the state of an inert object or an OrderedDict's attributes
                    // (`_metadata`): nothing the weights need, so it is dropped.
                    let _state = self.pop()?;
                    match self.top()? {
                        Value::Inert(_) | Value::Dict(_) => {}
                        v => return Err(bad(op_at, format!("BUILD on a {}", v.kind()))),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?
                }
                b'u' => {
                    let kv = self.pop_mark()?;
                    self.set_items(kv)?
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?
                }
                b'e' => {
                    let v = self.pop_mark()?;
                    self.append(v)?
                }
                other => {
                    return Err(bad(
                        op_at,
                        format!("opcode 0x{other:02x} is not one a saved state_dict uses"),
                    ));
                }
            }
        }
        Err(bad(self.at, format!("more than {MAX_OPS} operations")))
    }
}

fn ints(v: &Value, what: &str) -> Result<Vec<u64>, String> {
    let Value::Tuple(t) = v else { return Err(format!("tensor {what} is not a tuple")) };
    if t.len() > 8 {
        return Err(format!("tensor {what} has {} dimensions (at most 8)", t.len()));
    }
    t.iter()
        .map(|x| match x {
            Value::Int(i) if *i >= 0 => Ok(*i as u64),
            _ => Err(format!("tensor {what} holds a value that is not a size")),
        })
        .collect()
}

fn rebuild_tensor(args: &[Value]) -> Result<Value, String> {
    if !(6..=7).contains(&args.len()) {
        return Err(format!("_rebuild_tensor_v2 with {} arguments", args.len()));
    }
    let Value::Storage(storage) = &args[0] else {
        return Err("_rebuild_tensor_v2 of something not a storage".into());
    };
    let Value::Int(offset) = args[1] else { return Err("tensor offset is not an int".into()) };
    if offset < 0 {
        return Err("negative tensor offset".into());
    }
    let shape = ints(&args[2], "size")?;
    let stride = ints(&args[3], "stride")?;
    if shape.len() != stride.len() {
        return Err("tensor size and stride differ in length".into());
    }
    Ok(Value::Tensor(Rc::new(TensorRef { storage: storage.clone(), offset: offset as u64, shape, stride })))
}

/// Runs the pickle `b` and returns the value it leaves.
pub fn load(b: &[u8]) -> Result<Value, CheckpointError> {
    Vm { b, at: 0, stack: Vec::new(), memo: Vec::new(), items: 0 }.run()
}
