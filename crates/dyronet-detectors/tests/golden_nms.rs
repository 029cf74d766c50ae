//! Post-processing (threshold + class-aware / class-agnostic NMS, plain Rust) against YOLOX 0.3.0's
//! `postprocess` on heavy-suppression inputs: every case of `postprocess_nms/expected.json`.

use dyronet_data::fixtures;
use dyronet_detectors::postprocess::postprocess;
use serde_json::Value;

#[test]
fn postprocess_matches_yolox() {
    let dir = fixtures::root().join("postprocess_nms");
    let exp: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("expected.json"))
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display())),
    )
    .expect("json");
    let tf =
        dyronet_ckpt::read(&dir.join("postprocess.safetensors")).unwrap_or_else(|e| panic!("{e}"));
    let pred = tf.get("prediction").expect("prediction");
    let (b, a, ch) = (pred.shape[0], pred.shape[1], pred.shape[2]);
    let nc = exp["num_classes"].as_u64().expect("num_classes") as usize;
    assert_eq!(ch, 5 + nc);
    let p = pred.to_f32();
    let cases = exp["cases"].as_object().expect("cases");
    assert!(!cases.is_empty());
    let mut fails = Vec::new();
    for (name, c) in cases {
        let conf = c["conf_thre"].as_f64().expect("conf") as f32;
        let nms = c["nms_thre"].as_f64().expect("nms");
        let agnostic = c["class_agnostic"].as_bool().expect("agnostic");
        for i in 0..b {
            let dets = postprocess(&p[i * a * ch..(i + 1) * a * ch], nc, conf, nms, agnostic);
            let want = tf
                .get(&format!("{name}.detections.b{i}"))
                .unwrap_or_else(|| panic!("{name}.detections.b{i} missing"))
                .to_f32();
            if dets.len() * 7 != want.len() {
                fails.push(format!(
                    "{name} b{i}: {} kept, expected {}",
                    dets.len(),
                    want.len() / 7
                ));
                continue;
            }
            for (j, (d, r)) in dets.iter().zip(want.chunks_exact(7)).enumerate() {
                let row = [
                    d.bbox.x1 as f32,
                    d.bbox.y1 as f32,
                    d.bbox.x2 as f32,
                    d.bbox.y2 as f32,
                    d.obj,
                    d.class_conf,
                    d.class as f32,
                ];
                if row != [r[0], r[1], r[2], r[3], r[4], r[5], r[6]] {
                    fails.push(format!("{name} b{i} row {j}: {row:?} vs {r:?}"));
                    break;
                }
            }
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}
