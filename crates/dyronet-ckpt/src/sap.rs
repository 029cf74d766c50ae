//! The sAP toolkit's streaming results layout: a directory with one `<seq>.pkl` per sequence, as
//! mtli/sAP's streaming runs (`det/rt_det.py`, `det/srt_det.py`) write them and its
//! `det/streaming_eval.py --result-dir DIR` reads them:
//!
//! ```text
//! {"results_parsed": [(bboxes float32 [N, 4] x1y1x2y2, scores float32 [N], labels int32 [N], masks or None), ...],
//!  "timestamps": [seconds since the sequence started, ...],
//!  "input_fidx": [frame index each output was computed on, ...],
//!  "runtime": [seconds, ...]}
//! ```
//!
//! Reading goes through the restricted unpickler with the numpy allowlist only
//! ([`pickle::Allow::Numpy`]): any other global is refused with its name. Writing produces what
//! CPython's pickler makes of that dict with numpy arrays inside (protocol 4, numpy's
//! `ndarray.__reduce__` layout, the same memo sharing and framing), so numpy 1.x and 2.x load it;
//! a file under 64 KiB is byte-identical to CPython's.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use dyronet_data::{SequenceOutputs, StreamOutput, StreamResults};

use crate::pickle::{self, Allow, Graph, NdArray, PickleError, Value};
use crate::{fmt_err, write_atomic, CkptError, DType, RawTensor};

/// Files that sAP's own scripts leave in a results directory next to the `<seq>.pkl` files.
const TOOLKIT_FILES: [&str; 5] = [
    "results_ccf.pkl",
    "eval_assoc.pkl",
    "eval_summary.pkl",
    "eval_summary_mask.pkl",
    "time_info.pkl",
];

fn pickle_err(e: PickleError, origin: &str) -> CkptError {
    match e {
        PickleError::Forbidden(global) => CkptError::ForbiddenNumpyGlobal {
            path: origin.to_string(),
            global,
        },
        PickleError::Malformed { offset, message } => {
            fmt_err(origin, format!("pickle offset {offset}: {message}"))
        }
    }
}

fn items(g: &Graph, i: usize) -> Option<&[usize]> {
    match g.get(i) {
        Value::List(v) | Value::Tuple(v) => Some(v),
        _ => None,
    }
}

fn numeric(g: &Graph, i: usize) -> Option<&RawTensor> {
    match g.get(i) {
        Value::NdArray(NdArray::Numeric(t)) => Some(t),
        _ => None,
    }
}

/// The values of a numeric array as f64 (exact for every supported dtype).
fn tensor_f64(t: &RawTensor) -> Vec<f64> {
    let d = &t.data;
    let mut a8 = [0u8; 8];
    match t.dtype {
        DType::F64 => d
            .chunks_exact(8)
            .map(|c| {
                a8.copy_from_slice(c);
                f64::from_le_bytes(a8)
            })
            .collect(),
        DType::I64 => d
            .chunks_exact(8)
            .map(|c| {
                a8.copy_from_slice(c);
                i64::from_le_bytes(a8) as f64
            })
            .collect(),
        DType::I32 => d
            .chunks_exact(4)
            .map(|c| f64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
            .collect(),
        _ => t.to_f32().into_iter().map(f64::from).collect(),
    }
}

/// The values of an integer or boolean array; `None` for floating-point arrays.
fn tensor_i64(t: &RawTensor) -> Option<Vec<i64>> {
    if t.is_float() {
        return None;
    }
    let mut a8 = [0u8; 8];
    Some(match t.dtype {
        DType::I64 => t
            .data
            .chunks_exact(8)
            .map(|c| {
                a8.copy_from_slice(c);
                i64::from_le_bytes(a8)
            })
            .collect(),
        // Every other integer type is exact in f32 or f64.
        _ => tensor_f64(t).into_iter().map(|v| v as i64).collect(),
    })
}

/// A flat list of numbers: a Python list/tuple of ints and floats, or a 1-D (or empty) array.
fn f64_values(g: &Graph, i: usize, what: &str) -> Result<Vec<f64>, String> {
    if let Some(t) = numeric(g, i) {
        if t.shape.len() > 1 && t.numel() > 0 {
            return Err(format!(
                "{what}: expected a 1-D array, found shape {:?}",
                t.shape
            ));
        }
        return Ok(tensor_f64(t));
    }
    let Some(v) = items(g, i) else {
        return Err(format!(
            "{what}: expected a list of numbers, found {}",
            g.describe(i)
        ));
    };
    v.iter()
        .enumerate()
        .map(|(j, &x)| match g.get(x) {
            Value::Float(f) => Ok(*f),
            Value::Int(n) => Ok(*n as f64),
            Value::Bool(b) => Ok(f64::from(u8::from(*b))),
            _ => Err(format!(
                "{what}[{j}]: expected a number, found {}",
                g.describe(x)
            )),
        })
        .collect()
}

/// A flat list of integers: a Python list/tuple of ints, or a 1-D (or empty) integer array.
fn i64_values(g: &Graph, i: usize, what: &str) -> Result<Vec<i64>, String> {
    if let Some(t) = numeric(g, i) {
        if t.shape.len() > 1 && t.numel() > 0 {
            return Err(format!(
                "{what}: expected a 1-D array, found shape {:?}",
                t.shape
            ));
        }
        return tensor_i64(t).ok_or_else(|| {
            format!(
                "{what}: expected integers, found a {} array",
                t.dtype.torch_name()
            )
        });
    }
    let Some(v) = items(g, i) else {
        return Err(format!(
            "{what}: expected a list of integers, found {}",
            g.describe(i)
        ));
    };
    v.iter()
        .enumerate()
        .map(|(j, &x)| match g.get(x) {
            Value::Int(n) => Ok(*n),
            Value::Bool(b) => Ok(i64::from(*b)),
            _ => Err(format!(
                "{what}[{j}]: expected an integer, found {}",
                g.describe(x)
            )),
        })
        .collect()
}

/// Boxes `[N, 4]` (x1, y1, x2, y2): an array, or a list of 4-number lists; any empty array or list
/// is no box.
fn boxes(g: &Graph, i: usize, what: &str) -> Result<Vec<[f64; 4]>, String> {
    if let Some(t) = numeric(g, i) {
        if t.numel() == 0 {
            return Ok(Vec::new());
        }
        if t.shape.len() != 2 || t.shape[1] != 4 {
            return Err(format!(
                "{what}: expected an [N, 4] array, found shape {:?}",
                t.shape
            ));
        }
        return Ok(tensor_f64(t)
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect());
    }
    let Some(v) = items(g, i) else {
        return Err(format!(
            "{what}: expected an [N, 4] array, found {}",
            g.describe(i)
        ));
    };
    v.iter()
        .enumerate()
        .map(|(j, &b)| {
            let row = f64_values(g, b, &format!("{what}[{j}]"))?;
            <[f64; 4]>::try_from(row.as_slice())
                .map_err(|_| format!("{what}[{j}]: a box needs 4 numbers, has {}", row.len()))
        })
        .collect()
}

/// Parse one unpickled `<seq>.pkl`. Returns the outputs and notes for the user (keys that were
/// present but not used).
fn parse_sequence(g: &Graph) -> Result<(SequenceOutputs, Vec<String>), String> {
    let Value::Dict(top) = g.get(g.root) else {
        return Err(format!(
            "the pickle holds a {}, not a dict {{results_parsed, timestamps, input_fidx, runtime}}",
            g.describe(g.root)
        ));
    };
    let mut fields: BTreeMap<&str, usize> = BTreeMap::new();
    for &(k, v) in top {
        if let Value::Str(s) = g.get(k) {
            fields.insert(s.as_str(), v);
        }
    }
    let field = |name: &str| {
        fields.get(name).copied().ok_or_else(|| {
            format!(
                "no \"{name}\" entry (keys: {})",
                fields.keys().copied().collect::<Vec<_>>().join(", ")
            )
        })
    };
    let mut notes = Vec::new();
    if fields.contains_key("results_raw") {
        notes.push(
            "\"results_raw\" is ignored: \"results_parsed\" is scored (as streaming_eval.py --use-parsed; both come from the same parse_det_result)"
                .to_string(),
        );
    }
    let parsed = field("results_parsed")?;
    let Some(entries) = items(g, parsed) else {
        return Err(format!(
            "results_parsed: expected a list, found {}",
            g.describe(parsed)
        ));
    };
    let mut results = Vec::with_capacity(entries.len());
    let mut masks = 0usize;
    for (j, &e) in entries.iter().enumerate() {
        let what = format!("results_parsed[{j}]");
        let Some(t) = items(g, e).filter(|t| t.len() >= 3) else {
            return Err(format!(
                "{what}: expected a tuple (bboxes, scores, labels, masks), found {}",
                g.describe(e)
            ));
        };
        if t.get(3).is_some_and(|&m| *g.get(m) != Value::None) {
            masks += 1;
        }
        results.push(StreamOutput {
            bboxes_ltrb: boxes(g, t[0], &format!("{what}.bboxes"))?,
            scores: f64_values(g, t[1], &format!("{what}.scores"))?,
            labels: i64_values(g, t[2], &format!("{what}.labels"))?,
        });
    }
    if masks > 0 {
        notes.push(format!(
            "{masks} output(s) carry instance masks; they are ignored (box sAP only)"
        ));
    }
    let runtime = match fields.get("runtime") {
        Some(&r) if *g.get(r) != Value::None => Some(f64_values(g, r, "runtime")?),
        _ => None,
    };
    Ok((
        SequenceOutputs {
            timestamps: f64_values(g, field("timestamps")?, "timestamps")?,
            input_fidx: i64_values(g, field("input_fidx")?, "input_fidx")?,
            runtime,
            results,
        },
        notes,
    ))
}

/// Read one `<seq>.pkl` from memory; `origin` names it in messages.
pub fn read_sequence_bytes(
    bytes: &[u8],
    origin: &str,
) -> Result<(SequenceOutputs, Vec<String>), CkptError> {
    let g = pickle::load_with(bytes, Allow::Numpy).map_err(|e| pickle_err(e, origin))?;
    parse_sequence(&g).map_err(|m| fmt_err(origin, m))
}

/// Read one `<seq>.pkl` file.
pub fn read_sequence(path: &Path) -> Result<(SequenceOutputs, Vec<String>), CkptError> {
    let origin = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CkptError::Io {
        path: origin.clone(),
        source,
    })?;
    read_sequence_bytes(&bytes, &origin)
}

/// A sequence name that is safe as a file name (`<name>.pkl` directly inside the directory).
fn check_name(name: &str, dir: &Path) -> Result<(), CkptError> {
    let bad = name.is_empty() || name == "." || name == ".." || name.contains(['/', '\\', '\0']);
    if bad {
        return Err(fmt_err(
            &dir.display().to_string(),
            format!("sequence name {name:?} cannot be a file name in the results directory"),
        ));
    }
    Ok(())
}

/// Read an sAP results directory: `DIR/<seq>.pkl` for every sequence of `sequences` (the
/// annotations' order). A sequence without a file is left out (the evaluator counts it as all
/// miss and says so). Returns the outputs and notes for the user: unused keys, and `.pkl` files
/// that are neither a sequence nor one of the toolkit's own outputs.
pub fn read_dir(
    dir: &Path,
    sequences: &[String],
) -> Result<(StreamResults, Vec<String>), CkptError> {
    let origin = dir.display().to_string();
    let listing = std::fs::read_dir(dir).map_err(|source| CkptError::Io {
        path: origin.clone(),
        source,
    })?;
    let pkls: BTreeSet<String> = listing
        .filter_map(Result::ok)
        .filter_map(|e| e.file_name().to_str().map(String::from))
        .filter(|n| n.ends_with(".pkl"))
        .collect();
    if sequences.is_empty() {
        return Err(fmt_err(
            &origin,
            "the annotations list no \"sequences\": cannot tell which <seq>.pkl files to read",
        ));
    }
    let mut results = StreamResults::new();
    let mut notes = Vec::new();
    for seq in sequences {
        check_name(seq, dir)?;
        let file = format!("{seq}.pkl");
        if !pkls.contains(&file) {
            continue;
        }
        let (so, n) = read_sequence(&dir.join(&file))?;
        notes.extend(n.into_iter().map(|m| format!("{file}: {m}")));
        results.insert(seq.clone(), so);
    }
    let known: BTreeSet<String> = sequences.iter().map(|s| format!("{s}.pkl")).collect();
    let strays: Vec<&str> = pkls
        .iter()
        .map(String::as_str)
        .filter(|f| !known.contains(*f) && !TOOLKIT_FILES.contains(f))
        .collect();
    if results.is_empty() {
        return Err(fmt_err(
            &origin,
            format!(
                "no <seq>.pkl for any of the {} annotated sequences (first: \"{}.pkl\"); .pkl files here: {}",
                sequences.len(),
                sequences[0],
                if pkls.is_empty() {
                    "none".to_string()
                } else {
                    pkls.iter().take(8).cloned().collect::<Vec<_>>().join(", ")
                }
            ),
        ));
    }
    if !strays.is_empty() {
        notes.push(format!(
            "ignored {} .pkl file(s) not named after an annotated sequence: {}",
            strays.len(),
            strays
                .iter()
                .take(8)
                .copied()
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    Ok((results, notes))
}

/// Element types of the written arrays, one choice for a whole run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArrayTypes {
    /// Boxes and scores as float32 (else float64).
    pub float32: bool,
    /// Labels as int32 (else int64).
    pub int32: bool,
}

impl ArrayTypes {
    /// float32 boxes and scores when every value of the run is exactly a float32 (the real-time
    /// detectors' arrays are; the streaming evaluator then computes in float32, as the evaluator
    /// here does on such values), else float64 so that no value changes; int32 labels when they
    /// all fit (as upstream's `parse_det_result`).
    pub fn of(results: &StreamResults) -> Self {
        // The same rule as the evaluator's automatic box precision.
        let exact = |v: f64| f64::from(v as f32) == v;
        let outputs = || results.values().flat_map(|s| &s.results);
        Self {
            float32: outputs().all(|o| {
                o.bboxes_ltrb.iter().flatten().all(|&v| exact(v))
                    && o.scores.iter().all(|&v| exact(v))
            }),
            int32: outputs()
                .flat_map(|o| &o.labels)
                .all(|&l| i32::try_from(l).is_ok()),
        }
    }

    /// numpy's names, for messages (`float32/int32`).
    pub fn describe(self) -> &'static str {
        match (self.float32, self.int32) {
            (true, true) => "float32 boxes and scores, int32 labels",
            (true, false) => "float32 boxes and scores, int64 labels",
            (false, true) => "float64 boxes and scores, int32 labels",
            (false, false) => "float64 boxes and scores, int64 labels",
        }
    }
}

/// Objects that CPython shares (one object, so one memo entry) within a pickle of this layout.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Shared {
    /// Constant strings: module and class names, dict keys, dtype descriptors, byte orders.
    Str(&'static str),
    /// `bytes` of length 0 or 1 (CPython caches those: the `b'b'` typecode, empty arrays' data).
    SmallBytes(Vec<u8>),
    Global(&'static str, &'static str),
    /// Builtin dtypes are singletons.
    Dtype(&'static str),
}

/// The pickle opcodes this writer emits (see CPython's `pickletools` for their definitions).
mod op {
    pub const PROTO: u8 = 0x80;
    pub const FRAME: u8 = 0x95;
    pub const MEMOIZE: u8 = 0x94;
    pub const BINGET: u8 = b'h';
    pub const LONG_BINGET: u8 = b'j';
    pub const MARK: u8 = b'(';
    pub const STOP: u8 = b'.';
    pub const NONE: u8 = b'N';
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const BININT2: u8 = b'M';
    pub const LONG1: u8 = 0x8a;
    pub const BINFLOAT: u8 = b'G';
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE: u8 = b'X';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const BINBYTES: u8 = b'B';
    pub const BINBYTES8: u8 = 0x8e;
    pub const EMPTY_TUPLE: u8 = b')';
    pub const TUPLE: u8 = b't';
    pub const TUPLE1: u8 = 0x85;
    pub const EMPTY_LIST: u8 = b']';
    pub const APPEND: u8 = b'a';
    pub const APPENDS: u8 = b'e';
    pub const EMPTY_DICT: u8 = b'}';
    pub const SETITEMS: u8 = b'u';
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const REDUCE: u8 = b'R';
    pub const BUILD: u8 = b'b';
}

/// CPython's frame size target (protocol 4).
const FRAME_TARGET: usize = 64 * 1024;
/// CPython's batch size for APPENDS / SETITEMS.
const BATCH: usize = 1000;

/// A protocol-4 pickler for exactly the sAP layout, following CPython's `_pickle.c`: an opcode
/// boundary (frame commit at 64 KiB) before every object, every object memoised once, shared
/// objects ([`Shared`]) fetched from the memo afterwards, bytes of 64 KiB and more outside frames.
#[derive(Debug)]
struct Pickler {
    out: Vec<u8>,
    frame: Vec<u8>,
    memo_len: u32,
    shared: HashMap<Shared, u32>,
}

impl Pickler {
    fn new() -> Self {
        Self {
            out: vec![op::PROTO, 4],
            frame: Vec::new(),
            memo_len: 0,
            shared: HashMap::new(),
        }
    }

    fn commit(&mut self) {
        // Frames shorter than 4 bytes go without a header (CPython's FRAME_SIZE_MIN).
        if self.frame.len() >= 4 {
            self.out.push(op::FRAME);
            self.out
                .extend_from_slice(&(self.frame.len() as u64).to_le_bytes());
        }
        self.out.append(&mut self.frame);
    }

    /// The opcode boundary at the start of saving any object.
    fn boundary(&mut self) {
        if self.frame.len() >= FRAME_TARGET {
            self.commit();
        }
    }

    fn op(&mut self, o: u8) {
        self.frame.push(o);
    }

    fn memoize(&mut self, key: Option<Shared>) {
        self.op(op::MEMOIZE);
        if let Some(k) = key {
            self.shared.insert(k, self.memo_len);
        }
        self.memo_len += 1;
    }

    /// Emit a memo fetch when `key` was saved before.
    fn fetch(&mut self, key: &Shared) -> bool {
        let Some(&i) = self.shared.get(key) else {
            return false;
        };
        if let Ok(b) = u8::try_from(i) {
            self.frame.extend_from_slice(&[op::BINGET, b]);
        } else {
            self.op(op::LONG_BINGET);
            self.frame.extend_from_slice(&i.to_le_bytes());
        }
        true
    }

    fn none(&mut self) {
        self.boundary();
        self.op(op::NONE);
    }

    fn bool(&mut self, b: bool) {
        self.boundary();
        self.op(if b { op::NEWTRUE } else { op::NEWFALSE });
    }

    fn int(&mut self, v: i64) {
        self.boundary();
        if let Ok(b) = u8::try_from(v) {
            self.frame.extend_from_slice(&[op::BININT1, b]);
        } else if let Ok(h) = u16::try_from(v) {
            self.op(op::BININT2);
            self.frame.extend_from_slice(&h.to_le_bytes());
        } else if let Ok(w) = i32::try_from(v) {
            self.op(op::BININT);
            self.frame.extend_from_slice(&w.to_le_bytes());
        } else {
            // Minimal little-endian two's complement, as CPython's encode_long.
            let mut b = v.to_le_bytes().to_vec();
            while b.len() > 1 {
                let (last, prev) = (b[b.len() - 1], b[b.len() - 2]);
                if (last == 0 && prev & 0x80 == 0) || (last == 0xff && prev & 0x80 != 0) {
                    b.pop();
                } else {
                    break;
                }
            }
            self.frame.extend_from_slice(&[op::LONG1, b.len() as u8]);
            self.frame.extend_from_slice(&b);
        }
    }

    fn float(&mut self, v: f64) {
        self.boundary();
        self.op(op::BINFLOAT);
        self.frame.extend_from_slice(&v.to_be_bytes());
    }

    fn str(&mut self, s: &'static str) {
        self.boundary();
        let key = Shared::Str(s);
        if self.fetch(&key) {
            return;
        }
        let b = s.as_bytes();
        if let Ok(n) = u8::try_from(b.len()) {
            self.frame.extend_from_slice(&[op::SHORT_BINUNICODE, n]);
        } else {
            self.op(op::BINUNICODE);
            self.frame
                .extend_from_slice(&(b.len() as u32).to_le_bytes());
        }
        self.frame.extend_from_slice(b);
        self.memoize(Some(key));
    }

    fn bytes(&mut self, b: &[u8]) {
        self.boundary();
        let key = (b.len() <= 1).then(|| Shared::SmallBytes(b.to_vec()));
        if let Some(k) = &key {
            if self.fetch(k) {
                return;
            }
        }
        let n = b.len();
        if let Ok(s) = u8::try_from(n) {
            self.frame.extend_from_slice(&[op::SHORT_BINBYTES, s]);
            self.frame.extend_from_slice(b);
        } else if n >= FRAME_TARGET {
            // Large payloads end the frame and go unframed.
            self.commit();
            match u32::try_from(n) {
                Ok(w) => {
                    self.out.push(op::BINBYTES);
                    self.out.extend_from_slice(&w.to_le_bytes());
                }
                Err(_) => {
                    self.out.push(op::BINBYTES8);
                    self.out.extend_from_slice(&(n as u64).to_le_bytes());
                }
            }
            self.out.extend_from_slice(b);
        } else {
            self.op(op::BINBYTES);
            self.frame.extend_from_slice(&(n as u32).to_le_bytes());
            self.frame.extend_from_slice(b);
        }
        self.memoize(key);
    }

    fn global(&mut self, module: &'static str, name: &'static str) {
        self.boundary();
        let key = Shared::Global(module, name);
        if self.fetch(&key) {
            return;
        }
        self.str(module);
        self.str(name);
        self.op(op::STACK_GLOBAL);
        self.memoize(Some(key));
    }

    /// `numpy.dtype(descr, False, True)` with its state: `dtype.__reduce__`.
    fn dtype(&mut self, descr: &'static str) {
        self.boundary();
        let key = Shared::Dtype(descr);
        if self.fetch(&key) {
            return;
        }
        self.global("numpy", "dtype");
        self.boundary();
        self.str(descr);
        self.bool(false);
        self.bool(true);
        self.op(0x87); // TUPLE3
        self.memoize(None);
        self.op(op::REDUCE);
        self.memoize(Some(key));
        // (version 3, byte order, subarray, names, fields, elsize, alignment, flags)
        self.boundary();
        self.op(op::MARK);
        self.int(3);
        self.str(if descr.ends_with('1') { "|" } else { "<" });
        self.none();
        self.none();
        self.none();
        self.int(-1);
        self.int(-1);
        self.int(0);
        self.op(op::TUPLE);
        self.memoize(None);
        self.op(op::BUILD);
    }

    fn shape(&mut self, shape: &[usize]) {
        self.boundary();
        if shape.is_empty() {
            self.op(op::EMPTY_TUPLE);
            return;
        }
        if shape.len() > 3 {
            self.op(op::MARK);
        }
        for &d in shape {
            self.int(d as i64);
        }
        self.op(if shape.len() > 3 {
            op::TUPLE
        } else {
            op::TUPLE1 + shape.len() as u8 - 1
        });
        self.memoize(None);
    }

    /// A C-contiguous numpy array: `_reconstruct(ndarray, (0,), b'b')` + `BUILD (1, shape, dtype,
    /// False, data)`, as `ndarray.__reduce__`.
    fn array(&mut self, shape: &[usize], descr: &'static str, data: &[u8]) {
        self.boundary();
        self.global("numpy.core.multiarray", "_reconstruct");
        self.boundary();
        self.global("numpy", "ndarray");
        self.shape(&[0]);
        self.bytes(b"b");
        self.op(0x87); // TUPLE3
        self.memoize(None);
        self.op(op::REDUCE);
        self.memoize(None);
        self.boundary();
        self.op(op::MARK);
        self.int(1);
        self.shape(shape);
        self.dtype(descr);
        self.bool(false);
        self.bytes(data);
        self.op(op::TUPLE);
        self.memoize(None);
        self.op(op::BUILD);
    }

    /// A list, with CPython's batching: one item → APPEND, else MARK … APPENDS per 1000.
    fn list<T>(&mut self, v: &[T], mut save: impl FnMut(&mut Self, &T)) {
        self.boundary();
        self.op(op::EMPTY_LIST);
        self.memoize(None);
        if let [one] = v {
            save(self, one);
            self.op(op::APPEND);
            return;
        }
        for chunk in v.chunks(BATCH) {
            self.op(op::MARK);
            for x in chunk {
                save(self, x);
            }
            self.op(op::APPENDS);
        }
    }

    fn finish(mut self) -> Vec<u8> {
        self.op(op::STOP);
        self.commit();
        self.out
    }
}

/// One output as `(bboxes, scores, labels, None)`.
fn save_output(p: &mut Pickler, o: &StreamOutput, types: ArrayTypes) {
    let n = o.bboxes_ltrb.len();
    let (fdescr, idescr) = (
        if types.float32 { "f4" } else { "f8" },
        if types.int32 { "i4" } else { "i8" },
    );
    let floats = |v: &mut dyn Iterator<Item = f64>| -> Vec<u8> {
        if types.float32 {
            v.flat_map(|x| (x as f32).to_le_bytes()).collect()
        } else {
            v.flat_map(f64::to_le_bytes).collect()
        }
    };
    let boxes = floats(&mut o.bboxes_ltrb.iter().flatten().copied());
    let scores = floats(&mut o.scores.iter().copied());
    let labels: Vec<u8> = if types.int32 {
        o.labels
            .iter()
            .flat_map(|&l| (l as i32).to_le_bytes())
            .collect()
    } else {
        o.labels.iter().flat_map(|&l| l.to_le_bytes()).collect()
    };
    p.boundary();
    p.op(op::MARK);
    p.array(&[n, 4], fdescr, &boxes);
    p.array(&[o.scores.len()], fdescr, &scores);
    p.array(&[o.labels.len()], idescr, &labels);
    p.none();
    p.op(op::TUPLE);
    p.memoize(None);
}

/// The `<seq>.pkl` bytes of one sequence: `{results_parsed, timestamps, input_fidx, runtime}`
/// (`runtime` only when the outputs have one), arrays of `types`.
pub fn write_sequence_bytes(so: &SequenceOutputs, types: ArrayTypes) -> Vec<u8> {
    let mut p = Pickler::new();
    p.boundary();
    p.op(op::EMPTY_DICT);
    p.memoize(None);
    p.op(op::MARK);
    p.str("results_parsed");
    p.list(&so.results, |p, o| save_output(p, o, types));
    p.str("timestamps");
    p.list(&so.timestamps, |p, &t| p.float(t));
    p.str("input_fidx");
    p.list(&so.input_fidx, |p, &k| p.int(k));
    if let Some(r) = &so.runtime {
        p.str("runtime");
        p.list(r, |p, &t| p.float(t));
    }
    p.op(op::SETITEMS);
    p.finish()
}

/// What [`write_dir`] wrote.
#[derive(Debug, Clone)]
pub struct WriteReport {
    pub files: Vec<PathBuf>,
    pub types: ArrayTypes,
    /// Annotated sequences without outputs, written as empty files (upstream's evaluator needs a
    /// file per sequence).
    pub empty: Vec<String>,
}

/// Write `results` as an sAP results directory: `DIR/<seq>.pkl` for every sequence of `results`
/// and of `sequences` (the annotations'; those without outputs get an empty file), each written
/// atomically. The directory is created when missing.
pub fn write_dir(
    dir: &Path,
    results: &StreamResults,
    sequences: &[String],
) -> Result<WriteReport, CkptError> {
    let io = |source| CkptError::Io {
        path: dir.display().to_string(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let types = ArrayTypes::of(results);
    let empty_outputs = SequenceOutputs::default();
    let mut names: Vec<&String> = sequences.iter().collect();
    names.extend(results.keys().filter(|k| !sequences.contains(k)));
    let mut report = WriteReport {
        files: Vec::new(),
        types,
        empty: Vec::new(),
    };
    for name in names {
        check_name(name, dir)?;
        let so = results.get(name).unwrap_or_else(|| {
            report.empty.push(name.clone());
            &empty_outputs
        });
        let path = dir.join(format!("{name}.pkl"));
        write_atomic(&path, &write_sequence_bytes(so, types)).map_err(|source| CkptError::Io {
            path: path.display().to_string(),
            source,
        })?;
        report.files.push(path);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn output(boxes: Vec<[f64; 4]>, scores: Vec<f64>, labels: Vec<i64>) -> StreamOutput {
        StreamOutput {
            bboxes_ltrb: boxes,
            scores,
            labels,
        }
    }

    fn sample() -> SequenceOutputs {
        SequenceOutputs {
            timestamps: vec![0.05, 0.1 + 0.1 + 0.1, 1.5],
            input_fidx: vec![0, 3, 70_000],
            runtime: Some(vec![0.05, 0.02, 0.1]),
            results: vec![
                output(
                    vec![[1.5, 2.25, 30.0, 40.75], [0.0, 0.0, 1919.0, 1199.0]],
                    vec![0.5, 0.25],
                    vec![0, 7],
                ),
                output(Vec::new(), Vec::new(), Vec::new()),
                output(
                    vec![[655.38, 576.11, 997.69, 1186.7]],
                    vec![0.7403],
                    vec![2],
                ),
            ],
        }
    }

    #[test]
    fn round_trip_keeps_every_value() {
        let so = sample();
        let mut r = StreamResults::new();
        r.insert("s".into(), so.clone());
        let types = ArrayTypes::of(&r);
        assert!(!types.float32 && types.int32);
        let (back, notes) =
            read_sequence_bytes(&write_sequence_bytes(&so, types), "t").expect("read");
        assert_eq!(back, so);
        assert!(notes.is_empty());
        // float32 storage when every value is a float32.
        let mut so32 = so.clone();
        so32.results.truncate(2);
        so32.timestamps.truncate(2);
        so32.input_fidx.truncate(2);
        so32.runtime = None;
        let mut r = StreamResults::new();
        r.insert("s".into(), so32.clone());
        let types = ArrayTypes::of(&r);
        assert!(types.float32);
        let bytes = write_sequence_bytes(&so32, types);
        let (back, _) = read_sequence_bytes(&bytes, "t").expect("read");
        assert_eq!(back, so32);
    }

    #[test]
    fn big_outputs_use_several_frames_and_read_back() {
        // 5000 boxes: the box array's data (80 KB) goes outside frames; 3000 outputs need three
        // APPENDS batches.
        let many: Vec<[f64; 4]> = (0..5000)
            .map(|i| [f64::from(i), 1.0, f64::from(i) + 10.0, 20.0])
            .collect();
        let n = many.len();
        let mut so = SequenceOutputs {
            timestamps: (0..3000).map(|i| f64::from(i) / 30.0).collect(),
            input_fidx: (0..3000).collect(),
            runtime: None,
            results: vec![output(Vec::new(), Vec::new(), Vec::new()); 3000],
        };
        so.results[1] = output(many, vec![0.5; n], vec![1; n]);
        let types = ArrayTypes {
            float32: true,
            int32: true,
        };
        let bytes = write_sequence_bytes(&so, types);
        assert!(bytes.len() > 2 * FRAME_TARGET);
        let (back, _) = read_sequence_bytes(&bytes, "t").expect("read");
        assert_eq!(back, so);
    }

    #[test]
    fn big_endian_and_fortran_arrays_are_reordered() {
        // bboxes [2, 4] float64 big-endian in Fortran order; scores float64; labels int64.
        let rows = [[1.0f64, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]];
        let mut fortran = Vec::new();
        for c in 0..4 {
            for r in &rows {
                fortran.extend_from_slice(&r[c].to_be_bytes());
            }
        }
        let mut pk = vec![0x80, 2, b'}', b'(']; // protocol 2, EMPTY_DICT, MARK
        let arr = |pk: &mut Vec<u8>,
                   shape: &[u8],
                   descr: &[u8],
                   order: u8,
                   fortran: bool,
                   data: &[u8]| {
            pk.extend_from_slice(b"cnumpy.core.multiarray\n_reconstruct\n");
            pk.extend_from_slice(b"cnumpy\nndarray\nK\x00\x85C\x01b\x87R(K\x01");
            pk.push(b'(');
            for &d in shape {
                pk.extend_from_slice(&[b'K', d]);
            }
            pk.push(b't');
            pk.extend_from_slice(b"cnumpy\ndtype\n");
            pk.push(0x8c);
            pk.push(descr.len() as u8);
            pk.extend_from_slice(descr);
            pk.extend_from_slice(b"\x89\x88\x87R(K\x03\x8c\x01");
            pk.push(order);
            pk.extend_from_slice(b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb");
            pk.push(if fortran { 0x88 } else { 0x89 });
            pk.push(b'B');
            pk.extend_from_slice(&(data.len() as u32).to_le_bytes());
            pk.extend_from_slice(data);
            pk.extend_from_slice(b"tb");
        };
        pk.extend_from_slice(b"\x8c\x0eresults_parsed]((");
        arr(&mut pk, &[2, 4], b"f8", b'>', true, &fortran);
        let scores: Vec<u8> = [0.5f64, 0.25]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        arr(&mut pk, &[2], b"f8", b'>', false, &scores);
        let labels: Vec<u8> = [3i64, 4].iter().flat_map(|v| v.to_le_bytes()).collect();
        arr(&mut pk, &[2], b"i8", b'<', false, &labels);
        pk.extend_from_slice(b"Nte"); // masks None, TUPLE, APPENDS
        pk.extend_from_slice(b"\x8c\x0atimestamps]G\x3f\xb9\x99\x99\x99\x99\x99\x9aa");
        pk.extend_from_slice(b"\x8c\x0ainput_fidx]K\x00au.");
        let (so, _) = read_sequence_bytes(&pk, "t").expect("read");
        assert_eq!(so.results[0].bboxes_ltrb, rows.to_vec());
        assert_eq!(so.results[0].scores, vec![0.5, 0.25]);
        assert_eq!(so.results[0].labels, vec![3, 4]);
        assert_eq!(so.timestamps, vec![0.1]);
        assert_eq!(so.input_fidx, vec![0]);
        assert_eq!(so.runtime, None);
    }

    #[test]
    fn foreign_globals_are_refused_by_name() {
        // GLOBAL os.system, 'echo pwned', TUPLE1, REDUCE, STOP
        let mut pk = vec![0x80, 2];
        pk.extend_from_slice(b"cos\nsystem\n\x8c\x0aecho pwned\x85R.");
        match read_sequence_bytes(&pk, "evil.pkl") {
            Err(CkptError::ForbiddenNumpyGlobal { global, path }) => {
                assert_eq!(global, "os.system");
                assert_eq!(path, "evil.pkl");
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
        // The torch globals are not part of the numpy allowlist, nor numpy's others.
        for (m, n) in [
            ("torch._utils", "_rebuild_tensor_v2"),
            ("collections", "OrderedDict"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy", "frombuffer"),
            ("builtins", "eval"),
        ] {
            let mut pk = vec![0x80, 4, 0x8c, m.len() as u8];
            pk.extend_from_slice(m.as_bytes());
            pk.extend_from_slice(&[0x8c, n.len() as u8]);
            pk.extend_from_slice(n.as_bytes());
            pk.extend_from_slice(&[0x93, b'.']);
            let e = read_sequence_bytes(&pk, "evil.pkl").expect_err("refused");
            assert!(e.to_string().contains(&format!("`{m}.{n}`")), "{e}");
        }
        // And the checkpoint reader still refuses numpy.
        let mut pk = vec![0x80, 2];
        pk.extend_from_slice(b"cnumpy\ndtype\n.");
        assert_eq!(
            pickle::load(&pk).map(|_| ()),
            Err(PickleError::Forbidden("numpy.dtype".into()))
        );
    }

    #[test]
    fn malformed_files_are_errors_not_panics() {
        let mut r = StreamResults::new();
        r.insert("s".into(), sample());
        let bytes = write_sequence_bytes(&sample(), ArrayTypes::of(&r));
        for cut in [0, 1, 2, 11, 40, bytes.len() / 2, bytes.len() - 1] {
            assert!(read_sequence_bytes(&bytes[..cut], "cut.pkl").is_err());
        }
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        for _ in 0..500 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let mut b = bytes.clone();
            let at = (x as usize) % b.len();
            b[at] ^= (x >> 40) as u8 | 1;
            let _ = read_sequence_bytes(&b, "flipped.pkl");
        }
        // A dict without the keys, and a non-dict.
        let e = read_sequence_bytes(&[0x80, 4, b'}', b'.'], "x.pkl").expect_err("no keys");
        assert!(e.to_string().contains("results_parsed"), "{e}");
        let e = read_sequence_bytes(&[0x80, 4, b']', b'.'], "x.pkl").expect_err("list");
        assert!(e.to_string().contains("not a dict"), "{e}");
    }

    #[test]
    fn unsafe_sequence_names_are_refused() {
        let dir = std::env::temp_dir().join(format!("dyronet-sap-names-{}", std::process::id()));
        let mut r = StreamResults::new();
        r.insert("../evil".into(), SequenceOutputs::default());
        assert!(write_dir(&dir, &r, &[]).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
