//! A restricted pickle machine (protocols 2–5) that rebuilds a `torch.save` payload, or a pickle of
//! plain data and numpy arrays (the sAP toolkit's per-sequence results), without running anything
//! from it.
//!
//! Objects live in an arena so that memoised containers mutated later (`EMPTY_DICT`, `BINPUT`,
//! `SETITEMS`, `BUILD`) behave as in Python. Only plain data and the globals of one allowlist
//! ([`Allow`]) exist; `REDUCE` is evaluated for those globals only, and `NEWOBJ`, `INST`, `OBJ`,
//! `EXT*` are refused.
//!
//! numpy arrays (allowlist [`Allow::Numpy`]) are pickled as
//! `_reconstruct(ndarray, (0,), b'b')` followed by `BUILD (version, shape, dtype, fortran, data)`,
//! and their dtype as `dtype('f4', False, True)` followed by `BUILD (3, '<', None, None, None, -1,
//! -1, 0)`; the machine applies both states, so an array comes out as a [`RawTensor`] in C order,
//! little-endian, whatever the order and byte order it was written in.

use std::collections::{BTreeMap, HashMap};

use crate::{DType, RawTensor};

/// Why unpickling failed.
#[derive(Debug, Clone, PartialEq)]
pub enum PickleError {
    /// A global outside the allowlist (`module.name`).
    Forbidden(String),
    Malformed {
        offset: usize,
        message: String,
    },
}

/// Which globals a pickle may name. Everything else is refused with [`PickleError::Forbidden`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Allow {
    /// `torch.save` payloads: `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
    /// `torch._utils._rebuild_parameter` and the `torch.*Storage` types.
    Torch,
    /// numpy arrays: `numpy.core.multiarray._reconstruct` (numpy 2 spells the module
    /// `numpy._core.multiarray`), `numpy.ndarray` and `numpy.dtype`; nothing else.
    Numpy,
}

/// Allowlisted callables and classes.
#[derive(Debug, Clone, PartialEq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    Storage(DType),
    /// `numpy.core.multiarray._reconstruct`
    NpReconstruct,
    /// `numpy.ndarray` (only as `_reconstruct`'s first argument)
    NpNdarray,
    /// `numpy.dtype`
    NpDtype,
}

/// A numpy dtype as rebuilt from `dtype(descr, False, True)` and its `BUILD` state.
#[derive(Debug, Clone, PartialEq)]
pub struct NpDtype {
    /// The descriptor string without byte order (`f4`, `i8`, `b1`, `O8`).
    pub descr: String,
    /// `None` for object arrays.
    pub dtype: Option<DType>,
    /// From the state's byte-order field (`>`); `<`, `|` and `=` are little-endian.
    pub big_endian: bool,
}

/// A numpy array. `_reconstruct` makes an [`NdArray::Empty`] one; its `BUILD` state fills it.
#[derive(Debug, Clone, PartialEq)]
pub enum NdArray {
    /// Reconstructed, state not applied yet.
    Empty,
    /// A numeric or boolean array: C order, little-endian.
    Numeric(RawTensor),
    /// An object array (`dtype('O')`): its shape and its items (arena indices) in C order.
    Objects {
        shape: Vec<usize>,
        items: Vec<usize>,
    },
}

/// A tensor reference before its storage bytes are read.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage_key: String,
    pub dtype: DType,
    /// Storage size in elements.
    pub storage_numel: usize,
    /// Offset in elements.
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

impl TensorRef {
    /// Copy the (possibly strided) view out of the storage bytes into a contiguous tensor.
    pub fn materialize(&self, storage: &[u8]) -> Result<RawTensor, String> {
        let es = self.dtype.size();
        if storage.len() < self.storage_numel.saturating_mul(es) {
            return Err(format!(
                "storage {} has {} bytes, needs {} (truncated file?)",
                self.storage_key,
                storage.len(),
                self.storage_numel * es
            ));
        }
        let numel: usize = self
            .size
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or("tensor size overflows")?;
        // Largest element index touched, to bound-check before copying.
        let mut max_idx = self.offset;
        if numel > 0 {
            for (&d, &s) in self.size.iter().zip(&self.stride) {
                max_idx = max_idx
                    .checked_add((d - 1).checked_mul(s).ok_or("stride overflows")?)
                    .ok_or("stride overflows")?;
            }
        }
        if numel > 0 && max_idx.saturating_add(1).saturating_mul(es) > storage.len() {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) exceeds its storage {}",
                self.offset, self.size, self.stride, self.storage_key
            ));
        }
        let contiguous = {
            let mut expect = 1usize;
            let mut ok = true;
            for (&d, &s) in self.size.iter().zip(&self.stride).rev() {
                if d != 1 && s != expect {
                    ok = false;
                }
                expect = expect.saturating_mul(d);
            }
            ok
        };
        let data = if contiguous {
            storage[self.offset * es..(self.offset + numel) * es].to_vec()
        } else {
            let mut out = Vec::with_capacity(numel * es);
            let mut idx = vec![0usize; self.size.len()];
            for _ in 0..numel {
                let e = self.offset
                    + idx
                        .iter()
                        .zip(&self.stride)
                        .map(|(i, s)| i * s)
                        .sum::<usize>();
                out.extend_from_slice(&storage[e * es..(e + 1) * es]);
                for ax in (0..idx.len()).rev() {
                    idx[ax] += 1;
                    if idx[ax] < self.size[ax] {
                        break;
                    }
                    idx[ax] = 0;
                }
            }
            out
        };
        Ok(RawTensor {
            dtype: self.dtype,
            shape: self.size.clone(),
            data,
        })
    }
}

/// A value of the restricted object model. Containers hold arena indices.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit i64 (kept as its little-endian two's-complement bytes).
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<usize>),
    List(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Global(GlobalRef),
    Storage {
        dtype: DType,
        key: String,
        numel: usize,
    },
    Tensor(TensorRef),
    /// A numpy array ([`Allow::Numpy`]).
    NdArray(NdArray),
    /// A numpy dtype ([`Allow::Numpy`]).
    NpDtype(NpDtype),
}

/// Opaque handle to an allowlisted global (kept private).
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalRef(Global);

/// The unpickled object graph.
#[derive(Debug, Clone)]
pub struct Graph {
    pub arena: Vec<Value>,
    pub root: usize,
}

impl Graph {
    pub fn get(&self, i: usize) -> &Value {
        &self.arena[i]
    }

    /// Short text for metadata (`300`, `0.0`, `dict(3)`).
    pub fn describe(&self, i: usize) -> String {
        match self.get(i) {
            Value::None => "None".into(),
            Value::Bool(b) => b.to_string(),
            Value::Int(v) => v.to_string(),
            Value::BigInt(_) => "int".into(),
            Value::Float(f) => f.to_string(),
            Value::Str(s) => format!("{s:?}"),
            Value::Bytes(b) => format!("bytes({})", b.len()),
            Value::Tuple(v) => format!("tuple({})", v.len()),
            Value::List(v) => format!("list({})", v.len()),
            Value::Dict(v) => format!("dict({})", v.len()),
            Value::Global(_) => "global".into(),
            Value::Storage { .. } => "storage".into(),
            Value::Tensor(t) => format!("tensor{:?}", t.size),
            Value::NdArray(NdArray::Numeric(t)) => {
                format!("ndarray{:?} {}", t.shape, t.dtype.torch_name())
            }
            Value::NdArray(NdArray::Objects { shape, .. }) => format!("ndarray{shape:?} object"),
            Value::NdArray(NdArray::Empty) => "ndarray (no state)".into(),
            Value::NpDtype(d) => format!("dtype({})", d.descr),
        }
    }
}

fn resolve_global(module: &str, name: &str, allow: Allow) -> Result<Global, PickleError> {
    let forbidden = || PickleError::Forbidden(format!("{module}.{name}"));
    if allow == Allow::Numpy {
        return match (module, name) {
            ("numpy.core.multiarray" | "numpy._core.multiarray", "_reconstruct") => {
                Ok(Global::NpReconstruct)
            }
            ("numpy", "ndarray") => Ok(Global::NpNdarray),
            ("numpy", "dtype") => Ok(Global::NpDtype),
            _ => Err(forbidden()),
        };
    }
    let g = match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", s) => Global::Storage(match s {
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
            _ => return Err(forbidden()),
        }),
        _ => return Err(forbidden()),
    };
    Ok(g)
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    arena: Vec<Value>,
    stack: Vec<usize>,
    marks: Vec<usize>,
    memo: HashMap<u64, usize>,
    allow: Allow,
}

/// At most this many objects (a guard against hostile inputs).
const MAX_OBJECTS: usize = 50_000_000;

impl<'a> Machine<'a> {
    fn err<T>(&self, m: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError::Malformed {
            offset: self.pos,
            message: m.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(e) => {
                let s = &self.data[self.pos..e];
                self.pos = e;
                Ok(s)
            }
            None => self.err("unexpected end of data (truncated pickle)"),
        }
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("unterminated text line");
        };
        let s = std::str::from_utf8(&rest[..n]).map_err(|_| PickleError::Malformed {
            offset: self.pos,
            message: "non-UTF-8 text".into(),
        })?;
        self.pos += n + 1;
        Ok(s)
    }

    fn push(&mut self, v: Value) -> Result<(), PickleError> {
        if self.arena.len() >= MAX_OBJECTS {
            return self.err("too many objects");
        }
        self.arena.push(v);
        self.stack.push(self.arena.len() - 1);
        Ok(())
    }

    fn pop(&mut self) -> Result<usize, PickleError> {
        match self.stack.pop() {
            Some(v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    fn pop_mark(&mut self) -> Result<Vec<usize>, PickleError> {
        let Some(m) = self.marks.pop() else {
            return self.err("no MARK on the stack");
        };
        if m > self.stack.len() {
            return self.err("MARK above the stack");
        }
        Ok(self.stack.split_off(m))
    }

    fn top(&self) -> Result<usize, PickleError> {
        match self.stack.last() {
            Some(&v) => Ok(v),
            None => self.err("empty stack"),
        }
    }

    fn text(&mut self, n: usize) -> Result<(), PickleError> {
        let b = self.take(n)?;
        let s = String::from_utf8_lossy(b).into_owned();
        self.push(Value::Str(s))
    }

    fn int_of(&self, i: usize) -> Result<i64, PickleError> {
        match &self.arena[i] {
            Value::Int(v) => Ok(*v),
            Value::Bool(b) => Ok(i64::from(*b)),
            other => self.err(format!("expected an integer, found {other:?}")),
        }
    }

    fn usize_tuple(&self, i: usize) -> Result<Vec<usize>, PickleError> {
        match &self.arena[i] {
            Value::Tuple(v) | Value::List(v) => v
                .iter()
                .map(|&x| {
                    self.int_of(x).and_then(|n| {
                        usize::try_from(n).or_else(|_| self.err("negative size or stride"))
                    })
                })
                .collect(),
            other => self.err(format!("expected a tuple of integers, found {other:?}")),
        }
    }

    fn reduce(&mut self, f: usize, args: usize) -> Result<Value, PickleError> {
        let Value::Global(GlobalRef(g)) = self.arena[f].clone() else {
            return self.err("REDUCE on a non-callable");
        };
        let Value::Tuple(a) = self.arena[args].clone() else {
            return self.err("REDUCE arguments are not a tuple");
        };
        match g {
            Global::OrderedDict => {
                if !a.is_empty() {
                    return self.err("OrderedDict with arguments is not supported");
                }
                Ok(Value::Dict(Vec::new()))
            }
            Global::RebuildTensorV2 => {
                if a.len() < 4 {
                    return self
                        .err("_rebuild_tensor_v2 needs (storage, offset, size, stride, ...)");
                }
                let Value::Storage { dtype, key, numel } = self.arena[a[0]].clone() else {
                    return self.err("_rebuild_tensor_v2 without a storage");
                };
                let offset = usize::try_from(self.int_of(a[1])?)
                    .or_else(|_| self.err("negative storage offset"))?;
                let size = self.usize_tuple(a[2])?;
                let stride = self.usize_tuple(a[3])?;
                if size.len() != stride.len() {
                    return self.err("size and stride lengths differ");
                }
                Ok(Value::Tensor(TensorRef {
                    storage_key: key,
                    dtype,
                    storage_numel: numel,
                    offset,
                    size,
                    stride,
                }))
            }
            Global::RebuildParameter => match a.first().map(|&x| self.arena[x].clone()) {
                Some(t @ Value::Tensor(_)) => Ok(t),
                _ => self.err("_rebuild_parameter without a tensor"),
            },
            Global::Storage(_) => self.err("storage types cannot be called"),
            Global::NpReconstruct => {
                // _reconstruct(ndarray, (0,), b'b'): an empty array of the base class; BUILD fills it.
                match a.first().map(|&x| &self.arena[x]) {
                    Some(Value::Global(GlobalRef(Global::NpNdarray))) => {
                        Ok(Value::NdArray(NdArray::Empty))
                    }
                    _ => self.err("_reconstruct is only allowed for numpy.ndarray"),
                }
            }
            Global::NpNdarray => self.err("numpy.ndarray cannot be called directly"),
            Global::NpDtype => {
                let Some(Value::Str(descr)) = a.first().map(|&x| &self.arena[x]) else {
                    return self.err("numpy.dtype needs a descriptor string");
                };
                let descr = descr.clone();
                let dtype = match descr.as_str() {
                    "f8" => Some(DType::F64),
                    "f4" => Some(DType::F32),
                    "f2" => Some(DType::F16),
                    "i8" => Some(DType::I64),
                    "i4" => Some(DType::I32),
                    "i2" => Some(DType::I16),
                    "i1" => Some(DType::I8),
                    "u1" => Some(DType::U8),
                    "b1" => Some(DType::Bool),
                    "O8" | "O4" => None,
                    _ => {
                        return self.err(format!(
                            "numpy dtype {descr:?} is not supported (float16/32/64, int8/16/32/64, uint8, bool, object)"
                        ))
                    }
                };
                Ok(Value::NpDtype(NpDtype {
                    descr,
                    dtype,
                    big_endian: false,
                }))
            }
        }
    }

    /// `BUILD` on a numpy dtype: `(version, byteorder, subarray, names, fields, elsize,
    /// alignment, flags[, metadata])`.
    fn build_dtype(&mut self, target: usize, state: usize) -> Result<(), PickleError> {
        let Value::Tuple(st) = self.arena[state].clone() else {
            return self.err("numpy dtype state is not a tuple");
        };
        if st.len() < 5 {
            return self.err("numpy dtype state is too short");
        }
        let order = match &self.arena[st[1]] {
            Value::Str(s) => s.clone(),
            other => return self.err(format!("numpy dtype byte order is {other:?}")),
        };
        let big_endian = match order.as_str() {
            ">" => true,
            "<" | "|" | "=" => false,
            _ => return self.err(format!("numpy dtype byte order {order:?}")),
        };
        if st[2..5].iter().any(|&i| self.arena[i] != Value::None) {
            return self.err("structured numpy dtypes (subarray / fields) are not supported");
        }
        match &mut self.arena[target] {
            Value::NpDtype(d) => d.big_endian = big_endian,
            _ => return self.err("BUILD target is not a dtype"),
        }
        Ok(())
    }

    /// `BUILD` on a reconstructed array: `([version,] shape, dtype, is_fortran, data)`; `data` is
    /// the raw bytes (in the array's memory order) or, for object arrays, a list of the items.
    fn build_array(&mut self, target: usize, state: usize) -> Result<(), PickleError> {
        let Value::Tuple(st) = self.arena[state].clone() else {
            return self.err("ndarray state is not a tuple");
        };
        let st: &[usize] = match st.len() {
            5 => &st[1..],
            4 => &st,
            n => return self.err(format!("ndarray state has {n} items, expected 4 or 5")),
        };
        let shape = self.usize_tuple(st[0])?;
        let Value::NpDtype(dt) = self.arena[st[1]].clone() else {
            return self.err("ndarray state without a numpy dtype");
        };
        let fortran = match &self.arena[st[2]] {
            Value::Bool(b) => *b,
            Value::Int(v) => *v != 0,
            other => return self.err(format!("ndarray fortran flag is {other:?}")),
        };
        let numel = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .filter(|&n| n <= MAX_OBJECTS.saturating_mul(16))
            .ok_or(PickleError::Malformed {
                offset: self.pos,
                message: format!("ndarray shape {shape:?} is too large"),
            })?;
        let value = match dt.dtype {
            None => {
                let Value::List(items) = self.arena[st[3]].clone() else {
                    return self.err("object ndarray data is not a list");
                };
                if items.len() != numel {
                    return self.err(format!(
                        "object ndarray of shape {shape:?} has {} items",
                        items.len()
                    ));
                }
                let items = if fortran {
                    fortran_to_c(&shape, &items, 1)
                } else {
                    items
                };
                NdArray::Objects { shape, items }
            }
            Some(dtype) => {
                let Value::Bytes(raw) = &self.arena[st[3]] else {
                    return self.err("ndarray data is not bytes");
                };
                let es = dtype.size();
                if raw.len() != numel * es {
                    return self.err(format!(
                        "ndarray of shape {shape:?} dtype {} needs {} bytes, has {}",
                        dt.descr,
                        numel * es,
                        raw.len()
                    ));
                }
                let mut data = raw.clone();
                if dt.big_endian && es > 1 {
                    for c in data.chunks_exact_mut(es) {
                        c.reverse();
                    }
                }
                if fortran {
                    data = fortran_to_c(&shape, &data, es);
                }
                NdArray::Numeric(RawTensor { dtype, shape, data })
            }
        };
        match &mut self.arena[target] {
            Value::NdArray(a) => *a = value,
            _ => return self.err("BUILD target is not an array"),
        }
        Ok(())
    }

    fn persistent_load(&mut self, pid: usize) -> Result<Value, PickleError> {
        let Value::Tuple(t) = self.arena[pid].clone() else {
            return self.err("persistent id is not a tuple");
        };
        if t.len() < 5 || self.arena[t[0]] != Value::Str("storage".into()) {
            return self.err("persistent id is not ('storage', type, key, location, numel)");
        }
        let Value::Global(GlobalRef(Global::Storage(dtype))) = self.arena[t[1]].clone() else {
            return self.err("persistent id without a storage type");
        };
        let key = match &self.arena[t[2]] {
            Value::Str(s) => s.clone(),
            other => return self.err(format!("storage key is not a string: {other:?}")),
        };
        if key.is_empty() || key.contains('/') || key.contains("..") {
            return self.err(format!("suspicious storage key {key:?}"));
        }
        let numel =
            usize::try_from(self.int_of(t[4])?).or_else(|_| self.err("negative storage size"))?;
        Ok(Value::Storage { dtype, key, numel })
    }

    fn run(mut self) -> Result<Graph, PickleError> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return self.err(format!("pickle protocol {v} is not supported"));
                    }
                }
                0x95 => {
                    self.u64()?;
                } // FRAME
                b'.' => {
                    let root = self.pop()?;
                    return Ok(Graph {
                        arena: self.arena,
                        root,
                    });
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let t = self.top()?;
                    self.stack.push(t);
                }
                b'N' => self.push(Value::None)?,
                0x88 => self.push(Value::Bool(true))?,
                0x89 => self.push(Value::Bool(false))?,
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    let v = if n <= 8 {
                        let mut a = [if b.last().is_some_and(|&x| x & 0x80 != 0) {
                            0xFF
                        } else {
                            0
                        }; 8];
                        a[..n].copy_from_slice(&b);
                        Value::Int(i64::from_le_bytes(a))
                    } else {
                        Value::BigInt(b)
                    };
                    self.push(v)?;
                }
                b'I' => {
                    let l = self.line()?;
                    let v = match l {
                        "01" => Value::Bool(true),
                        "00" => Value::Bool(false),
                        _ => Value::Int(l.trim().parse().map_err(|_| PickleError::Malformed {
                            offset: self.pos,
                            message: format!("bad INT {l:?}"),
                        })?),
                    };
                    self.push(v)?;
                }
                b'G' => {
                    let b = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.push(Value::Float(f64::from_be_bytes(a)))?;
                }
                0x8c | b'U' => {
                    let n = self.u8()? as usize;
                    self.text(n)?;
                }
                b'X' | b'T' => {
                    let n = self.u32()? as usize;
                    self.text(n)?;
                }
                0x8d => {
                    let n = usize::try_from(self.u64()?).unwrap_or(usize::MAX);
                    self.text(n)?;
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                0x8e => {
                    let n = usize::try_from(self.u64()?).unwrap_or(usize::MAX);
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                b')' => self.push(Value::Tuple(Vec::new()))?,
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items))?;
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    if self.stack.len() < n {
                        return self.err("stack underflow in TUPLEn");
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push(Value::Tuple(items))?;
                }
                b']' => self.push(Value::List(Vec::new()))?,
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items))?;
                }
                b'a' => {
                    let v = self.pop()?;
                    let l = self.top()?;
                    match &mut self.arena[l] {
                        Value::List(items) => items.push(v),
                        _ => return self.err("APPEND to a non-list"),
                    }
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    let l = self.top()?;
                    match &mut self.arena[l] {
                        Value::List(v) => v.extend(items),
                        _ => return self.err("APPENDS/ADDITEMS to a non-list"),
                    }
                }
                0x8f => self.push(Value::List(Vec::new()))?, // EMPTY_SET (as a list)
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items))?;
                } // FROZENSET
                b'}' => self.push(Value::Dict(Vec::new()))?,
                b'd' => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return self.err("DICT with an odd number of items");
                    }
                    let pairs = items.chunks(2).map(|c| (c[0], c[1])).collect();
                    self.push(Value::Dict(pairs))?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let d = self.top()?;
                    match &mut self.arena[d] {
                        Value::Dict(p) => p.push((k, v)),
                        _ => return self.err("SETITEM on a non-dict"),
                    }
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return self.err("SETITEMS with an odd number of items");
                    }
                    let d = self.top()?;
                    match &mut self.arena[d] {
                        Value::Dict(p) => p.extend(items.chunks(2).map(|c| (c[0], c[1]))),
                        _ => return self.err("SETITEMS on a non-dict"),
                    }
                }
                b'q' => {
                    let k = u64::from(self.u8()?);
                    let t = self.top()?;
                    self.memo.insert(k, t);
                }
                b'r' => {
                    let k = u64::from(self.u32()?);
                    let t = self.top()?;
                    self.memo.insert(k, t);
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    let t = self.top()?;
                    self.memo.insert(k, t);
                }
                b'h' | b'j' => {
                    let k = if op == b'h' {
                        u64::from(self.u8()?)
                    } else {
                        u64::from(self.u32()?)
                    };
                    let Some(&v) = self.memo.get(&k) else {
                        return self.err(format!("memo key {k} not defined"));
                    };
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    let g = resolve_global(&module, &name, self.allow)?;
                    self.push(Value::Global(GlobalRef(g)))?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(m), Value::Str(n)) =
                        (self.arena[module].clone(), self.arena[name].clone())
                    else {
                        return self.err("STACK_GLOBAL needs two strings");
                    };
                    let g = resolve_global(&m, &n, self.allow)?;
                    self.push(Value::Global(GlobalRef(g)))?;
                }
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let v = self.reduce(f, args)?;
                    self.push(v)?;
                }
                b'b' => {
                    // BUILD: numpy arrays and dtypes take their state; the state of any other
                    // allowlisted object (e.g. OrderedDict attributes) is ignored.
                    let state = self.pop()?;
                    let target = self.top()?;
                    match &self.arena[target] {
                        Value::NdArray(NdArray::Empty) => self.build_array(target, state)?,
                        Value::NdArray(_) => return self.err("BUILD applied twice to an array"),
                        Value::NpDtype(_) => self.build_dtype(target, state)?,
                        _ => {}
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent_load(pid)?;
                    self.push(v)?;
                }
                _ => {
                    return self.err(format!(
                        "opcode 0x{op:02x} is not allowed by the restricted unpickler"
                    ))
                }
            }
        }
    }
}

/// Unpickle a `torch.save` payload (`data.pkl`) with the restricted machine ([`Allow::Torch`]).
pub fn load(data: &[u8]) -> Result<Graph, PickleError> {
    load_with(data, Allow::Torch)
}

/// Unpickle `data` allowing only the globals of `allow`.
pub fn load_with(data: &[u8], allow: Allow) -> Result<Graph, PickleError> {
    Machine {
        data,
        pos: 0,
        arena: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        allow,
    }
    .run()
}

/// Reorder `items` (elements of `es` bytes, or arena indices with `es = 1`) of a Fortran-order
/// array of `shape` into C order.
fn fortran_to_c<T: Copy>(shape: &[usize], items: &[T], es: usize) -> Vec<T> {
    let numel: usize = shape.iter().product();
    let mut out = Vec::with_capacity(items.len());
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..numel {
        // Fortran offset: the first axis varies fastest.
        let mut off = 0usize;
        let mut mul = 1usize;
        for (&i, &d) in idx.iter().zip(shape) {
            off += i * mul;
            mul *= d;
        }
        out.extend_from_slice(&items[off * es..(off + 1) * es]);
        for ax in (0..idx.len()).rev() {
            idx[ax] += 1;
            if idx[ax] < shape[ax] {
                break;
            }
            idx[ax] = 0;
        }
    }
    out
}

/// Find the state_dict in an unpickled `torch.save` payload: the root dict itself when its values
/// are tensors, else the entry `model` / `state_dict` / `model_state_dict` / `ema`. Returns the
/// container key, the (name, tensor) pairs in order, and the other top-level entries as text.
#[allow(clippy::type_complexity)]
pub fn state_dict_of(
    g: &Graph,
) -> Result<
    (
        Option<String>,
        Vec<(String, TensorRef)>,
        BTreeMap<String, String>,
    ),
    String,
> {
    let Value::Dict(top) = g.get(g.root) else {
        return Err(format!(
            "the pickle holds a {}, not a dict",
            g.describe(g.root)
        ));
    };
    let key_str = |i: usize| match g.get(i) {
        Value::Str(s) => Some(s.clone()),
        _ => None,
    };
    let tensors_of = |pairs: &[(usize, usize)]| -> Option<Vec<(String, TensorRef)>> {
        pairs
            .iter()
            .map(|&(k, v)| match (key_str(k), g.get(v)) {
                (Some(k), Value::Tensor(t)) => Some((k, t.clone())),
                _ => None,
            })
            .collect()
    };
    if let Some(t) = tensors_of(top) {
        return Ok((None, t, BTreeMap::new()));
    }
    for name in ["model", "state_dict", "model_state_dict"] {
        let hit = top
            .iter()
            .find(|&&(k, _)| key_str(k).as_deref() == Some(name));
        if let Some(&(_, v)) = hit {
            let Value::Dict(inner) = g.get(v) else {
                continue;
            };
            let Some(t) = tensors_of(inner) else {
                return Err(format!(
                    "entry \"{name}\" holds something other than named tensors"
                ));
            };
            let meta = top
                .iter()
                .filter_map(|&(k, v)| key_str(k).filter(|k| k != name).map(|k| (k, g.describe(v))))
                .collect();
            return Ok((Some(name.to_string()), t, meta));
        }
    }
    let keys: Vec<String> = top
        .iter()
        .filter_map(|&(k, _)| key_str(k))
        .take(10)
        .collect();
    Err(format!(
        "no state_dict found: top-level keys are {keys:?} (expected tensors, or a \"model\" entry)"
    ))
}
