//! Plain YOLOX checkpoint parity: every fixture whose manifest family is `yolox` is built, loaded
//! from its `.pth` (and `.safetensors`), run on the stored input, and every stored tensor compared.

use std::path::{Path, PathBuf};

use dyronet_ckpt::RawTensor;
use dyronet_data::fixtures;
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use serde_json::Value;
use tch::{nn, Device, Kind, Tensor};

fn manifests(family: &str) -> Vec<(PathBuf, Value)> {
    let root = fixtures::root();
    let mut out = Vec::new();
    for d in std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()))
        .filter_map(Result::ok)
        .map(|e| e.path())
    {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for f in rd.filter_map(Result::ok).map(|e| e.path()) {
            if f.to_string_lossy().ends_with(".manifest.json") {
                let m: Value = serde_json::from_str(&std::fs::read_to_string(&f).expect("read"))
                    .expect("json");
                if m["family"].as_str() == Some(family) {
                    out.push((d.clone(), m));
                }
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(
        !out.is_empty(),
        "no {family} fixture under {}",
        root.display()
    );
    out
}

fn tensor(t: &RawTensor) -> Tensor {
    dyronet_nn::load::to_tensor(t).to_kind(Kind::Float)
}

/// max |a - b| and whether every element is within 1e-3 + 1e-4·|b|.
fn close(a: &Tensor, b: &Tensor) -> (f64, bool) {
    let d = (a - b).abs();
    let tol = b.abs() * 1e-4 + 1e-3;
    (
        d.max().double_value(&[]),
        bool::try_from(d.le_tensor(&tol).all()).unwrap_or(false),
    )
}

fn run_case(dir: &Path, m: &Value, weights: &str, fails: &mut Vec<String>) {
    let name = format!(
        "{}:{weights}",
        dir.file_name().and_then(|n| n.to_str()).unwrap_or("?")
    );
    let scale = Scale {
        depth: m["depth"].as_f64().expect("depth"),
        width: m["width"].as_f64().expect("width"),
    };
    let mut vs = nn::VarStore::new(Device::Cpu);
    let model = Yolox::new(
        &vs.root(),
        scale,
        m["num_classes"].as_i64().expect("classes"),
    );
    let ck = dyronet_ckpt::read(&dir.join(weights)).unwrap_or_else(|e| panic!("{e}"));
    dyronet_nn::load_checkpoint(&mut vs, &ck, true).unwrap_or_else(|e| panic!("{name}: {e}"));
    let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
        .unwrap_or_else(|e| panic!("{e}"));
    let input = tensor(tf.get("input").expect("input tensor"));
    let out = tch::no_grad(|| model.forward_all(&input, false));
    let mut ours: Vec<(String, Tensor)> = Vec::new();
    for (k, t) in ["dark3", "dark4", "dark5"].iter().zip(&out.darknet) {
        ours.push((format!("darknet.frame[t].{k}"), t.shallow_clone()));
    }
    for (k, t) in out.pan.iter().enumerate() {
        ours.push((format!("pan.frame[t].out{k}"), t.shallow_clone()));
        ours.push((format!("neck.out{k}"), t.shallow_clone()));
    }
    for (k, l) in out.raw.iter().enumerate() {
        ours.push((format!("head.raw.level{k}.reg"), l.reg.shallow_clone()));
        ours.push((
            format!("head.raw.level{k}.obj_logits"),
            l.obj.shallow_clone(),
        ));
        ours.push((
            format!("head.raw.level{k}.cls_logits"),
            l.cls.shallow_clone(),
        ));
    }
    ours.push(("head.undecoded".into(), out.undecoded.shallow_clone()));
    ours.push(("decoded".into(), out.decoded.shallow_clone()));
    for (k, t) in &ours {
        let Some(want) = tf.get(k) else { continue };
        let (err, ok) = close(t, &tensor(want));
        if !ok {
            fails.push(format!("{name}: {k}: max abs err {err:.3e}"));
        }
    }
    // Post-processing on our decoded output against the stored detections.
    let nc = m["num_classes"].as_i64().expect("classes") as usize;
    let pp = &m["postprocess"];
    let (conf, nms) = (
        pp["conf_thre"].as_f64().expect("conf") as f32,
        pp["nms_thre"].as_f64().expect("nms"),
    );
    let b = out.decoded.size()[0];
    for i in 0..b {
        let Some(want) = tf.get(&format!("detections.b{i}")) else {
            continue;
        };
        let pred: Vec<f32> = Vec::<f32>::try_from(out.decoded.get(i).flatten(0, -1)).expect("f32");
        let dets = postprocess(&pred, nc, conf, nms, false);
        let w = want.to_f32();
        if dets.len() * 7 != w.len() {
            fails.push(format!(
                "{name}: detections.b{i}: {} rows, expected {}",
                dets.len(),
                w.len() / 7
            ));
            continue;
        }
        for (j, (d, r)) in dets.iter().zip(w.chunks_exact(7)).enumerate() {
            let row = [
                d.bbox.x1 as f32,
                d.bbox.y1 as f32,
                d.bbox.x2 as f32,
                d.bbox.y2 as f32,
                d.obj,
                d.class_conf,
                d.class as f32,
            ];
            let bad = row.iter().zip(r).enumerate().any(|(c, (a, b))| {
                if c == 6 {
                    a != b
                } else {
                    (a - b).abs() > 1e-3 + 1e-4 * b.abs()
                }
            });
            if bad {
                fails.push(format!("{name}: detections.b{i} row {j}: {row:?} vs {r:?}"));
                break;
            }
        }
    }
}

#[test]
fn yolox_fixtures_match_upstream() {
    let mut fails = Vec::new();
    let mut n = 0;
    for (dir, m) in manifests("yolox") {
        for key in ["pth", "safetensors"] {
            if let Some(w) = m["checkpoint"][key].as_str() {
                if dir.join(w).is_file() {
                    run_case(&dir, &m, w, &mut fails);
                    n += 1;
                }
            }
        }
    }
    assert!(
        fails.is_empty(),
        "{n} run(s), failures:\n{}",
        fails.join("\n")
    );
    eprintln!("{n} YOLOX fixture run(s) match upstream");
}
