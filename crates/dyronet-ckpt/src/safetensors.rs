//! The safetensors format: u64 little-endian header length, a JSON header
//! `{name: {dtype, shape, data_offsets: [begin, end]}, "__metadata__": {...}}`, then the data.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::{fmt_err, Checkpoint, CkptError, DType, Format, RawTensor};

#[derive(Deserialize)]
struct Entry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: [usize; 2],
}

fn dtype(s: &str) -> Option<DType> {
    Some(match s {
        "F64" => DType::F64,
        "F32" => DType::F32,
        "F16" => DType::F16,
        "BF16" => DType::BF16,
        "I64" => DType::I64,
        "I32" => DType::I32,
        "I16" => DType::I16,
        "I8" => DType::I8,
        "U8" => DType::U8,
        "BOOL" => DType::Bool,
        _ => return None,
    })
}

/// Parse a safetensors file. Tensors come out in data order (the header's JSON object is unordered).
pub fn parse(bytes: &[u8], origin: &str) -> Result<Checkpoint, CkptError> {
    if bytes.len() < 8 {
        return Err(fmt_err(origin, "too short for a safetensors file"));
    }
    let mut l = [0u8; 8];
    l.copy_from_slice(&bytes[..8]);
    let n = usize::try_from(u64::from_le_bytes(l)).unwrap_or(usize::MAX);
    let Some(header) = bytes.get(8..8usize.saturating_add(n)) else {
        return Err(fmt_err(
            origin,
            format!("safetensors header of {n} bytes exceeds the file (truncated?)"),
        ));
    };
    let data = &bytes[8 + n..];
    let raw: BTreeMap<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| fmt_err(origin, format!("bad safetensors header: {e}")))?;
    let mut meta = BTreeMap::new();
    let mut tensors = Vec::new();
    for (name, v) in raw {
        if name == "__metadata__" {
            if let Some(m) = v.as_object() {
                meta.extend(m.iter().map(|(k, v)| {
                    (
                        k.clone(),
                        v.as_str().map_or_else(|| v.to_string(), str::to_string),
                    )
                }));
            }
            continue;
        }
        let e: Entry = serde_json::from_value(v)
            .map_err(|e| fmt_err(origin, format!("tensor {name}: {e}")))?;
        let dt = dtype(&e.dtype).ok_or_else(|| {
            fmt_err(
                origin,
                format!("tensor {name}: unsupported dtype {}", e.dtype),
            )
        })?;
        let [b, end] = e.data_offsets;
        let numel = e.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let want = numel.and_then(|x| x.checked_mul(dt.size()));
        if b > end || end > data.len() || want != Some(end - b) {
            return Err(fmt_err(origin, format!("tensor {name}: data_offsets {:?} do not fit shape {:?} / the file (truncated?)", e.data_offsets, e.shape)));
        }
        tensors.push((
            b,
            name,
            RawTensor {
                dtype: dt,
                shape: e.shape,
                data: data[b..end].to_vec(),
            },
        ));
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    Ok(Checkpoint {
        format: Format::Safetensors,
        tensors: tensors.into_iter().map(|(_, n, t)| (n, t)).collect(),
        meta,
    })
}
