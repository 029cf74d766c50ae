//! Loading the wrong checkpoint is a clear error listing every key that does not fit.

use dyronet_data::fixtures;
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use tch::{nn, Device};

fn ckpt(name: &str) -> dyronet_ckpt::Checkpoint {
    let p = fixtures::root()
        .join(name)
        .join(format!("{name}.safetensors"));
    dyronet_ckpt::read(&p).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn wrong_family_lists_missing_and_unexpected_keys() {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = Yolox::new(&vs.root(), Scale::NANO_FIXTURE, 8);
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
    // yolox_nano has 80 classes; a model built for 8 classes mismatches exactly the cls_preds.
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = Yolox::new(&vs.root(), Scale::NANO_FIXTURE, 8);
    let ck = ckpt("yolox_nano");
    let e = dyronet_nn::load_checkpoint(&mut vs, &ck, true).expect_err("80 vs 8 classes");
    assert!(
        e.to_string()
            .contains("head.cls_preds.0.weight: checkpoint [80, 64, 1, 1] vs model [8, 64, 1, 1]"),
        "{e}"
    );
    let r = dyronet_nn::load_checkpoint(&mut vs, &ck, false).expect("non-strict loads what fits");
    assert_eq!(r.shape_mismatch.len(), 6, "{r:?}"); // cls_preds weight + bias at 3 levels
    assert!(r.missing.is_empty() && r.unexpected.is_empty());
    assert!(r.loaded > 300);
}

#[test]
fn wrong_scale_is_a_shape_mismatch() {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let _model = StreamYolo::new(&vs.root(), Scale::S, 8);
    let e = dyronet_nn::load_checkpoint(&mut vs, &ckpt("streamyolo_nano"), true)
        .expect_err("nano weights into S");
    assert!(e.to_string().contains("shape mismatch"), "{e}");
}
