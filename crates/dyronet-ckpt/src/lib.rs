//! Safe reading of PyTorch checkpoints, framework-free.
//!
//! * `.pth` written by `torch.save` (zip format, PyTorch ≥ 1.6): `archive/data.pkl` is unpickled by
//!   a **restricted** pickle machine ([`pickle`]) that only knows plain data (ints, floats,
//!   strings, tuples, lists, dicts) and an allowlist of globals needed to rebuild tensors
//!   (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`, `torch._utils._rebuild_parameter`,
//!   the `torch.*Storage` types). Any other global is rejected with an error naming it: loading never
//!   executes anything from the file. Storages come from `archive/data/<key>`.
//! * `.safetensors`.
//! * The sAP toolkit's per-sequence streaming results (`<seq>.pkl`, numpy arrays inside): read by
//!   the same restricted machine with the numpy allowlist only, and written ([`sap`]).
//!
//! The result is a [`Checkpoint`]: named tensors ([`RawTensor`]: dtype, shape, contiguous
//! little-endian bytes) in file order, plus the container's scalar metadata (`start_epoch`, ...).
//! Upstream trainers save `{"start_epoch", "model": state_dict, "optimizer", "best_ap"}`; a bare
//! state_dict works too.

pub mod pickle;
pub mod safetensors;
pub mod sap;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use half::slice::HalfFloatSliceExt;
use serde::Serialize;

/// Element types of stored tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum DType {
    F64,
    F32,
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
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }

    /// The safetensors / numpy-style short name (`F32`, `I64`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::F64 => "F64",
            Self::F32 => "F32",
            Self::F16 => "F16",
            Self::BF16 => "BF16",
            Self::I64 => "I64",
            Self::I32 => "I32",
            Self::I16 => "I16",
            Self::I8 => "I8",
            Self::U8 => "U8",
            Self::Bool => "BOOL",
        }
    }

    /// The PyTorch name as manifests write it (`float32`, `int64`, ...).
    pub fn torch_name(self) -> &'static str {
        match self {
            Self::F64 => "float64",
            Self::F32 => "float32",
            Self::F16 => "float16",
            Self::BF16 => "bfloat16",
            Self::I64 => "int64",
            Self::I32 => "int32",
            Self::I16 => "int16",
            Self::I8 => "int8",
            Self::U8 => "uint8",
            Self::Bool => "bool",
        }
    }
}

/// A tensor as stored: dtype, shape and contiguous (row-major) little-endian bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl RawTensor {
    /// A float32 tensor of `shape` from row-major values.
    ///
    /// # Panics
    /// When the number of values does not match the shape.
    pub fn from_f32(values: Vec<f32>, shape: Vec<usize>) -> Self {
        assert_eq!(
            values.len(),
            shape.iter().product::<usize>(),
            "values vs shape"
        );
        Self {
            dtype: DType::F32,
            shape,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// A floating-point tensor (f32, f64, f16, bf16)?
    pub fn is_float(&self) -> bool {
        matches!(
            self.dtype,
            DType::F32 | DType::F64 | DType::F16 | DType::BF16
        )
    }

    /// This tensor with its floating-point values stored as `dtype` (F32 or F16); integer and
    /// boolean tensors are returned unchanged.
    pub fn with_float_dtype(&self, dtype: DType) -> Self {
        let is_float = matches!(
            self.dtype,
            DType::F32 | DType::F64 | DType::F16 | DType::BF16
        );
        if !is_float || self.dtype == dtype {
            return self.clone();
        }
        let v = self.to_f32();
        let data = match dtype {
            DType::F16 => {
                let mut h = vec![half::f16::ZERO; v.len()];
                h.convert_from_f32_slice(&v);
                h.iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            _ => return Self::from_f32(v, self.shape.clone()),
        };
        Self {
            dtype,
            shape: self.shape.clone(),
            data,
        }
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values as f32 (F32 as is; F64, F16, BF16 and integers converted).
    pub fn to_f32(&self) -> Vec<f32> {
        let d = &self.data;
        match self.dtype {
            DType::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            DType::F16 => d
                .chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            DType::BF16 => d
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            DType::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
                .collect(),
            DType::I16 => d
                .chunks_exact(2)
                .map(|c| f32::from(i16::from_le_bytes([c[0], c[1]])))
                .collect(),
            DType::I8 => d.iter().map(|&b| f32::from(b as i8)).collect(),
            DType::U8 | DType::Bool => d.iter().map(|&b| f32::from(b)).collect(),
        }
    }
}

/// IEEE half precision bits of `x`, rounded to nearest, ties to even (overflow → ±inf, NaN kept
/// quiet), as `torch.Tensor.half()` converts. The `half` crate does the conversion (F16C
/// instructions where the CPU has them, the same rounding in software otherwise); the tests below
/// pin the rounding cases and the round trip of every half value.
pub fn f32_to_f16(x: f32) -> u16 {
    half::f16::from_f32(x).to_bits()
}

fn f16_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

/// Where the tensors came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum Format {
    /// `torch.save` zip; `container` is the key the state_dict sat under (`"model"`), or `None`
    /// for a bare state_dict.
    Pth {
        container: Option<String>,
    },
    Safetensors,
}

/// A loaded checkpoint: the state_dict's tensors in file order plus scalar metadata.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub format: Format,
    pub tensors: Vec<(String, RawTensor)>,
    /// Other top-level entries rendered as short text (`start_epoch`, `best_ap`, `optimizer: ...`).
    pub meta: BTreeMap<String, String>,
}

impl Checkpoint {
    pub fn get(&self, key: &str) -> Option<&RawTensor> {
        self.tensors.iter().find(|(k, _)| k == key).map(|(_, t)| t)
    }

    /// Number of elements over all floating-point tensors (the usual "parameter count",
    /// BatchNorm running statistics included, `num_batches_tracked` excluded).
    pub fn num_float_elements(&self) -> usize {
        self.tensors
            .iter()
            .filter(|(_, t)| matches!(t.dtype, DType::F32 | DType::F64 | DType::F16 | DType::BF16))
            .map(|(_, t)| t.numel())
            .sum()
    }
}

/// Everything that can go wrong reading a checkpoint; messages name the file.
#[derive(Debug, thiserror::Error)]
pub enum CkptError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: refusing to load: the pickle references the global `{global}`, which is not a tensor-rebuild function (only plain data, collections.OrderedDict, torch._utils._rebuild_tensor_v2 / _rebuild_parameter and torch.*Storage are allowed; loading must never run code from the file)")]
    ForbiddenGlobal { path: String, global: String },
    #[error("{path}: refusing to load: the pickle references the global `{global}`, which is not a numpy array-rebuild function (only plain data, numpy.core.multiarray._reconstruct, numpy.ndarray and numpy.dtype are allowed; loading must never run code from the file)")]
    ForbiddenNumpyGlobal { path: String, global: String },
}

/// Read a `.pth` or `.safetensors` file (detected from its content, not its name).
pub fn read(path: &Path) -> Result<Checkpoint, CkptError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CkptError::Io {
        path: p.clone(),
        source,
    })?;
    read_bytes(&bytes, &p)
}

/// [`read`] from memory; `origin` names the data in messages.
pub fn read_bytes(bytes: &[u8], origin: &str) -> Result<Checkpoint, CkptError> {
    if bytes.starts_with(b"PK\x03\x04") {
        read_pth(bytes, origin)
    } else if bytes.len() >= 9 && bytes[8] == b'{' {
        safetensors::parse(bytes, origin)
    } else if bytes.starts_with(&[0x80]) || bytes.starts_with(&[0x8a, 0x0a]) {
        Err(fmt_err(origin, "this is a legacy (pre-1.6, non-zip) torch.save file; re-save it with a current PyTorch (torch.save(torch.load(f), f))"))
    } else {
        Err(fmt_err(
            origin,
            "not a checkpoint: neither a torch.save zip (.pth) nor a safetensors file",
        ))
    }
}

pub(crate) fn fmt_err(origin: &str, m: impl Into<String>) -> CkptError {
    CkptError::Format {
        path: origin.to_string(),
        message: m.into(),
    }
}

fn read_pth(bytes: &[u8], origin: &str) -> Result<Checkpoint, CkptError> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| fmt_err(origin, format!("broken zip archive: {e}")))?;
    let pkl_name = z
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .find(|n| n.ends_with("/data.pkl") || n == "data.pkl")
        .ok_or_else(|| {
            fmt_err(
                origin,
                "zip archive without data.pkl: not a torch.save file",
            )
        })?;
    let prefix = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_string();
    if let Ok(mut f) = z.by_name(&format!("{prefix}byteorder")) {
        let mut s = String::new();
        let _ = f.read_to_string(&mut s);
        if s.trim() != "little" && !s.trim().is_empty() {
            return Err(fmt_err(
                origin,
                format!(
                    "byteorder {:?} is not supported (only little-endian)",
                    s.trim()
                ),
            ));
        }
    }
    let pkl = read_entry(&mut z, &pkl_name, origin)?;
    let root = pickle::load(&pkl).map_err(|e| match e {
        pickle::PickleError::Forbidden(global) => CkptError::ForbiddenGlobal {
            path: origin.to_string(),
            global,
        },
        pickle::PickleError::Malformed { offset, message } => {
            fmt_err(origin, format!("data.pkl offset {offset}: {message}"))
        }
    })?;
    let (container, dict, meta) = pickle::state_dict_of(&root).map_err(|m| fmt_err(origin, m))?;
    let mut storages: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    let mut tensors = Vec::with_capacity(dict.len());
    for (name, t) in dict {
        if !storages.contains_key(&t.storage_key) {
            let data = read_entry(&mut z, &format!("{prefix}data/{}", t.storage_key), origin)?;
            storages.insert(t.storage_key.clone(), data);
        }
        let storage = &storages[&t.storage_key];
        let raw = t
            .materialize(storage)
            .map_err(|m| fmt_err(origin, format!("tensor {name}: {m}")))?;
        tensors.push((name, raw));
    }
    Ok(Checkpoint {
        format: Format::Pth { container },
        tensors,
        meta,
    })
}

fn read_entry(
    z: &mut zip::ZipArchive<std::io::Cursor<&[u8]>>,
    name: &str,
    origin: &str,
) -> Result<Vec<u8>, CkptError> {
    let mut f = z
        .by_name(name)
        .map_err(|e| fmt_err(origin, format!("missing zip entry {name}: {e}")))?;
    let mut out = Vec::with_capacity(usize::try_from(f.size()).unwrap_or(0).min(1 << 30));
    f.read_to_end(&mut out).map_err(|e| {
        fmt_err(
            origin,
            format!("cannot read zip entry {name} (truncated file?): {e}"),
        )
    })?;
    Ok(out)
}

/// Write `bytes` to `path` atomically: a temporary file in the same directory, flushed and
/// fsynced, then renamed over `path`. A crash leaves either the old file or the new one, never a
/// partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// [`write_atomic`] with the content streamed by `write` into the temporary file.
fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::other(format!("{}: not a file path", path.display())))?;
    let tmp = dir.unwrap_or(Path::new(".")).join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        write(&mut f)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path)?;
    if let Some(d) = dir {
        // Persist the rename itself (best effort: not every filesystem supports it).
        if let Ok(f) = std::fs::File::open(d) {
            let _ = f.sync_all();
        }
    }
    Ok(())
}

/// Write tensors and metadata as a `.safetensors` file, atomically (as [`write_atomic`]).
///
/// The tensors' bytes are streamed into the file after the header rather than assembled in one
/// buffer first: on a 213 MB checkpoint that saves ~110 ms of allocation and copying (the
/// `safetensors` crate's `serialize_to_file` streams too; `bench/results/safetensors.md`).
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, RawTensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<(), CkptError> {
    use std::io::Write;
    let (prefix, _) = safetensors::prefix(tensors, metadata)
        .map_err(|m| fmt_err(&path.display().to_string(), m))?;
    write_atomic_with(path, |f| {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
        w.write_all(&prefix)?;
        for (_, t) in tensors {
            w.write_all(&t.data)?;
        }
        w.flush()
    })
    .map_err(|source| CkptError::Io {
        path: path.display().to_string(),
        source,
    })
}

#[cfg(test)]
mod half_tests {
    use super::*;

    /// Every finite and infinite half value survives f16 → f32 → f16 (NaNs stay NaN).
    #[test]
    fn every_half_round_trips() {
        for h in 0..=u16::MAX {
            let x = f16_to_f32(h);
            let back = f32_to_f16(x);
            if x.is_nan() {
                assert!(f16_to_f32(back).is_nan(), "{h:#06x}");
            } else {
                assert_eq!(back, h, "{h:#06x} -> {x} -> {back:#06x}");
            }
        }
    }

    /// Round to nearest, ties to even; overflow to inf; underflow to (signed) zero.
    #[test]
    fn rounding_cases() {
        let ulp = 2f32.powi(-10);
        assert_eq!(f32_to_f16(1.0 + ulp / 2.0), 0x3c00); // tie → even (1.0)
        assert_eq!(f32_to_f16(1.0 + 1.5 * ulp), 0x3c02); // tie → even (1 + 2 ulp)
        assert_eq!(f32_to_f16(1.0 + 0.51 * ulp), 0x3c01);
        assert_eq!(f32_to_f16(65504.0), 0x7bff);
        assert_eq!(f32_to_f16(65519.0), 0x7bff);
        assert_eq!(f32_to_f16(65520.0), 0x7c00);
        assert_eq!(f32_to_f16(-1e10), 0xfc00);
        assert_eq!(f32_to_f16(2f32.powi(-24)), 0x0001); // smallest subnormal
        assert_eq!(f32_to_f16(2f32.powi(-25)), 0x0000); // tie → even (0)
        assert_eq!(f32_to_f16(1.5 * 2f32.powi(-24)), 0x0002); // tie → even
        assert_eq!(f32_to_f16(-1e-30), 0x8000);
        assert_eq!(f32_to_f16(2f32.powi(-14) * (1.0 - 2f32.powi(-12))), 0x0400);
        // rounds up to normal
    }

    /// The bulk (SIMD where available) path of `with_float_dtype` gives the same bits as the
    /// scalar conversion, on every rounding boundary and a spread of f32 bit patterns.
    #[test]
    fn bulk_conversion_matches_scalar() {
        let mut v: Vec<f32> = (0..=u16::MAX)
            .flat_map(|h| {
                let x = f16_to_f32(h);
                let b = x.to_bits();
                [
                    x,
                    f32::from_bits(b.wrapping_add(1 << 12)),
                    f32::from_bits(b | 0x1fff),
                ]
            })
            .collect();
        let mut s = 0x9e37_79b9u32;
        for _ in 0..100_000 {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            v.push(f32::from_bits(s));
        }
        let t = RawTensor::from_f32(v.clone(), vec![v.len()]).with_float_dtype(DType::F16);
        for (x, c) in v.iter().zip(t.data.chunks_exact(2)) {
            let got = u16::from_le_bytes([c[0], c[1]]);
            if x.is_nan() {
                assert!(f16_to_f32(got).is_nan(), "{x}");
            } else {
                assert_eq!(got, f32_to_f16(*x), "{x} ({:#010x})", x.to_bits());
            }
        }
    }

    #[test]
    fn bf16_to_f32_is_the_upper_half() {
        let t = RawTensor {
            dtype: DType::BF16,
            shape: vec![4],
            data: [0x3f80u16, 0xc040, 0x7f80, 0x0001]
                .iter()
                .flat_map(|h| h.to_le_bytes())
                .collect(),
        };
        let v = t.to_f32();
        assert_eq!(v[..3], [1.0, -3.0, f32::INFINITY]);
        assert_eq!(v[3].to_bits(), 0x0001_0000);
    }

    #[test]
    fn with_float_dtype_keeps_integers() {
        let f = RawTensor::from_f32(vec![0.1, -2.5, 3.0], vec![3]);
        let h = f.with_float_dtype(DType::F16);
        assert_eq!((h.dtype, h.data.len()), (DType::F16, 6));
        assert_eq!(h.to_f32()[1..], [-2.5, 3.0]);
        assert!((h.to_f32()[0] - 0.1).abs() < 1e-4);
        let i = RawTensor {
            dtype: DType::I64,
            shape: vec![],
            data: 7i64.to_le_bytes().to_vec(),
        };
        assert_eq!(i.with_float_dtype(DType::F16).dtype, DType::I64);
    }
}

#[cfg(test)]
mod write_tests {
    use super::*;

    /// The streamed file is exactly `safetensors::to_bytes`, and no temporary file is left.
    #[test]
    fn streamed_write_equals_to_bytes() {
        let dir = std::env::temp_dir().join(format!("dyronet-ckpt-write-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let path = dir.join("w.safetensors");
        let t = vec![
            (
                "a".to_string(),
                RawTensor::from_f32(vec![1.0; 300_000], vec![300_000]),
            ),
            (
                "b".to_string(),
                RawTensor::from_f32(vec![2.0, 3.0], vec![2]),
            ),
        ];
        let meta = BTreeMap::from([("epoch".to_string(), "3".to_string())]);
        write_safetensors(&path, &t, &meta).expect("write");
        let want = safetensors::to_bytes(&t, &meta).expect("bytes");
        assert_eq!(std::fs::read(&path).expect("read"), want);
        let left: Vec<_> = std::fs::read_dir(&dir).expect("ls").collect();
        assert_eq!(left.len(), 1);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
