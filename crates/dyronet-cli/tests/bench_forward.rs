//! `dyronet bench forward`: fresh StreamYOLO models timed offline and streaming, written in the
//! layout bench/pt_models.py and scripts/gpu-check.sh read.

mod common;
use common::*;

#[test]
fn bench_forward_times_both_modes_of_each_model_and_refuses_other_families() {
    let dir = std::env::temp_dir().join(format!("dyronet-bench-forward-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let out = dir.join("f.json");
    ok(&[
        "bench",
        "forward",
        "--models",
        "streamyolo-nano",
        "--size",
        "64x96",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--device",
        "cpu",
        "--out",
        s(&out),
    ]);
    let v = read_json(&out);
    assert_eq!(v["device"], "cpu");
    assert_eq!(v["dtype"], "f32");
    assert_eq!(v["size"], serde_json::json!([64, 96]));
    let m = v["models"].as_object().expect("models");
    let keys: Vec<&String> = m.keys().collect();
    assert_eq!(
        keys,
        ["streamyolo-nano offline", "streamyolo-nano streaming"]
    );
    for r in m.values() {
        let (med, min) = (
            r["median_ms"].as_f64().expect("median"),
            r["min_ms"].as_f64().expect("min"),
        );
        assert!(min > 0.0 && min <= med, "{r}");
        assert_eq!(r["runs"], 2);
    }
    let o = dyronet(&["bench", "forward", "--models", "yolox-s", "--size", "64x96"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("StreamYOLO"), "{}", stderr(&o));
    let o = dyronet(&[
        "bench",
        "forward",
        "--models",
        "streamyolo",
        "--size",
        "64x96",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("FAMILY-SCALE"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}
