//! Checkpoint parity with the upstream PyTorch models: every model fixture (a `*.manifest.json`
//! naming a family this crate builds) is built, loaded strictly from its `.pth` and its
//! `.safetensors`, run on the stored inputs, and **every** stored tensor that names an output is
//! compared (features, fused neck, raw head, undecoded, decoded, post-processed detections, and the
//! StreamYOLO streaming steps). Tolerance: |a − b| ≤ 1e-3 + 1e-4·|b| per element; detections:
//! same count, classes and order.

use std::path::{Path, PathBuf};

use dyronet_ckpt::{Checkpoint, RawTensor};
use dyronet_data::fixtures;
use dyronet_detectors::longshort::{Groups, LongShortConfig, LongShortNet, MergeForm};
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::yolox::{LevelRaw, Yolox};
use dyronet_detectors::Scale;
use serde_json::Value;
use tch::{nn, Device, Kind, Tensor};

const FAMILIES: [&str; 3] = ["yolox", "streamyolo", "longshortnet"];

fn manifests() -> Vec<(PathBuf, Value)> {
    let root = fixtures::root();
    let mut out = Vec::new();
    let rd = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()));
    for d in rd.filter_map(Result::ok).map(|e| e.path()) {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for f in rd.filter_map(Result::ok).map(|e| e.path()) {
            if f.to_string_lossy().ends_with(".manifest.json") {
                let m: Value = serde_json::from_str(&std::fs::read_to_string(&f).expect("read"))
                    .expect("json");
                if m["family"].as_str().is_some_and(|f| FAMILIES.contains(&f)) {
                    out.push((d.clone(), m));
                }
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    for fam in FAMILIES {
        assert!(
            out.iter().any(|(_, m)| m["family"] == fam),
            "no {fam} fixture under {}",
            root.display()
        );
    }
    out
}

fn tensor(t: &RawTensor) -> Tensor {
    dyronet_nn::load::to_tensor(t).to_kind(Kind::Float)
}

fn push_head(v: &mut Vec<(String, Tensor)>, raw: &[LevelRaw], und: &Tensor, dec: &Tensor) {
    for (k, l) in raw.iter().enumerate() {
        v.push((format!("head.raw.level{k}.reg"), l.reg.shallow_clone()));
        v.push((
            format!("head.raw.level{k}.obj_logits"),
            l.obj.shallow_clone(),
        ));
        v.push((
            format!("head.raw.level{k}.cls_logits"),
            l.cls.shallow_clone(),
        ));
    }
    v.push(("head.undecoded".into(), und.shallow_clone()));
    v.push(("decoded".into(), dec.shallow_clone()));
}

fn push3(v: &mut Vec<(String, Tensor)>, prefix: &str, names: [&str; 3], t: &[Tensor; 3]) {
    for (n, x) in names.iter().zip(t) {
        v.push((format!("{prefix}{n}"), x.shallow_clone()));
    }
}

struct Case<'a> {
    name: String,
    tf: &'a Checkpoint,
    nc: usize,
    conf: f32,
    nms: f64,
    fails: Vec<String>,
    compared: usize,
}

impl Case<'_> {
    fn compare(&mut self, key: &str, ours: &Tensor) {
        let Some(want) = self.tf.get(key) else { return };
        let want = tensor(want);
        if ours.size() != want.size() {
            self.fails.push(format!(
                "{}: {key}: shape {:?} vs {:?}",
                self.name,
                ours.size(),
                want.size()
            ));
            return;
        }
        let d = (ours - &want).abs();
        let ok = bool::try_from(d.le_tensor(&(want.abs() * 1e-4 + 1e-3)).all()).unwrap_or(false);
        self.compared += 1;
        if !ok {
            self.fails.push(format!(
                "{}: {key}: max abs err {:.3e}",
                self.name,
                d.max().double_value(&[])
            ));
        }
    }

    fn compare_detections(&mut self, key: &str, decoded_one: &Tensor) {
        let Some(want) = self.tf.get(key) else { return };
        let pred: Vec<f32> = Vec::<f32>::try_from(decoded_one.flatten(0, -1)).expect("f32");
        let dets = postprocess(&pred, self.nc, self.conf, self.nms, false);
        let w = want.to_f32();
        self.compared += 1;
        if dets.len() * 7 != w.len() {
            self.fails.push(format!(
                "{}: {key}: {} rows, expected {}",
                self.name,
                dets.len(),
                w.len() / 7
            ));
            return;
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
            if row.iter().zip(r).enumerate().any(|(c, (a, b))| {
                if c == 6 {
                    a != b
                } else {
                    (a - b).abs() > 1e-3 + 1e-4 * b.abs()
                }
            }) {
                self.fails
                    .push(format!("{}: {key} row {j}: {row:?} vs {r:?}", self.name));
                return;
            }
        }
    }
}

const DARK: [&str; 3] = ["dark3", "dark4", "dark5"];
const OUT: [&str; 3] = ["out0", "out1", "out2"];

fn run_case(dir: &Path, m: &Value, weights: &str) -> (usize, Vec<String>) {
    let family = m["family"].as_str().expect("family");
    let scale = Scale {
        depth: m["depth"].as_f64().expect("depth"),
        width: m["width"].as_f64().expect("width"),
    };
    let nc = m["num_classes"].as_i64().expect("classes");
    let ck = dyronet_ckpt::read(&dir.join(weights)).unwrap_or_else(|e| panic!("{e}"));
    let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
        .unwrap_or_else(|e| panic!("{e}"));
    let pp = &m["postprocess"];
    let mut c = Case {
        name: format!(
            "{}:{weights}",
            dir.file_name().and_then(|n| n.to_str()).unwrap_or("?")
        ),
        tf: &tf,
        nc: nc as usize,
        conf: pp["conf_thre"].as_f64().expect("conf") as f32,
        nms: pp["nms_thre"].as_f64().expect("nms"),
        fails: Vec::new(),
        compared: 0,
    };
    let input = tf.get("input").map(tensor);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let mut ours: Vec<(String, Tensor)> = Vec::new();
    let decoded;
    match family {
        "yolox" => {
            let model = Yolox::new(&vs.root(), scale, nc);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)
                .unwrap_or_else(|e| panic!("{}: {e}", c.name));
            let o = tch::no_grad(|| model.forward_all(input.as_ref().expect("input"), false));
            push3(&mut ours, "darknet.frame[t].", DARK, &o.darknet);
            push3(&mut ours, "pan.frame[t].", OUT, &o.pan);
            push3(&mut ours, "neck.", OUT, &o.pan);
            push_head(&mut ours, &o.raw, &o.undecoded, &o.decoded);
            decoded = o.decoded;
        }
        "streamyolo" => {
            let model = StreamYolo::new(&vs.root(), scale, nc);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)
                .unwrap_or_else(|e| panic!("{}: {e}", c.name));
            let o = tch::no_grad(|| model.forward_offline(input.as_ref().expect("input"), false));
            push3(&mut ours, "darknet.frame[t].", DARK, &o.darknet_t);
            if let Some(d) = &o.darknet_prev {
                push3(&mut ours, "darknet.frame[t-1].", DARK, d);
            }
            push3(&mut ours, "pan.frame[t].", OUT, &o.pan_t);
            push3(&mut ours, "pan.frame[t-1].", OUT, &o.pan_prev);
            push3(&mut ours, "neck.", OUT, &o.fused);
            push_head(&mut ours, &o.raw, &o.undecoded, &o.decoded);
            decoded = o.decoded;
            // on_pipe: steps 0, 1, 2 chained through the buffer.
            let mut buffer: Option<[Tensor; 3]> = None;
            for step in 0.. {
                let Some(x) = tf.get(&format!("stream.step{step}.input")) else {
                    break;
                };
                let o =
                    tch::no_grad(|| model.forward_streaming(&tensor(x), buffer.as_ref(), false));
                c.compare(&format!("stream.step{step}.decoded"), &o.decoded);
                for (l, t) in o.pan_t.iter().enumerate() {
                    c.compare(&format!("stream.step{step}.buffer_out{l}"), t);
                }
                c.compare_detections(&format!("stream.step{step}.detections"), &o.decoded.get(0));
                buffer = Some(o.pan_t);
            }
        }
        "longshortnet" => {
            let groups = |v: &Value| -> Groups {
                v.as_array()
                    .expect("out_channels")
                    .iter()
                    .map(|g| {
                        let ch: Vec<i64> = g[0]
                            .as_array()
                            .expect("ch")
                            .iter()
                            .map(|x| x.as_i64().expect("int"))
                            .collect();
                        ([ch[0], ch[1], ch[2]], g[1].as_u64().expect("n") as usize)
                    })
                    .collect()
            };
            let merge = match m["yolox_cfg"]["merge_form"].as_str().expect("merge_form") {
                "long_fusion" => MergeForm::LongFusion,
                "pure_concat" => MergeForm::PureConcat,
                "add" => MergeForm::Add,
                other => panic!("merge form {other}"),
            };
            let cfg = LongShortConfig {
                short: groups(&m["short_cfg"]["out_channels"]),
                long: groups(&m["long_cfg"]["out_channels"]),
                merge,
                shortcut: m["yolox_cfg"]["with_short_cut"]
                    .as_bool()
                    .expect("shortcut"),
            };
            let model = LongShortNet::new(&vs.root(), scale, nc, cfg);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)
                .unwrap_or_else(|e| panic!("{}: {e}", c.name));
            let short = tensor(tf.get("input.short").expect("input.short"));
            let long = tensor(tf.get("input.long").expect("input.long"));
            let o = tch::no_grad(|| model.forward(&short, &long, false));
            for (f, feats) in o.frames.iter().enumerate() {
                let tag = if f == 0 {
                    "t".to_string()
                } else {
                    format!("t-{f}")
                };
                push3(
                    &mut ours,
                    &format!("backbone_neck.frame[{tag}]."),
                    OUT,
                    feats,
                );
            }
            push3(&mut ours, "neck.", OUT, &o.fused);
            push_head(&mut ours, &o.raw, &o.undecoded, &o.decoded);
            decoded = o.decoded;
        }
        other => panic!("family {other} is not built here"),
    }
    for (k, t) in &ours {
        c.compare(k, t);
    }
    for i in 0..decoded.size()[0] {
        c.compare_detections(&format!("detections.b{i}"), &decoded.get(i));
    }
    (c.compared, c.fails)
}

#[test]
fn model_fixtures_match_upstream() {
    let mut fails = Vec::new();
    let mut runs = 0;
    for (dir, m) in manifests() {
        for key in ["pth", "safetensors"] {
            if let Some(w) = m["checkpoint"][key].as_str() {
                if dir.join(w).is_file() {
                    let (n, f) = run_case(&dir, &m, w);
                    assert!(n > 10, "{}: only {n} tensors compared", dir.display());
                    eprintln!(
                        "{}:{w}: {n} tensors / detection sets compared, {} failures",
                        dir.display(),
                        f.len()
                    );
                    fails.extend(f);
                    runs += 1;
                }
            }
        }
    }
    assert!(
        fails.is_empty(),
        "{runs} run(s), failures:\n{}",
        fails.join("\n")
    );
}
