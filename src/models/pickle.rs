//! A safe reader of Python pickles: it turns the opcodes into a tree of plain data and never
//! runs anything. A class or function the pickle names (`GLOBAL`) stays a name; calling it
//! (`REDUCE`, `NEWOBJ`) gives an [`Object`] holding the name and its arguments, and `BUILD`
//! stores the object's state in it. Only Python's own dict classes (`collections.OrderedDict`,
//! `collections.defaultdict`) are read as dicts, since the pickle fills them with `SETITEMS`.
//! An unknown class is data, never code.
//!
//! It reads protocols 0 to 5 (PyTorch writes protocol 2), except the opcodes that need the
//! writer's registry or out-of-band buffers (`EXT*`, `INST`, `OBJ`, `NEXT_BUFFER`,
//! `READONLY_BUFFER`), which are errors naming the opcode and its byte offset. Mutable
//! containers are shared, as in Python: an object taken from the memo twice is one object.

use std::cell::RefCell;
use std::fmt;
use std::rc::Rc;

/// A class or function named by the pickle (`module.name`); never imported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Global {
    /// The module, e.g. `torch.nn.modules.linear` or `__main__`.
    pub module: String,
    /// The name in the module, e.g. `Linear`.
    pub name: String,
}

impl Global {
    /// Whether this is `module.name`.
    pub fn is(&self, module: &str, name: &str) -> bool {
        self.module == module && self.name == name
    }
}

impl fmt::Display for Global {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.module, self.name)
    }
}

/// A call the pickle asks for, recorded rather than made: the callable, its arguments and
/// the state `BUILD` gave the result.
#[derive(Debug)]
pub struct Object {
    /// The class or function called.
    pub class: Global,
    /// Its arguments (a tuple, as pickled).
    pub args: Value,
    /// The state set by `BUILD` (a module's `__dict__`), if any.
    pub state: Option<Value>,
    /// Items appended to it (`APPEND`, `APPENDS`), for list-like classes.
    pub items: Vec<Value>,
    /// Entries set on it (`SETITEM`, `SETITEMS`), for dict-like classes.
    pub entries: Vec<(Value, Value)>,
}

/// One value of the data tree.
#[derive(Debug, Clone)]
pub enum Value {
    /// `None`.
    None,
    /// `True` or `False`.
    Bool(bool),
    /// An integer that fits 64 bits.
    Int(i64),
    /// A float.
    Float(f64),
    /// A text string.
    Str(Rc<str>),
    /// A byte string (and Python 2 `str` read as bytes).
    Bytes(Rc<[u8]>),
    /// A tuple.
    Tuple(Rc<Vec<Value>>),
    /// A list (or a set, read as the list of its items).
    List(Rc<RefCell<Vec<Value>>>),
    /// A dict, its entries in insertion order.
    Dict(Rc<RefCell<Vec<(Value, Value)>>>),
    /// A class or function named by the pickle.
    Global(Rc<Global>),
    /// The recorded result of calling a global.
    Object(Rc<RefCell<Object>>),
    /// A persistent id (`PERSID`, `BINPERSID`): a reference to data kept outside the pickle.
    Persistent(Rc<Value>),
}

impl Value {
    /// The text of a `Str`.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer of an `Int`.
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            _ => None,
        }
    }

    /// The items of a tuple or list, cloned (values share their containers).
    pub fn items(&self) -> Option<Vec<Value>> {
        match self {
            Value::Tuple(t) => Some(t.as_ref().clone()),
            Value::List(l) => Some(l.borrow().clone()),
            _ => None,
        }
    }

    /// The entries of a dict, cloned.
    pub fn entries(&self) -> Option<Vec<(Value, Value)>> {
        match self {
            Value::Dict(d) => Some(d.borrow().clone()),
            _ => None,
        }
    }

    /// The value under the string key `key` of a dict.
    pub fn get(&self, key: &str) -> Option<Value> {
        match self {
            Value::Dict(d) => d.borrow().iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v.clone()),
            _ => None,
        }
    }

    /// What the value is, for messages: `a dict`, `an object of class torch.nn.Linear`, ...
    pub fn describe(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(b) => format!("the bool {b}"),
            Value::Int(i) => format!("the int {i}"),
            Value::Float(x) => format!("the float {x}"),
            Value::Str(s) => format!("the string {:?}", truncate(s, 40)),
            Value::Bytes(b) => format!("{} bytes", b.len()),
            Value::Tuple(t) => format!("a tuple of {}", t.len()),
            Value::List(l) => format!("a list of {}", l.borrow().len()),
            Value::Dict(d) => format!("a dict of {}", d.borrow().len()),
            Value::Global(g) => format!("the name {g}"),
            Value::Object(o) => format!("an object of class {}", o.borrow().class),
            Value::Persistent(_) => "a persistent id".into(),
        }
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n).collect::<String>() + "…"
    }
}

/// Why a pickle could not be read: what went wrong, at which byte.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickleError {
    /// Byte offset of the opcode being read.
    pub offset: usize,
    /// What went wrong.
    pub message: String,
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "pickle opcode at byte {}: {}", self.offset, self.message)
    }
}

impl std::error::Error for PickleError {}

/// A value on the stack, or the `MARK` that opens a group.
enum Slot {
    Mark,
    Value(Value),
}

/// The interpreter's state while it reads one pickle.
struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    op_at: usize,
    stack: Vec<Slot>,
    memo: std::collections::HashMap<u64, Value>,
}

type Res<T> = std::result::Result<T, String>;

/// Reads the pickle in `data` (up to its `STOP`) into a data tree.
pub fn read(data: &[u8]) -> Result<Value, PickleError> {
    let mut m = Machine { data, pos: 0, op_at: 0, stack: Vec::new(), memo: Default::default() };
    loop {
        m.op_at = m.pos;
        match m.step() {
            Ok(true) => break,
            Ok(false) => {}
            Err(message) => return Err(PickleError { offset: m.op_at, message }),
        }
    }
    let at = m.op_at;
    let err = |message: &str| PickleError { offset: at, message: message.into() };
    match m.stack.pop() {
        Some(Slot::Value(v)) if m.stack.is_empty() => Ok(v),
        Some(Slot::Value(_)) => Err(err("STOP with more than one value on the stack")),
        _ => Err(err("STOP with no value on the stack")),
    }
}

impl Machine<'_> {
    fn take(&mut self, n: usize) -> Res<&[u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or_else(|| {
            format!("the pickle ends {} bytes early (truncated?)", n - (self.data.len() - self.pos).min(n))
        })?;
        let out = &self.data[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn u8(&mut self) -> Res<u8> {
        Ok(self.take(1)?[0])
    }

    fn uint(&mut self, n: usize) -> Res<u64> {
        Ok(self.take(n)?.iter().rev().fold(0u64, |acc, &b| (acc << 8) | b as u64))
    }

    fn line(&mut self) -> Res<String> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n').ok_or("a text argument without its line end (truncated?)")?;
        let text = String::from_utf8(rest[..end].to_vec()).map_err(|_| "a text argument that is not UTF-8")?;
        self.pos += end + 1;
        Ok(text.trim_end_matches('\r').to_string())
    }

    fn len_arg(&mut self, n: usize) -> Res<usize> {
        let len = self.uint(n)?;
        usize::try_from(len)
            .ok()
            .filter(|&l| l <= self.data.len() - self.pos)
            .ok_or_else(|| format!("a length of {len} bytes past the end of the pickle (truncated?)"))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(Slot::Value(v));
    }

    fn pop(&mut self) -> Res<Value> {
        match self.stack.pop() {
            Some(Slot::Value(v)) => Ok(v),
            Some(Slot::Mark) => Err("a MARK where a value was expected".into()),
            None => Err("the stack is empty".into()),
        }
    }

    fn top(&mut self) -> Res<&Value> {
        match self.stack.last() {
            Some(Slot::Value(v)) => Ok(v),
            _ => Err("no value on the stack".into()),
        }
    }

    fn pop_mark(&mut self) -> Res<Vec<Value>> {
        let at = self.stack.iter().rposition(|s| matches!(s, Slot::Mark)).ok_or("no MARK on the stack")?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items
            .into_iter()
            .map(|s| match s {
                Slot::Value(v) => v,
                Slot::Mark => unreachable!("the last MARK was found"),
            })
            .collect())
    }

    fn memo_put(&mut self, key: u64) -> Res<()> {
        let v = self.top()?.clone();
        self.memo.insert(key, v);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Res<()> {
        let v = self.memo.get(&key).cloned().ok_or_else(|| format!("memo entry {key} was never stored"))?;
        self.push(v);
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Res<()> {
        match self.top()? {
            Value::List(l) => l.borrow_mut().extend(items),
            Value::Object(o) => o.borrow_mut().items.extend(items),
            other => return Err(format!("APPEND to {}", other.describe())),
        }
        Ok(())
    }

    fn set_items(&mut self, flat: Vec<Value>) -> Res<()> {
        if !flat.len().is_multiple_of(2) {
            return Err("SETITEMS with an odd number of values".into());
        }
        let mut pairs = Vec::with_capacity(flat.len() / 2);
        let mut it = flat.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            pairs.push((k, v));
        }
        match self.top()? {
            Value::Dict(d) => d.borrow_mut().extend(pairs),
            Value::Object(o) => o.borrow_mut().entries.extend(pairs),
            other => return Err(format!("SETITEM on {}", other.describe())),
        }
        Ok(())
    }

    /// The result of calling `callable` with `args`: a dict for Python's dict classes, a
    /// recorded [`Object`] otherwise.
    fn call(&mut self, callable: Value, args: Value) -> Res<Value> {
        let Value::Global(class) = callable else {
            return Err(format!("a call of {}, not of a named class or function", callable.describe()));
        };
        let dict_class = class.module == "collections" && (class.name == "OrderedDict" || class.name == "defaultdict");
        if dict_class {
            let mut entries = Vec::new();
            // OrderedDict(iterable of pairs); defaultdict(factory) starts empty.
            if class.name == "OrderedDict" {
                if let Some(first) = args.items().and_then(|a| a.into_iter().next()) {
                    for pair in first.items().ok_or("OrderedDict of something that is not a list")? {
                        let kv =
                            pair.items().filter(|kv| kv.len() == 2).ok_or("OrderedDict item that is not a pair")?;
                        entries.push((kv[0].clone(), kv[1].clone()));
                    }
                }
            }
            return Ok(Value::Dict(Rc::new(RefCell::new(entries))));
        }
        let object = Object { class: (*class).clone(), args, state: None, items: Vec::new(), entries: Vec::new() };
        Ok(Value::Object(Rc::new(RefCell::new(object))))
    }

    fn build(&mut self) -> Res<()> {
        let state = self.pop()?;
        match self.top()? {
            Value::Object(o) => {
                let mut o = o.borrow_mut();
                o.state = Some(match (o.state.take(), state) {
                    (Some(Value::Dict(old)), Value::Dict(new)) => {
                        old.borrow_mut().extend(new.borrow().iter().cloned());
                        Value::Dict(old)
                    }
                    (_, state) => state,
                });
            }
            // An OrderedDict's attributes (a state_dict's `_metadata`): not data we need.
            Value::Dict(_) => {}
            other => return Err(format!("BUILD on {}", other.describe())),
        }
        Ok(())
    }

    fn global(&mut self, module: String, name: String) {
        self.push(Value::Global(Rc::new(Global { module, name })));
    }

    fn str_value(bytes: &[u8]) -> Res<Value> {
        let s = std::str::from_utf8(bytes).map_err(|_| "a string that is not UTF-8")?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn long(bytes: &[u8]) -> Res<Value> {
        if bytes.is_empty() {
            return Ok(Value::Int(0));
        }
        if bytes.len() > 8 {
            return Err(format!("an integer of {} bytes (at most 8 are read)", bytes.len()));
        }
        let mut v: i64 = 0;
        for (i, &b) in bytes.iter().enumerate() {
            v |= (b as i64) << (8 * i);
        }
        let bits = 8 * bytes.len();
        if bits < 64 && bytes[bytes.len() - 1] & 0x80 != 0 {
            v -= 1i64 << bits;
        }
        Ok(Value::Int(v))
    }

    /// Runs one opcode; `true` at `STOP`.
    fn step(&mut self) -> Res<bool> {
        let op = self.u8()?;
        match op {
            0x80 => {
                let proto = self.u8()?;
                if proto > 5 {
                    return Err(format!("pickle protocol {proto} (at most 5 is read)"));
                }
            }
            0x95 => {
                self.uint(8)?; // FRAME: a length hint only
            }
            b'.' => return Ok(true),
            b'(' => self.stack.push(Slot::Mark),
            b'0' => {
                if self.stack.pop().is_none() {
                    return Err("POP on an empty stack".into());
                }
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let v = self.top()?.clone();
                self.push(v);
            }
            // Constants and numbers.
            b'N' => self.push(Value::None),
            0x88 => self.push(Value::Bool(true)),
            0x89 => self.push(Value::Bool(false)),
            b'K' => {
                let v = self.uint(1)?;
                self.push(Value::Int(v as i64));
            }
            b'M' => {
                let v = self.uint(2)?;
                self.push(Value::Int(v as i64));
            }
            b'J' => {
                let v = self.uint(4)? as u32 as i32;
                self.push(Value::Int(v as i64));
            }
            0x8a => {
                let n = self.len_arg(1)?;
                let v = Self::long(self.take(n)?)?;
                self.push(v);
            }
            0x8b => {
                let n = self.len_arg(4)?;
                let v = Self::long(self.take(n)?)?;
                self.push(v);
            }
            b'I' => {
                let line = self.line()?;
                let v = match line.as_str() {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    t => Value::Int(t.parse().map_err(|_| format!("INT {t:?} is not an integer"))?),
                };
                self.push(v);
            }
            b'L' => {
                let line = self.line()?;
                let t = line.trim_end_matches('L');
                self.push(Value::Int(t.parse().map_err(|_| format!("LONG {t:?} does not fit 64 bits"))?));
            }
            b'G' => {
                let bytes: [u8; 8] = self.take(8)?.try_into().expect("8 bytes");
                self.push(Value::Float(f64::from_be_bytes(bytes)));
            }
            b'F' => {
                let line = self.line()?;
                self.push(Value::Float(line.parse().map_err(|_| format!("FLOAT {line:?} is not a number"))?));
            }
            // Strings and bytes.
            b'X' => {
                let n = self.len_arg(4)?;
                let v = Self::str_value(self.take(n)?)?;
                self.push(v);
            }
            0x8c => {
                let n = self.len_arg(1)?;
                let v = Self::str_value(self.take(n)?)?;
                self.push(v);
            }
            0x8d => {
                let n = self.len_arg(8)?;
                let v = Self::str_value(self.take(n)?)?;
                self.push(v);
            }
            b'V' => {
                let line = self.line()?;
                self.push(Value::Str(Rc::from(line.as_str())));
            }
            b'B' | b'T' => {
                let n = self.len_arg(4)?;
                let v = Value::Bytes(Rc::from(self.take(n)?));
                self.push(v);
            }
            b'C' | b'U' => {
                let n = self.len_arg(1)?;
                let v = Value::Bytes(Rc::from(self.take(n)?));
                self.push(v);
            }
            0x8e | 0x96 => {
                let n = self.len_arg(8)?;
                let v = Value::Bytes(Rc::from(self.take(n)?));
                self.push(v);
            }
            b'S' => {
                let line = self.line()?;
                let inner = line
                    .strip_prefix(['\'', '"'])
                    .and_then(|l| l.strip_suffix(['\'', '"']))
                    .ok_or_else(|| format!("STRING {line:?} is not quoted"))?;
                self.push(Value::Bytes(Rc::from(inner.as_bytes())));
            }
            // Containers.
            b')' => self.push(Value::Tuple(Rc::new(Vec::new()))),
            b't' => {
                let items = self.pop_mark()?;
                self.push(Value::Tuple(Rc::new(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop()?);
                }
                items.reverse();
                self.push(Value::Tuple(Rc::new(items)));
            }
            b']' => self.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
            b'l' => {
                let items = self.pop_mark()?;
                self.push(Value::List(Rc::new(RefCell::new(items))));
            }
            b'a' => {
                let v = self.pop()?;
                self.append(vec![v])?;
            }
            b'e' => {
                let items = self.pop_mark()?;
                self.append(items)?;
            }
            b'}' => self.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
            b'd' => {
                let flat = self.pop_mark()?;
                self.push(Value::Dict(Rc::new(RefCell::new(Vec::new()))));
                self.set_items(flat)?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                self.set_items(vec![k, v])?;
            }
            b'u' => {
                let flat = self.pop_mark()?;
                self.set_items(flat)?;
            }
            0x8f => self.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
            0x90 => {
                let items = self.pop_mark()?;
                self.append(items)?;
            }
            0x91 => {
                let items = self.pop_mark()?;
                self.push(Value::List(Rc::new(RefCell::new(items))));
            }
            // Memo.
            b'q' => {
                let k = self.uint(1)?;
                self.memo_put(k)?;
            }
            b'r' => {
                let k = self.uint(4)?;
                self.memo_put(k)?;
            }
            b'p' => {
                let line = self.line()?;
                self.memo_put(line.parse().map_err(|_| format!("PUT {line:?} is not an index"))?)?;
            }
            0x94 => {
                let k = self.memo.len() as u64;
                self.memo_put(k)?;
            }
            b'h' => {
                let k = self.uint(1)?;
                self.memo_get(k)?;
            }
            b'j' => {
                let k = self.uint(4)?;
                self.memo_get(k)?;
            }
            b'g' => {
                let line = self.line()?;
                self.memo_get(line.parse().map_err(|_| format!("GET {line:?} is not an index"))?)?;
            }
            // Names, calls and state: recorded, never run.
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.global(module, name);
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (module.as_str(), name.as_str()) {
                    (Some(m), Some(n)) => self.global(m.to_string(), n.to_string()),
                    _ => return Err("STACK_GLOBAL of values that are not strings".into()),
                }
            }
            b'R' => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let v = self.call(callable, args)?;
                self.push(v);
            }
            0x81 => {
                let args = self.pop()?;
                let class = self.pop()?;
                let v = self.call(class, args)?;
                self.push(v);
            }
            0x92 => {
                let _kwargs = self.pop()?;
                let args = self.pop()?;
                let class = self.pop()?;
                let v = self.call(class, args)?;
                self.push(v);
            }
            b'b' => self.build()?,
            b'Q' => {
                let id = self.pop()?;
                self.push(Value::Persistent(Rc::new(id)));
            }
            b'P' => {
                let line = self.line()?;
                self.push(Value::Persistent(Rc::new(Value::Str(Rc::from(line.as_str())))));
            }
            0x82..=0x84 => return Err("EXT opcodes (the writer's extension registry) are not read".into()),
            b'i' | b'o' => return Err("INST and OBJ (protocol 0 instances) are not read".into()),
            0x97 | 0x98 => return Err("out-of-band buffers (protocol 5) are not read".into()),
            other => return Err(format!("unknown opcode 0x{other:02x}")),
        }
        Ok(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_class_instance_is_recorded_as_its_name_and_state() {
        // pickle.dumps(M(), 2) for `class M: pass` with m.a = [1, 2]: GLOBAL, EMPTY_TUPLE,
        // NEWOBJ, BINPUT, EMPTY_DICT, key, list, SETITEM, BUILD, STOP.
        let mut p = vec![0x80, 2, b'c'];
        p.extend_from_slice(b"__main__\nM\n");
        p.extend_from_slice(&[b')', 0x81, b'q', 0, b'}', b'X', 1, 0, 0, 0, b'a', b']', b'(', b'K', 1, b'K', 2]);
        p.extend_from_slice(b"esb.");
        let Value::Object(o) = read(&p).unwrap() else { panic!("an object") };
        let o = o.borrow();
        assert!(o.class.is("__main__", "M"));
        let a = o.state.as_ref().unwrap().get("a").unwrap().items().unwrap();
        assert_eq!(a.iter().map(|v| v.as_int().unwrap()).collect::<Vec<_>>(), [1, 2]);
    }

    #[test]
    fn a_call_of_any_function_is_data() {
        // The classic exploit: GLOBAL os.system, ("echo",), REDUCE. Read, not run.
        let mut p = vec![0x80, 2, b'c'];
        p.extend_from_slice(b"posix\nsystem\n");
        p.extend_from_slice(&[b'X', 4, 0, 0, 0]);
        p.extend_from_slice(b"echo");
        p.extend_from_slice(&[0x85, b'R', b'.']);
        let Value::Object(o) = read(&p).unwrap() else { panic!("an object") };
        assert_eq!(o.borrow().class.to_string(), "posix.system");
    }

    #[test]
    fn a_truncated_pickle_is_an_error_with_its_offset() {
        let p = [0x80, 2, b'X', 10, 0, 0, 0, b'a'];
        let err = read(&p).unwrap_err();
        assert_eq!(err.offset, 2);
        assert!(err.message.contains("past the end"), "{err}");
        assert!(read(&[0x80, 2, 0xff]).unwrap_err().message.contains("unknown opcode 0xff"));
        assert!(read(&[0x80, 2, b'N']).unwrap_err().message.contains("truncated"));
    }

    #[test]
    fn memo_references_share_one_container() {
        // d = {}; [d, d] with d filled after both references are taken.
        let p = [
            0x80, 2, b']', b'(', b'}', b'q', 1, b'h', 1, b'e', b'h', 1, b'X', 1, 0, 0, 0, b'k', b'K', 7, b's', b'0',
            b'.',
        ];
        let list = read(&p).unwrap().items().unwrap();
        assert_eq!(list[0].get("k").and_then(|v| v.as_int()), Some(7));
        assert_eq!(list[1].get("k").and_then(|v| v.as_int()), Some(7));
    }

    #[test]
    fn negative_and_long_integers_read_as_python_writes_them() {
        assert_eq!(Machine::long(&[0xff]).unwrap().as_int(), Some(-1));
        assert_eq!(Machine::long(&[0x00, 0x01]).unwrap().as_int(), Some(256));
        assert_eq!(Machine::long(&[0xff, 0x00]).unwrap().as_int(), Some(255));
        assert!(Machine::long(&[1; 9]).is_err());
    }
}
