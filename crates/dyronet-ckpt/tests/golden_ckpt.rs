//! Checkpoint reading against the fixtures: every model fixture's `.pth` gives exactly the
//! manifest's key/shape/dtype list, its `.safetensors` copy the same bytes; hostile and broken
//! files give clear errors.

use std::io::Write;
use std::path::PathBuf;

use dyronet_ckpt::{read, read_bytes, CkptError, Format};
use dyronet_data::fixtures;
use serde_json::Value;

/// Every `<dir>/<name>.manifest.json` under the fixtures root whose manifest names a `.pth`.
fn model_fixtures() -> Vec<(PathBuf, Value)> {
    let root = fixtures::root();
    let rd = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {} missing: {e}", root.display()));
    let mut out = Vec::new();
    for d in rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
    {
        for f in std::fs::read_dir(&d)
            .expect("read dir")
            .filter_map(Result::ok)
            .map(|e| e.path())
        {
            if f.to_string_lossy().ends_with(".manifest.json") {
                let m: Value = serde_json::from_str(&std::fs::read_to_string(&f).expect("read"))
                    .expect("json");
                if m["checkpoint"]["pth"].is_string() && m["state_dict"]["keys"].is_array() {
                    out.push((d.clone(), m));
                }
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(
        !out.is_empty(),
        "no model fixture manifest with a .pth under {}",
        root.display()
    );
    out
}

#[test]
fn pth_matches_manifest_and_safetensors() {
    let mut n = 0;
    for (dir, m) in model_fixtures() {
        let pth = dir.join(m["checkpoint"]["pth"].as_str().expect("pth"));
        let ck = read(&pth).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            ck.format,
            Format::Pth {
                container: Some("model".into())
            },
            "{}",
            pth.display()
        );
        let keys = m["state_dict"]["keys"].as_array().expect("keys");
        assert_eq!(
            ck.tensors.len(),
            keys.len(),
            "{}: tensor count",
            pth.display()
        );
        for ((name, t), k) in ck.tensors.iter().zip(keys) {
            assert_eq!(
                name,
                k["key"].as_str().expect("key"),
                "{}: key order",
                pth.display()
            );
            let shape: Vec<usize> = k["shape"]
                .as_array()
                .expect("shape")
                .iter()
                .map(|x| x.as_u64().expect("dim") as usize)
                .collect();
            assert_eq!(t.shape, shape, "{}: {name}", pth.display());
            assert_eq!(
                t.dtype.torch_name(),
                k["dtype"].as_str().expect("dtype"),
                "{}: {name}",
                pth.display()
            );
            assert_eq!(t.data.len(), t.numel() * t.dtype.size());
        }
        if let Some(e) = m["checkpoint"]["start_epoch"].as_i64() {
            assert_eq!(
                ck.meta.get("start_epoch").map(String::as_str),
                Some(e.to_string().as_str())
            );
        }
        if let Some(st) = m["checkpoint"]["safetensors"].as_str() {
            let st = dir.join(st);
            if st.is_file() {
                let s = read(&st).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(s.format, Format::Safetensors);
                assert_eq!(s.tensors.len(), ck.tensors.len());
                for (name, t) in &ck.tensors {
                    assert_eq!(
                        s.get(name),
                        Some(t),
                        "{}: {name} differs between .pth and .safetensors",
                        dir.display()
                    );
                }
            }
        }
        n += 1;
    }
    eprintln!("{n} checkpoint(s) match their manifests");
}

fn zip_with_pickle(pkl: &[u8]) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut buf);
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("archive/data.pkl", opts).expect("zip");
        z.write_all(pkl).expect("zip");
        z.start_file("archive/byteorder", opts).expect("zip");
        z.write_all(b"little").expect("zip");
        z.finish().expect("zip");
    }
    buf.into_inner()
}

#[test]
fn foreign_global_is_refused() {
    // protocol 2: GLOBAL os.system, 'echo pwned', TUPLE1, REDUCE, STOP
    let mut pkl = vec![0x80, 2];
    pkl.extend_from_slice(b"cos\nsystem\n");
    pkl.extend_from_slice(&[0x8c, 10]);
    pkl.extend_from_slice(b"echo pwned");
    pkl.extend_from_slice(&[0x85, b'R', b'.']);
    match read_bytes(&zip_with_pickle(&pkl), "evil.pth") {
        Err(CkptError::ForbiddenGlobal { global, .. }) => assert_eq!(global, "os.system"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    // STACK_GLOBAL spelling of a foreign class too.
    let mut pkl = vec![0x80, 4, 0x8c, 8];
    pkl.extend_from_slice(b"builtins");
    pkl.extend_from_slice(&[0x8c, 4]);
    pkl.extend_from_slice(b"eval");
    pkl.extend_from_slice(&[0x93, b'.']);
    let e = read_bytes(&zip_with_pickle(&pkl), "evil2.pth").expect_err("refused");
    assert!(e.to_string().contains("builtins.eval"), "{e}");
}

#[test]
fn truncated_and_corrupted_files_are_errors_not_panics() {
    let (dir, m) = model_fixtures()
        .into_iter()
        .find(|(d, _)| d.ends_with("yolox_nano"))
        .expect("yolox_nano fixture");
    let pth = std::fs::read(dir.join(m["checkpoint"]["pth"].as_str().expect("pth"))).expect("read");
    for cut in [10, 1000, pth.len() / 2, pth.len() - 30] {
        let e = read_bytes(&pth[..cut], "cut.pth").expect_err("truncated");
        assert!(!e.to_string().is_empty());
    }
    let st = std::fs::read(dir.join(m["checkpoint"]["safetensors"].as_str().expect("st")))
        .expect("read");
    let e = read_bytes(&st[..st.len() - 100], "cut.safetensors").expect_err("truncated");
    assert!(e.to_string().contains("truncated"), "{e}");
    // Deterministic byte flips inside data.pkl region and elsewhere: any outcome but a panic.
    let mut x = 0x1234_5678_u64;
    for _ in 0..300 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let mut b = pth.clone();
        let at = (x as usize) % b.len();
        b[at] ^= (x >> 32) as u8 | 1;
        let _ = read_bytes(&b, "flipped.pth");
    }
    let e = read_bytes(b"hello world, not a checkpoint", "x").expect_err("garbage");
    assert!(e.to_string().contains("not a checkpoint"), "{e}");
}
