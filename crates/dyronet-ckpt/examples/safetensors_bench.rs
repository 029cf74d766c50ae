//! Side-by-side of dyronet-ckpt's safetensors reader/writer and the `safetensors` crate (a
//! current release, a dev-dependency only): read and write times, and whether both sides give the
//! same tensors / bytes. Run by `bench/safetensors.sh`; prints one JSON object per line.
//!
//!   safetensors_bench [--size-mb N] [--repeat R] [--dir TMPDIR] [FILE.safetensors ...]
//!
//! The synthetic checkpoint is YOLOX-like (conv weights, BatchNorm vectors, `num_batches_tracked`
//! int64 scalars) in f32, plus f16 and bf16 copies of some weights, in state_dict order, with
//! string metadata. Timings: median and minimum of R runs, file in the page cache.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use dyronet_ckpt::{DType, RawTensor};

fn st_dtype(d: DType) -> safetensors::Dtype {
    use safetensors::Dtype as S;
    match d {
        DType::F64 => S::F64,
        DType::F32 => S::F32,
        DType::F16 => S::F16,
        DType::BF16 => S::BF16,
        DType::I64 => S::I64,
        DType::I32 => S::I32,
        DType::I16 => S::I16,
        DType::I8 => S::I8,
        DType::U8 => S::U8,
        DType::Bool => S::BOOL,
    }
}

fn our_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::F64 => DType::F64,
        S::F32 => DType::F32,
        S::F16 => DType::F16,
        S::BF16 => DType::BF16,
        S::I64 => DType::I64,
        S::I32 => DType::I32,
        S::I16 => DType::I16,
        S::I8 => DType::I8,
        S::U8 => DType::U8,
        S::BOOL => DType::Bool,
        _ => return None,
    })
}

/// Owned named tensors in data order, and the string metadata.
type Tensors = (Vec<(String, RawTensor)>, BTreeMap<String, String>);

/// The crate's reader: owned tensors in data order + metadata, what ours produces.
fn crate_read(bytes: &[u8]) -> Result<Tensors, String> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let (_, md) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let mut v: Vec<(usize, String, RawTensor)> = Vec::with_capacity(st.len());
    for name in st.names() {
        let info = md.info(name).ok_or("missing info")?;
        let t = st.tensor(name).map_err(|e| e.to_string())?;
        let dtype = our_dtype(t.dtype()).ok_or_else(|| format!("{name}: dtype {:?}", t.dtype()))?;
        v.push((
            info.data_offsets.0,
            name.to_string(),
            RawTensor {
                dtype,
                shape: t.shape().to_vec(),
                data: t.data().to_vec(),
            },
        ));
    }
    v.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let meta = md
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    Ok((v.into_iter().map(|(_, n, t)| (n, t)).collect(), meta))
}

fn crate_views(
    tensors: &[(String, RawTensor)],
) -> Vec<(String, safetensors::tensor::TensorView<'_>)> {
    tensors
        .iter()
        .map(|(n, t)| {
            let v =
                safetensors::tensor::TensorView::new(st_dtype(t.dtype), t.shape.clone(), &t.data)
                    .expect("view");
            (n.clone(), v)
        })
        .collect()
}

fn crate_meta(m: &BTreeMap<String, String>) -> Option<HashMap<String, String>> {
    (!m.is_empty()).then(|| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
}

/// Deterministic pseudo-random bytes (xorshift), so the data is not trivially compressible.
fn fill(n: usize, seed: &mut u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(n + 8);
    while out.len() < n {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        // Keep floats finite: clear the top exponent bit of every 4-byte word.
        out.extend_from_slice(&(*seed & 0x3fff_ffff_3fff_ffff).to_le_bytes());
    }
    out.truncate(n);
    out
}

fn synthetic(size_mb: usize) -> Vec<(String, RawTensor)> {
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut out = Vec::new();
    let mut bytes = 0usize;
    let target = size_mb * 1_000_000;
    let mut i = 0usize;
    while bytes < target {
        let c = [64usize, 128, 256, 512][i % 4];
        let p = format!("backbone.backbone.dark{}.{}.conv", 2 + i % 4, i);
        let w = RawTensor {
            dtype: DType::F32,
            shape: vec![c, c, 3, 3],
            data: fill(c * c * 9 * 4, &mut seed),
        };
        bytes += w.data.len();
        if i.is_multiple_of(5) {
            let h = RawTensor {
                dtype: DType::F16,
                shape: w.shape.clone(),
                data: fill(c * c * 9 * 2, &mut seed),
            };
            let b = RawTensor {
                dtype: DType::BF16,
                shape: w.shape.clone(),
                data: fill(c * c * 9 * 2, &mut seed),
            };
            bytes += h.data.len() + b.data.len();
            out.push((format!("{p}.weight_f16"), h));
            out.push((format!("{p}.weight_bf16"), b));
        }
        out.push((format!("{p}.weight"), w));
        for k in ["bn.weight", "bn.bias", "bn.running_mean", "bn.running_var"] {
            let t = RawTensor {
                dtype: DType::F32,
                shape: vec![c],
                data: fill(c * 4, &mut seed),
            };
            bytes += t.data.len();
            out.push((format!("{p}.{k}"), t));
        }
        out.push((
            format!("{p}.bn.num_batches_tracked"),
            RawTensor {
                dtype: DType::I64,
                shape: vec![],
                data: (i as i64).to_le_bytes().to_vec(),
            },
        ));
        i += 1;
    }
    out
}

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

/// Two closures timed alternately (a, b, a, b, ...), so load on the shared machine hits both.
fn time2<A, B>(
    repeat: usize,
    mut a: impl FnMut() -> A,
    mut b: impl FnMut() -> B,
) -> ((f64, f64), (f64, f64)) {
    let (mut ta, mut tb) = (Vec::with_capacity(repeat), Vec::with_capacity(repeat));
    for _ in 0..repeat {
        let t = Instant::now();
        std::hint::black_box(a());
        ta.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        std::hint::black_box(b());
        tb.push(t.elapsed().as_secs_f64() * 1e3);
    }
    (stats(ta), stats(tb))
}

fn same_set(a: &[(String, RawTensor)], b: &[(String, RawTensor)]) -> bool {
    let m: BTreeMap<&str, &RawTensor> = a.iter().map(|(n, t)| (n.as_str(), t)).collect();
    a.len() == b.len() && b.iter().all(|(n, t)| m.get(n.as_str()) == Some(&t))
}

fn names(a: &[(String, RawTensor)]) -> Vec<&str> {
    a.iter().map(|(n, _)| n.as_str()).collect()
}

fn bench_one(
    label: &str,
    tensors: &[(String, RawTensor)],
    meta: &BTreeMap<String, String>,
    repeat: usize,
    dir: &Path,
) {
    let total: usize = tensors.iter().map(|(_, t)| t.data.len()).sum();
    let ours_path = dir.join("ours.safetensors");
    let crate_path = dir.join("crate.safetensors");

    // Write: in memory and to a file (ours: write_safetensors = temp file, streamed, + fsync + rename; the
    // crate: serialize_to_file = temp file + rename, no fsync; "ours_no_fsync": the same streamed
    // write without the fsync, the crate's durability). Each pair runs interleaved.
    let (w_ours_mem, w_crate_mem) = time2(
        repeat,
        || dyronet_ckpt::safetensors::to_bytes(tensors, meta).expect("ours to_bytes"),
        || safetensors::serialize(crate_views(tensors), crate_meta(meta)).expect("crate serialize"),
    );
    let (w_ours_file, w_crate_file) = time2(
        repeat,
        || dyronet_ckpt::write_safetensors(&ours_path, tensors, meta).expect("ours write"),
        || {
            safetensors::serialize_to_file(crate_views(tensors), crate_meta(meta), &crate_path)
                .expect("crate write")
        },
    );
    let tmp = dir.join(".nofsync.tmp");
    let nofsync = dir.join("nofsync.safetensors");
    let (w_ours_nofsync, _) = time2(
        repeat,
        || {
            use std::io::Write;
            // write_safetensors without its fsync: header, then each tensor's bytes.
            let mut f = std::io::BufWriter::with_capacity(
                1 << 20,
                std::fs::File::create(&tmp).expect("create"),
            );
            f.write_all(
                &dyronet_ckpt::safetensors::prefix(tensors, meta)
                    .expect("header")
                    .0,
            )
            .expect("write");
            for (_, t) in tensors {
                f.write_all(&t.data).expect("write");
            }
            f.flush().expect("flush");
            drop(f);
            std::fs::rename(&tmp, &nofsync).expect("rename");
        },
        || (),
    );

    let ours_bytes = std::fs::read(&ours_path).expect("read ours");
    let crate_bytes = std::fs::read(&crate_path).expect("read crate");

    // Read: parse from memory into owned tensors (what the loaders need), and file → tensors.
    let (r_ours_mem, r_crate_mem) = time2(
        repeat,
        || dyronet_ckpt::safetensors::parse(&ours_bytes, "ours").expect("ours parse"),
        || crate_read(&ours_bytes).expect("crate read"),
    );
    let (r_crate_view, _) = time2(
        repeat,
        || {
            safetensors::SafeTensors::deserialize(&ours_bytes)
                .expect("crate deserialize")
                .len()
        },
        || (),
    );
    let (r_ours_file, r_crate_file) = time2(
        repeat,
        || dyronet_ckpt::read(&ours_path).expect("ours read"),
        || {
            let b = std::fs::read(&ours_path).expect("read");
            crate_read(&b).expect("crate read").0.len()
        },
    );

    // Agreement.
    let ours_of_ours = dyronet_ckpt::safetensors::parse(&ours_bytes, "ours").expect("parse");
    let ours_of_crate = dyronet_ckpt::safetensors::parse(&crate_bytes, "crate").expect("parse");
    let (crate_of_ours, crate_meta_of_ours) = crate_read(&ours_bytes).expect("crate read");
    let (crate_of_crate, _) = crate_read(&crate_bytes).expect("crate read");
    let orig_order = names(tensors);
    let crate_file_order_kept = names(&ours_of_crate.tensors) == orig_order;
    let ours_file_order_kept = names(&ours_of_ours.tensors) == orig_order;
    let readers_agree = ours_of_ours.tensors == crate_of_ours
        && ours_of_crate.tensors == crate_of_crate
        && ours_of_ours.meta == crate_meta_of_ours;
    let same_tensors = same_set(tensors, &ours_of_crate.tensors)
        && same_set(tensors, &ours_of_ours.tensors)
        && ours_of_crate.meta == *meta;
    // Written in the crate's order (dtype alignment descending, then name), are the bytes equal?
    let mut crate_order = tensors.to_vec();
    crate_order
        .sort_by(|(ln, l), (rn, r)| st_dtype(r.dtype).cmp(&st_dtype(l.dtype)).then(ln.cmp(rn)));
    let ours_in_crate_order =
        dyronet_ckpt::safetensors::to_bytes(&crate_order, meta).expect("ours to_bytes");
    let hdr = |b: &[u8]| 8 + u64::from_le_bytes(b[..8].try_into().expect("8")) as usize;
    let data_equal =
        ours_in_crate_order[hdr(&ours_in_crate_order)..] == crate_bytes[hdr(&crate_bytes)..];
    let file_equal = ours_in_crate_order == crate_bytes;
    // Is the crate's output reproducible (metadata goes through a HashMap)?
    let again = safetensors::serialize(crate_views(tensors), crate_meta(meta)).expect("serialize");
    let again2 = safetensors::serialize(crate_views(tensors), crate_meta(meta)).expect("serialize");
    let crate_deterministic = again == crate_bytes && again2 == crate_bytes;

    println!(
        "{}",
        serde_json::json!({
            "case": label,
            "tensors": tensors.len(),
            "data_mb": total as f64 / 1e6,
            "metadata_keys": meta.len(),
            "repeat": repeat,
            "write_mem_ms": {"ours": w_ours_mem, "crate": w_crate_mem},
            "write_file_ms": {"ours": w_ours_file, "crate": w_crate_file, "ours_no_fsync": w_ours_nofsync},
            "read_mem_owned_ms": {"ours": r_ours_mem, "crate": r_crate_mem, "crate_views_only": r_crate_view},
            "read_file_owned_ms": {"ours": r_ours_file, "crate": r_crate_file},
            "readers_agree": readers_agree,
            "round_trip_same_tensors_and_meta": same_tensors,
            "ours_keeps_given_order": ours_file_order_kept,
            "crate_keeps_given_order": crate_file_order_kept,
            "same_order_data_bytes_equal": data_equal,
            "same_order_file_bytes_equal": file_equal,
            "header_bytes": {"ours": hdr(&ours_in_crate_order) - 8, "crate": hdr(&crate_bytes) - 8},
            "crate_output_deterministic": crate_deterministic,
        })
    );
}

/// Corrupt inputs: what each side says.
fn errors(tensors: &[(String, RawTensor)]) {
    let good = dyronet_ckpt::safetensors::to_bytes(tensors, &BTreeMap::new()).expect("bytes");
    let n = u64::from_le_bytes(good[..8].try_into().expect("8")) as usize;
    let mut cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated data", good[..good.len() - 3].to_vec()),
        ("truncated header", good[..8 + n / 2].to_vec()),
        ("4 bytes", good[..4].to_vec()),
    ];
    let header = String::from_utf8(good[8..8 + n].to_vec()).expect("utf8");
    let mut swap = |from: &str, to: &str, what: &'static str| {
        let h = header.replacen(from, to, 1);
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(&good[8 + n..]);
        cases.push((what, b));
    };
    swap("\"F32\"", "\"F8_E4M3\"", "unsupported dtype (F8_E4M3)");
    swap("\"F32\"", "\"Q4\"", "unknown dtype (Q4)");
    swap("\"shape\":[", "\"shape\":[2,", "shape does not fit offsets");
    swap("{", "[", "header not an object");
    for (what, b) in cases {
        let ours = dyronet_ckpt::read_bytes(&b, "x.safetensors")
            .map(|_| ())
            .map_err(|e| e.to_string());
        let theirs = crate_read(&b).map(|_| ());
        println!(
            "{}",
            serde_json::json!({"error_case": what, "ours": format!("{ours:?}"), "crate": format!("{theirs:?}")})
        );
    }
}

fn main() {
    let mut size_mb = 200usize;
    let mut repeat = 5usize;
    let mut dir = std::env::temp_dir().join("dyronet-safetensors-bench");
    let mut files: Vec<PathBuf> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--size-mb" => {
                size_mb = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--size-mb N")
            }
            "--repeat" => {
                repeat = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--repeat R")
            }
            "--dir" => dir = PathBuf::from(args.next().expect("--dir D")),
            _ => files.push(PathBuf::from(a)),
        }
    }
    std::fs::create_dir_all(&dir).expect("mkdir");
    for f in &files {
        let bytes = std::fs::read(f).expect("read fixture");
        let ck = dyronet_ckpt::safetensors::parse(&bytes, &f.display().to_string()).expect("parse");
        // The fixture as written (by Python safetensors): do both readers agree on it?
        let (theirs, their_meta) = crate_read(&bytes).expect("crate read fixture");
        println!(
            "{}",
            serde_json::json!({
                "fixture": f.display().to_string(),
                "bytes": bytes.len(),
                "tensors": ck.tensors.len(),
                "readers_agree_on_file": ck.tensors == theirs && ck.meta == their_meta,
                "ours_rewrite_is_identical_file": dyronet_ckpt::safetensors::to_bytes(&ck.tensors, &ck.meta).ok().as_deref() == Some(&bytes[..]),
            })
        );
        bench_one(
            &f.display().to_string(),
            &ck.tensors,
            &ck.meta,
            repeat.max(5) * 4,
            &dir,
        );
    }
    let tensors = synthetic(size_mb);
    let mut meta = BTreeMap::new();
    for (k, v) in [
        ("start_epoch", "12"),
        ("best_ap", "0.331"),
        ("format", "pt"),
        ("converted_from", "yolox_s.pth"),
    ] {
        meta.insert(k.to_string(), v.to_string());
    }
    bench_one(
        &format!("synthetic {size_mb} MB"),
        &tensors,
        &meta,
        repeat,
        &dir,
    );
    errors(&tensors[..8]);
    let _ = std::fs::remove_dir_all(&dir);
}
