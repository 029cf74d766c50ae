//! The dataset checker: every problem kind on a deliberately broken copy of a small valid set, and
//! the fixture annotation files read as Argoverse-HD.

use std::path::{Path, PathBuf};

use dyronet_data::argoverse::{check, CheckOptions, CheckReport, Layout, PARTLY_OUTSIDE};
use dyronet_data::{fixtures, CocoGt};
use serde_json::{json, Value};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dyronet-check-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

/// A valid Argoverse-HD-layout set: 2 sequences x 3 frames of 40x64 JPEGs, one box per frame.
fn make_set(root: &Path) -> Value {
    let mut images = Vec::new();
    let mut anns = Vec::new();
    for sid in 0..2 {
        let dir = root.join(format!(
            "Argoverse-1.1/tracking/val/seq{sid}/ring_front_center"
        ));
        std::fs::create_dir_all(&dir).expect("mkdir");
        for fid in 0..3 {
            let id = images.len();
            let name = format!("ring_front_center_{id}.jpg");
            let img = image::RgbImage::from_fn(64, 40, |x, y| {
                image::Rgb([(x * 4) as u8, (y * 6) as u8, (id * 40) as u8])
            });
            img.save(dir.join(&name)).expect("write jpeg");
            images.push(
                json!({"id": id, "sid": sid, "fid": fid, "name": name, "width": 64, "height": 40}),
            );
            anns.push(json!({"id": id + 1, "image_id": id, "category_id": 2, "bbox": [10.0, 5.0, 20.0, 10.0], "area": 200.0, "iscrowd": false, "track": 1}));
        }
    }
    let cats: Vec<Value> = dyronet_data::argoverse::CLASSES
        .iter()
        .enumerate()
        .map(|(i, n)| json!({"id": i, "name": n}))
        .collect();
    json!({"images": images, "annotations": anns, "categories": cats, "sequences": ["seq0", "seq1"],
           "seq_dirs": ["val/seq0/ring_front_center", "val/seq1/ring_front_center"]})
}

fn write_ann(root: &Path, v: &Value) {
    let dir = root.join("Argoverse-HD/annotations");
    std::fs::create_dir_all(&dir).expect("mkdir");
    std::fs::write(
        dir.join("val.json"),
        serde_json::to_string(v).expect("json"),
    )
    .expect("write");
}

fn run(root: &Path, decode: bool) -> CheckReport {
    let opts = CheckOptions {
        decode,
        ..CheckOptions::default()
    };
    check(&Layout::argoverse(root, "val"), &opts, &|_, _| {}).expect("check runs")
}

/// Break the valid set with `edit`, check, and require a problem of `kind` whose message contains `needle`.
fn expect_problem(
    name: &str,
    edit: impl Fn(&Path, &mut Value),
    decode: bool,
    kind: &str,
    needle: &str,
) {
    let root = tmp(name);
    let mut v = make_set(&root);
    edit(&root, &mut v);
    write_ann(&root, &v);
    let r = run(&root, decode);
    let msgs = r
        .problems
        .get(kind)
        .unwrap_or_else(|| panic!("{name}: no '{kind}' problem; got {:?}", r.problems));
    assert!(
        msgs.iter().any(|m| m.contains(needle)),
        "{name}: '{kind}' messages {msgs:?} do not mention {needle:?}"
    );
}

#[test]
fn valid_set_has_no_problems_and_correct_stats() {
    let root = tmp("valid");
    let v = make_set(&root);
    write_ann(&root, &v);
    let r = run(&root, true);
    assert_eq!(r.problem_count(), 0, "{:?}", r.problems);
    assert_eq!(
        (r.sequences, r.frames, r.boxes, r.images_decoded),
        (2, 6, 6, 6)
    );
    assert_eq!(r.boxes_per_class.get("2 car"), Some(&6));
    // 200 px² of a 2560 px² frame is 7.8 % (not < 1 %), and COCO-small.
    assert_eq!((r.small_share_1pct, r.coco_small_share), (0.0, 1.0));
}

#[test]
fn missing_image_file() {
    expect_problem(
        "missing",
        |root, _| {
            std::fs::remove_file(
                root.join(
                    "Argoverse-1.1/tracking/val/seq1/ring_front_center/ring_front_center_4.jpg",
                ),
            )
            .expect("rm")
        },
        false,
        "missing image file",
        "ring_front_center_4.jpg",
    );
}

#[test]
fn id_not_position() {
    expect_problem(
        "ids",
        |_, v| v["images"][2]["id"] = json!(17),
        false,
        "id is not the list position",
        "images[2] (id 17)",
    );
}

#[test]
fn sid_out_of_range() {
    expect_problem(
        "sid",
        |_, v| v["images"][4]["sid"] = json!(5),
        false,
        "sid out of range",
        "sid 5",
    );
}

#[test]
fn frames_out_of_fid_order() {
    expect_problem(
        "fid",
        |_, v| v["images"][2]["fid"] = json!(7),
        false,
        "frames out of fid order",
        "fid 7 follows fid 1",
    );
}

#[test]
fn sequence_not_contiguous() {
    expect_problem(
        "contig",
        |_, v| {
            // images 0..2 = seq0, 3..5 = seq1; image 5 claims sequence 0 after seq1 started
            v["images"][5]["sid"] = json!(0);
            v["images"][5]["fid"] = json!(3);
        },
        false,
        "sequence not contiguous",
        "images[5]",
    );
}

#[test]
fn box_outside_and_non_positive() {
    // x 70 > width 64: no pixel of the box is in the image.
    expect_problem(
        "outside",
        |_, v| v["annotations"][1]["bbox"] = json!([70.0, 5.0, 20.0, 10.0]),
        false,
        "box outside the image",
        "annotations[1]",
    );
    expect_problem(
        "nonpos",
        |_, v| v["annotations"][3]["bbox"] = json!([5.0, 5.0, 0.0, 10.0]),
        false,
        "non-positive box size",
        "annotations[3]",
    );
}

/// A box extending past the edge (x 50 + w 20 = 70 > 64) is a warning by default, a problem with
/// `strict`, and neither within a 6 px tolerance.
#[test]
fn box_partly_outside_is_a_warning_unless_strict() {
    let root = tmp("partly");
    let mut v = make_set(&root);
    v["annotations"][1]["bbox"] = json!([50.0, 5.0, 20.0, 10.0]);
    write_ann(&root, &v);
    let layout = Layout::argoverse(&root, "val");
    let with = |strict: bool, tol: f64| {
        let opts = CheckOptions {
            strict,
            box_tolerance_px: tol,
            files: false,
            ..CheckOptions::default()
        };
        check(&layout, &opts, &|_, _| {}).expect("check runs")
    };
    let r = with(false, 0.0);
    assert_eq!(r.problem_count(), 0, "{:?}", r.problems);
    assert_eq!(r.warning_count(), 1, "{:?}", r.warnings);
    let w = &r.warnings[PARTLY_OUTSIDE];
    assert!(
        w[0].contains("annotations[1]") && w[0].contains("64x40"),
        "{w:?}"
    );
    assert_eq!(r.boxes, 6, "the box is still counted");
    let r = with(true, 0.0);
    assert_eq!((r.problem_count(), r.warning_count()), (1, 0));
    assert!(r.problems[PARTLY_OUTSIDE][0].contains("annotations[1]"));
    let r = with(true, 6.0);
    assert_eq!((r.problem_count(), r.warning_count()), (0, 0));
}

#[test]
fn unknown_category() {
    expect_problem(
        "cat",
        |_, v| v["annotations"][0]["category_id"] = json!(9),
        false,
        "unknown category",
        "category_id 9",
    );
}

#[test]
fn truncated_and_unreadable_images_with_decode() {
    let p = "Argoverse-1.1/tracking/val/seq0/ring_front_center/ring_front_center_1.jpg";
    expect_problem(
        "trunc",
        |root, _| {
            let b = std::fs::read(root.join(p)).expect("read");
            std::fs::write(root.join(p), &b[..b.len() / 2]).expect("truncate");
        },
        true,
        "unreadable image",
        "ring_front_center_1.jpg",
    );
    expect_problem(
        "garbage",
        |root, _| std::fs::write(root.join(p), b"not an image at all").expect("write"),
        true,
        "unreadable image",
        "ring_front_center_1.jpg",
    );
    expect_problem(
        "size",
        |_, v| v["images"][1]["width"] = json!(65),
        true,
        "image size mismatch",
        "decoded 64x40",
    );
}

#[test]
fn malformed_annotation_json_is_an_error_with_position() {
    let root = tmp("malformed");
    std::fs::create_dir_all(root.join("Argoverse-HD/annotations")).expect("mkdir");
    std::fs::write(
        root.join("Argoverse-HD/annotations/val.json"),
        "{\"images\": [\n  {\"id\": 0,}\n]}",
    )
    .expect("write");
    let e = check(
        &Layout::argoverse(&root, "val"),
        &CheckOptions::default(),
        &|_, _| {},
    )
    .expect_err("malformed");
    assert!(e.to_string().contains("val.json:2:"), "{e}");
}

/// Every fixture annotation file in the Argoverse-HD layout reads as such and passes the
/// annotation-level checks (there are no images in the fixtures).
#[test]
fn fixture_annotations_read_as_argoverse_hd() {
    let cases =
        fixtures::cases("streaming_sap", "annotations.json").unwrap_or_else(|e| panic!("{e}"));
    for case in &cases {
        let ann = case.join("annotations.json");
        let gt = CocoGt::read(&ann).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            gt.sequences.is_some() && gt.seq_dirs.is_some(),
            "{}",
            ann.display()
        );
        let layout = Layout {
            annotations: ann.clone(),
            image_root: case.clone(),
        };
        let opts = CheckOptions {
            files: false,
            ..CheckOptions::default()
        };
        let r = check(&layout, &opts, &|_, _| {}).expect("check");
        assert_eq!(r.problem_count(), 0, "{}: {:?}", ann.display(), r.problems);
        assert_eq!(r.frames, gt.images.len());
        assert!(layout
            .image_path(&gt, 0)
            .is_some_and(|p| p.ends_with(gt.images[0].name.as_deref().unwrap_or("?"))));
    }
}
