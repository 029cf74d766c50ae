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
///
/// Hand-written rather than the `safetensors` crate's reader: the same speed (measured in
/// `bench/results/safetensors.md`; copying the data into owned tensors dominates), the same
/// checks (offsets fit the shape and dtype, no holes, overlaps or trailing bytes), and errors that
/// name the file and the tensor (the crate says "invalid shape, data type, or offset for tensor"
/// without naming it). Non-string metadata values are kept as their JSON text.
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
    // The format forbids holes, overlaps and unindexed trailing bytes in the data section (the
    // reference reader refuses such files too: they could hide a second payload).
    let mut end = 0usize;
    for (b, name, t) in &tensors {
        if *b != end {
            return Err(fmt_err(
                origin,
                format!(
                    "tensor {name}: data starts at byte {b} of the data section but the previous tensor ends at {end} ({}; the safetensors format forbids both)",
                    if *b > end { "a hole" } else { "overlapping tensors" }
                ),
            ));
        }
        end = b + t.data.len();
    }
    if end != data.len() {
        return Err(fmt_err(
            origin,
            format!(
                "{} bytes after the last tensor in the data section (the safetensors format forbids unindexed bytes; truncated header or a corrupt file?)",
                data.len() - end
            ),
        ));
    }
    Ok(Checkpoint {
        format: Format::Safetensors,
        tensors: tensors.into_iter().map(|(_, n, t)| (n, t)).collect(),
        meta,
    })
}

/// Serialise tensors (in the given order) and string metadata as a safetensors file.
///
/// The header is laid out as the reference implementation (the `safetensors` crate, which
/// Python's `safetensors.torch.save_file` calls) writes it: `__metadata__` first, then one entry per
/// tensor in data order with the fields `dtype`, `shape`, `data_offsets`, no whitespace, padded
/// with spaces to a multiple of 8 bytes. For the same tensor order and at most one metadata key the
/// file is byte-identical to the crate's (`bench/safetensors.sh` checks it).
///
/// Hand-written rather than the crate's `serialize`, for reasons measured in
/// `bench/results/safetensors.md` (same speed either way, the copy dominates): the crate re-sorts
/// the tensors by dtype and name, losing the state_dict order that `weights convert` and `inspect`
/// keep; it writes the metadata from a `HashMap`, so a checkpoint with two or more metadata keys
/// gets different bytes on every run, where these are reproducible (metadata sorted by key); and
/// its errors do not name the tensor.
///
/// # Errors
/// When a tensor's byte length does not match its dtype and shape, or a name repeats.
pub fn to_bytes(
    tensors: &[(String, RawTensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, String> {
    let (mut out, data_len) = prefix(tensors, metadata)?;
    out.reserve_exact(data_len);
    for (_, t) in tensors {
        out.extend_from_slice(&t.data);
    }
    Ok(out)
}

/// The file up to the data section (u64 header length, padded header) and the data section's
/// length; the data section is every tensor's bytes in the given order. Checks as [`to_bytes`].
pub fn prefix(
    tensors: &[(String, RawTensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<(Vec<u8>, usize), String> {
    let json = |s: &str| serde_json::to_string(s).map_err(|e| e.to_string());
    let mut h = String::from("{");
    if !metadata.is_empty() {
        h.push_str("\"__metadata__\":{");
        for (i, (k, v)) in metadata.iter().enumerate() {
            if i > 0 {
                h.push(',');
            }
            h.push_str(&format!("{}:{}", json(k)?, json(v)?));
        }
        h.push('}');
    }
    let mut seen = std::collections::BTreeSet::new();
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
        if name == "__metadata__" || !seen.insert(name.as_str()) {
            return Err(format!("{name}: duplicate or reserved tensor name"));
        }
        if h.len() > 1 {
            h.push(',');
        }
        let shape: Vec<String> = t.shape.iter().map(usize::to_string).collect();
        h.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{}]}}",
            json(name)?,
            t.dtype.name(),
            shape.join(","),
            offset + want
        ));
        offset += want;
    }
    h.push('}');
    let mut h = h.into_bytes();
    // Pad the header with spaces to an 8-byte boundary (as the reference implementation does).
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + h.len());
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(&h);
    Ok((out, offset))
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

    fn sample() -> Vec<(String, RawTensor)> {
        vec![
            (
                "b.w\"x".into(),
                RawTensor::from_f32(vec![1.0, 2.0, 3.0, 4.0], vec![2, 1, 2]),
            ),
            (
                "a.n".into(),
                RawTensor {
                    dtype: DType::I64,
                    shape: vec![],
                    data: 5i64.to_le_bytes().to_vec(),
                },
            ),
            (
                "c.h".into(),
                RawTensor {
                    dtype: DType::BF16,
                    shape: vec![3],
                    data: vec![0, 0x3f, 0, 0x40, 0x80, 0xbf],
                },
            ),
            (
                "d.empty".into(),
                RawTensor {
                    dtype: DType::F16,
                    shape: vec![0, 4],
                    data: vec![],
                },
            ),
        ]
    }

    /// Same order, one metadata key: byte-identical to the reference implementation.
    #[test]
    fn bytes_match_the_reference_crate() {
        let mut t = sample();
        // The crate writes in its own order (dtype alignment descending, then name): use it.
        t.sort_by(|(ln, l), (rn, r)| {
            let rank = |d: DType| match d {
                DType::I64 => 0,
                DType::F32 => 1,
                DType::BF16 => 2,
                _ => 3,
            };
            rank(l.dtype).cmp(&rank(r.dtype)).then(ln.cmp(rn))
        });
        let st = |d: DType| match d {
            DType::I64 => ::safetensors::Dtype::I64,
            DType::F32 => ::safetensors::Dtype::F32,
            DType::BF16 => ::safetensors::Dtype::BF16,
            _ => ::safetensors::Dtype::F16,
        };
        let views: Vec<(String, ::safetensors::tensor::TensorView<'_>)> = t
            .iter()
            .map(|(n, r)| {
                let v =
                    ::safetensors::tensor::TensorView::new(st(r.dtype), r.shape.clone(), &r.data)
                        .expect("view");
                (n.clone(), v)
            })
            .collect();
        for meta in [
            BTreeMap::new(),
            BTreeMap::from([("k\"1".to_string(), "v\n".to_string())]),
        ] {
            let hm = (!meta.is_empty())
                .then(|| meta.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
            let theirs = ::safetensors::serialize(views.clone(), hm).expect("serialize");
            assert_eq!(to_bytes(&t, &meta).expect("ours"), theirs);
        }
    }

    /// Holes, overlaps and trailing bytes in the data section are refused, naming the problem.
    #[test]
    fn data_section_must_be_fully_indexed() {
        let good = to_bytes(&sample(), &BTreeMap::new()).expect("bytes");
        assert_eq!(parse(&good, "m").expect("parse").tensors.len(), 4);
        let mut trailing = good.clone();
        trailing.extend_from_slice(&[0; 8]);
        let e = parse(&trailing, "m").expect_err("trailing").to_string();
        assert!(e.contains("8 bytes after the last tensor"), "{e}");
        let n = u64::from_le_bytes(good[..8].try_into().expect("8")) as usize;
        let header = std::str::from_utf8(&good[8..8 + n]).expect("utf8");
        // Move the I64 scalar 8 bytes further: a hole before it, and the file is 8 bytes longer.
        let moved = header.replacen("[16,24]", "[24,32]", 1);
        assert_ne!(moved, header);
        let mut b = (moved.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(moved.as_bytes());
        b.extend_from_slice(&good[8 + n..8 + n + 16]);
        b.extend_from_slice(&[0; 8]);
        b.extend_from_slice(&good[8 + n + 16..]);
        let e = parse(&b, "m").expect_err("hole").to_string();
        assert!(e.contains("a hole"), "{e}");
        let overlap = header.replacen("[16,24]", "[8,16]", 1);
        let mut b = (overlap.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(overlap.as_bytes());
        b.extend_from_slice(&good[8 + n..]);
        let e = parse(&b, "m").expect_err("overlap").to_string();
        assert!(
            e.contains("overlapping") || e.contains("bytes after"),
            "{e}"
        );
    }
}
