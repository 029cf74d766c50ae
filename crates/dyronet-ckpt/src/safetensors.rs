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

/// Serialise tensors (in the given order) and string metadata as a safetensors file.
///
/// # Errors
/// When a tensor's byte length does not match its dtype and shape, or a name repeats.
pub fn to_bytes(
    tensors: &[(String, RawTensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, String> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert(
            "__metadata__".into(),
            serde_json::Value::Object(
                metadata
                    .iter()
                    .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
                    .collect(),
            ),
        );
    }
    let mut offset = 0usize;
    for (name, t) in tensors {
        let want = t.numel() * t.dtype.size();
        if t.data.len() != want {
            return Err(format!(
                "{name}: {} data bytes for {} {:?} ({want} expected)",
                t.data.len(),
                t.dtype.name(),
                t.shape
            ));
        }
        if name == "__metadata__" || header.contains_key(name) {
            return Err(format!("{name}: duplicate or reserved tensor name"));
        }
        header.insert(
            name.clone(),
            serde_json::json!({
                "dtype": t.dtype.name(),
                "shape": t.shape,
                "data_offsets": [offset, offset + want],
            }),
        );
        offset += want;
    }
    let mut h =
        serde_json::to_vec(&serde_json::Value::Object(header)).map_err(|e| e.to_string())?;
    // Pad the header with spaces to an 8-byte boundary (as the reference implementation does).
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + offset);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(&h);
    for (_, t) in tensors {
        out.extend_from_slice(&t.data);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_then_parse_round_trips() {
        let a = RawTensor::from_f32(vec![1.0, -2.5, 3.25, 0.0, 5.0, 6.0], vec![2, 3]);
        let b = RawTensor {
            dtype: DType::I64,
            shape: vec![2],
            data: [7i64, -9].iter().flat_map(|v| v.to_le_bytes()).collect(),
        };
        let mut meta = BTreeMap::new();
        meta.insert("iteration".to_string(), "42".to_string());
        let bytes = to_bytes(&[("w".into(), a.clone()), ("n".into(), b.clone())], &meta)
            .expect("serialise");
        assert_eq!(u64::from_le_bytes(bytes[..8].try_into().expect("8")) % 8, 0);
        let ck = parse(&bytes, "mem").expect("parse");
        assert_eq!(ck.get("w"), Some(&a));
        assert_eq!(ck.get("n"), Some(&b));
        assert_eq!(ck.meta.get("iteration").map(String::as_str), Some("42"));
        // Inconsistent sizes are refused.
        let bad = RawTensor {
            dtype: DType::F32,
            shape: vec![3],
            data: vec![0; 8],
        };
        assert!(to_bytes(&[("x".into(), bad)], &BTreeMap::new()).is_err());
        assert!(to_bytes(
            &[("x".into(), a.clone()), ("x".into(), a)],
            &BTreeMap::new()
        )
        .is_err());
    }
}
