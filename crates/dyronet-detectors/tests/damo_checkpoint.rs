//! DAMO-StreamNet checkpoints: the family and layout are detected from the keys, and an official
//! training file's distillation teacher (`backbone_t.*`, `head_t.*`) is accepted, reported and
//! loadable as the StreamYOLO "still" model it is.
//!
//! The teacher case is built from two fixtures: the DAMO nano student plus the StreamYOLO nano
//! checkpoint renamed to `backbone_t.*` / `head_t.*`; the teacher built from it must reproduce the
//! StreamYOLO fixture's stored `decoded` output.

use dyronet_ckpt::Checkpoint;
use dyronet_data::fixtures;
use dyronet_detectors::damo::split_teacher;
use dyronet_detectors::longshort::{Groups, MergeForm};
use dyronet_detectors::teacher::load_teacher;
use dyronet_detectors::verify::manifest_of;
use dyronet_detectors::zoo::{Detector, Family, Model, ModelSpec};
use dyronet_detectors::DetectorError;
use serde_json::Value;
use tch::{Device, Kind};

fn ckpt(dir: &str, file: &str) -> Checkpoint {
    let p = fixtures::root().join(dir).join(file);
    dyronet_ckpt::read(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn damo() -> Checkpoint {
    ckpt("damo_streamnet_nano", "damo_streamnet_nano.pth")
}

/// The DAMO fixture's manifest.
fn damo_manifest() -> Value {
    let dir = fixtures::root().join("damo_streamnet_nano");
    manifest_of(&dir).unwrap_or_else(|e| panic!("{e}")).1
}

/// The manifest value at `path` (it must exist).
fn at<'a>(m: &'a Value, path: &[&str]) -> &'a Value {
    let v = path.iter().fold(m, |v, k| &v[*k]);
    assert!(!v.is_null(), "manifest has no {}", path.join("."));
    v
}

fn f64_at(m: &Value, path: &[&str]) -> f64 {
    at(m, path)
        .as_f64()
        .unwrap_or_else(|| panic!("manifest {} is not a number", path.join(".")))
}

fn i64_at(m: &Value, path: &[&str]) -> i64 {
    at(m, path)
        .as_i64()
        .unwrap_or_else(|| panic!("manifest {} is not an integer", path.join(".")))
}

/// `[c3, c4, c5]` from a manifest array.
fn channels(v: &Value) -> [i64; 3] {
    let c: Vec<i64> = v
        .as_array()
        .expect("channel list")
        .iter()
        .map(|c| c.as_i64().expect("channel"))
        .collect();
    <[i64; 3]>::try_from(c).expect("three channel counts")
}

/// A branch's `out_channels`: `[[[c3, c4, c5], n], ...]`.
fn groups(v: &Value) -> Groups {
    v.as_array()
        .expect("groups")
        .iter()
        .map(|g| {
            let n = g[1].as_u64().expect("group size") as usize;
            (channels(&g[0]), n)
        })
        .collect()
}

#[test]
fn damo_layout_is_detected_from_keys() {
    let m = damo_manifest();
    let spec = ModelSpec::from_checkpoint(&damo()).expect("spec");
    assert_eq!(spec.family, Family::DamoStreamNet);
    assert_eq!(
        (spec.scale.depth, spec.scale.width),
        (f64_at(&m, &["depth"]), f64_at(&m, &["width"]))
    );
    assert_eq!(spec.num_classes, i64_at(&m, &["num_classes"]));
    let ls = spec.longshort.expect("branches");
    assert_eq!(ls.short, groups(at(&m, &["short_cfg", "out_channels"])));
    assert_eq!(ls.long, groups(at(&m, &["long_cfg", "out_channels"])));
    let merge = match at(&m, &["yolox_cfg", "merge_form"]).as_str() {
        Some("long_fusion") => MergeForm::LongFusion,
        Some("pure_concat") => MergeForm::PureConcat,
        Some("concat") => MergeForm::Concat,
        Some("add") => MergeForm::Add,
        other => panic!("manifest merge_form {other:?}"),
    };
    assert_eq!(ls.merge, merge);
    let neck = spec.neck.expect("neck");
    let in_channels = channels(at(&m, &["neck_cfg", "in_channels"]));
    assert_eq!(channels(at(&m, &["neck_cfg", "out_channels"])), in_channels);
    assert_eq!(neck.channels, in_channels);
    // GiraffeNeckV2: each CSPStage has round(3·depth) blocks.
    let blocks = (3.0 * f64_at(&m, &["neck_cfg", "depth"])).round() as usize;
    assert_eq!(neck.blocks, blocks);
    assert_eq!(neck.hidden_ratio, f64_at(&m, &["neck_cfg", "hidden_ratio"]));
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
    let m = damo_manifest();
    let sd = at(&m, &["state_dict"]);
    assert_eq!(
        student.tensors.len() as i64,
        i64_at(sd, &["num_keys"]),
        "the saved file's keys (manifest state_dict.num_keys)"
    );
    let mut want: Vec<&str> = at(sd, &["keys"])
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| k["key"].as_str().expect("key"))
        .collect();
    let mut got: Vec<&str> = student.tensors.iter().map(|(k, _)| k.as_str()).collect();
    want.sort_unstable();
    got.sort_unstable();
    assert_eq!(
        got, want,
        "the student keys are the manifest's state_dict keys"
    );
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
    assert!(matches!(e, DetectorError::NoTeacher), "{e:?}");
    assert!(e.to_string().contains("no distillation teacher"), "{e}");
}
