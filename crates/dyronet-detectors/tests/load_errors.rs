//! Loading the wrong checkpoint is a clear error listing every key that does not fit.

use dyronet_data::fixtures;
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::verify::manifest_of;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use serde_json::Value;
use tch::{nn, Device};

fn ckpt(name: &str) -> dyronet_ckpt::Checkpoint {
    let p = fixtures::root()
        .join(name)
        .join(format!("{name}.safetensors"));
    dyronet_ckpt::read(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn manifest(name: &str) -> Value {
    manifest_of(&fixtures::root().join(name))
        .unwrap_or_else(|e| panic!("{e}"))
        .1
}

/// The model scale and class count a fixture manifest states.
fn scale_and_classes(m: &Value) -> (Scale, i64) {
    let num = |k: &str| m[k].as_f64().unwrap_or_else(|| panic!("manifest {k}"));
    let scale = Scale {
        depth: num("depth"),
        width: num("width"),
        depthwise: m["depthwise"].as_bool().unwrap_or(false),
    };
    let nc = m["num_classes"].as_i64().expect("manifest num_classes");
    (scale, nc)
}

/// The manifest's state_dict key list: (key, shape).
fn keys(m: &Value) -> Vec<(String, Vec<i64>)> {
    m["state_dict"]["keys"]
        .as_array()
        .expect("manifest state_dict.keys")
        .iter()
        .map(|k| {
            let shape = k["shape"]
                .as_array()
                .expect("shape")
                .iter()
                .map(|d| d.as_i64().expect("dim"))
                .collect();
            (k["key"].as_str().expect("key").to_string(), shape)
        })
        .collect()
}

#[test]
fn wrong_family_lists_missing_and_unexpected_keys() {
    // A YOLOX of StreamYOLO-nano's own scale and classes: only the family differs.
    let (scale, nc) = scale_and_classes(&manifest("streamyolo_nano"));
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = Yolox::new(&vs.root(), scale, nc);
    let e = dyronet_nn::load_checkpoint(&mut vs, &ckpt("streamyolo_nano"), true)
        .expect_err("a StreamYOLO checkpoint is not a YOLOX one");
    let msg = e.to_string();
    assert!(
        msg.contains("unexpected in the checkpoint") && msg.contains("backbone.jian0.conv.weight"),
        "{msg}"
    );
}

#[test]
fn shape_mismatch_is_listed_and_non_strict_loads_the_rest() {
    // yolox_nano at its own scale, built for fewer classes: exactly the class predictions
    // (`head.cls_preds.*`, the only tensors sized by the class count) mismatch.
    let m = manifest("yolox_nano");
    let (scale, nc) = scale_and_classes(&m);
    let ours = 8;
    assert_ne!(ours, nc);
    let keys = keys(&m);
    let cls: Vec<&(String, Vec<i64>)> = keys
        .iter()
        .filter(|(k, _)| k.starts_with("head.cls_preds."))
        .collect();
    assert!(!cls.is_empty());
    let mut want: Vec<String> = cls
        .iter()
        .map(|(k, shape)| {
            assert_eq!(shape[0], nc, "{k}: {shape:?}");
            let mut model = shape.clone();
            model[0] = ours;
            format!("{k}: checkpoint {shape:?} vs model {model:?}")
        })
        .collect();
    want.sort();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = Yolox::new(&vs.root(), scale, ours);
    let ck = ckpt("yolox_nano");
    let e = dyronet_nn::load_checkpoint(&mut vs, &ck, true).expect_err("wrong class count");
    for w in &want {
        assert!(e.to_string().contains(w.as_str()), "{w} not in: {e}");
    }
    let r = dyronet_nn::load_checkpoint(&mut vs, &ck, false).expect("non-strict loads what fits");
    let mut got = r.shape_mismatch.clone();
    got.sort();
    assert_eq!(got, want, "{r:?}");
    assert!(r.missing.is_empty() && r.unexpected.is_empty());
    // Every other key loads (num_batches_tracked is skipped, not loaded).
    let loadable = keys
        .iter()
        .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
        .count();
    assert_eq!(r.loaded, loadable - want.len());
}

#[test]
fn wrong_scale_is_a_shape_mismatch() {
    let (scale, nc) = scale_and_classes(&manifest("streamyolo_nano"));
    assert_ne!(Scale::S, scale);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = StreamYolo::new(&vs.root(), Scale::S, nc);
    let e = dyronet_nn::load_checkpoint(&mut vs, &ckpt("streamyolo_nano"), true)
        .expect_err("nano weights into S");
    assert!(e.to_string().contains("shape mismatch"), "{e}");
}
