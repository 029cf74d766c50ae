//! DAMO-StreamNet checkpoints: the family and layout are detected from the keys, and an official
//! training file's distillation teacher (`backbone_t.*`, `head_t.*`) is accepted, reported and
//! loadable as the StreamYOLO "still" model it is.
//!
//! The teacher case is built from two fixtures: the DAMO nano student plus the StreamYOLO nano
//! checkpoint renamed to `backbone_t.*` / `head_t.*`; the teacher built from it must reproduce the
//! StreamYOLO fixture's stored `decoded` output.

use dyronet_ckpt::Checkpoint;
use dyronet_data::fixtures;
use dyronet_detectors::damo::{load_teacher, split_teacher};
use dyronet_detectors::longshort::MergeForm;
use dyronet_detectors::zoo::{Detector, Family, Model, ModelSpec};
use tch::{Device, Kind};

fn ckpt(dir: &str, file: &str) -> Checkpoint {
    let p = fixtures::root().join(dir).join(file);
    dyronet_ckpt::read(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn damo() -> Checkpoint {
    ckpt("damo_streamnet_nano", "damo_streamnet_nano.pth")
}

#[test]
fn damo_layout_is_detected_from_keys() {
    let spec = ModelSpec::from_checkpoint(&damo()).expect("spec");
    assert_eq!(spec.family, Family::DamoStreamNet);
    assert_eq!((spec.scale.depth, spec.scale.width), (0.33, 0.125));
    assert_eq!(spec.num_classes, 8);
    let ls = spec.longshort.expect("branches");
    assert_eq!(ls.short, vec![([16, 32, 64], 1)]);
    assert_eq!(ls.long, vec![([5, 10, 21], 3)]);
    assert_eq!(ls.merge, MergeForm::LongFusion);
    let neck = spec.neck.expect("neck");
    assert_eq!(neck.channels, [32, 64, 128]);
    assert_eq!(neck.blocks, 3);
    assert_eq!(neck.hidden_ratio, 0.75);
    assert!(Family::DamoStreamNet.matches_name("damo"));
    assert!(Family::DamoStreamNet.matches_name("DAMO-StreamNet"));
    assert!(!Family::LongShortNet.matches_name("damo"));
}

/// The DAMO nano student plus the StreamYOLO nano checkpoint as its "teacher".
fn with_teacher() -> (Checkpoint, usize) {
    let mut ck = damo();
    let sy = ckpt("streamyolo_nano", "streamyolo_nano.safetensors");
    let n = sy.tensors.len();
    for (k, t) in sy.tensors {
        let k = match k.strip_prefix("backbone.") {
            Some(r) => format!("backbone_t.{r}"),
            None => format!("head_t.{}", k.strip_prefix("head.").expect("head key")),
        };
        ck.tensors.push((k, t));
    }
    (ck, n)
}

#[test]
fn teacher_keys_are_accepted_and_reported() {
    let (ck, n) = with_teacher();
    let (det, report) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("strict load");
    assert!(matches!(det.model, Model::DamoStreamNet(_)));
    assert!(report.is_exact(), "{}", report.describe());
    assert_eq!(report.ignored.len(), n);
    assert!(report
        .ignored
        .iter()
        .all(|k| k.starts_with("backbone_t.") || k.starts_with("head_t.")));
    // Without a teacher nothing is ignored.
    let (_, report) = Detector::from_checkpoint(&damo(), true, Device::Cpu).expect("load");
    assert!(report.ignored.is_empty() && report.is_exact());
    let (student, teacher) = split_teacher(&damo());
    assert!(teacher.is_none());
    assert_eq!(student.tensors.len(), 717);
}

#[test]
fn teacher_loads_as_streamyolo_and_reproduces_its_outputs() {
    let (ck, _) = with_teacher();
    let (teacher, spec, _vs) = load_teacher(&ck, Device::Cpu).expect("teacher");
    assert_eq!(spec.family, Family::StreamYolo);
    let tf = ckpt("streamyolo_nano", "streamyolo_nano.tensors.safetensors");
    let get = |k: &str| {
        dyronet_nn::load::to_tensor(tf.get(k).unwrap_or_else(|| panic!("no {k}")))
            .to_kind(Kind::Float)
    };
    let o = tch::no_grad(|| teacher.forward_offline(&get("input"), false));
    let want = get("decoded");
    let d = (&o.decoded - &want).abs();
    let ok = bool::try_from(d.le_tensor(&(want.abs() * 1e-4 + 1e-3)).all()).expect("bool");
    assert!(ok, "max abs err {}", d.max().double_value(&[]));
    let e = load_teacher(&damo(), Device::Cpu).expect_err("no teacher in the saved file");
    assert!(e.contains("no distillation teacher"), "{e}");
}
