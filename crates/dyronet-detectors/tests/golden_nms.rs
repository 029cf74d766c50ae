//! Post-processing (threshold + class-aware / class-agnostic NMS, plain Rust) against YOLOX 0.3.0's
//! `postprocess` on heavy-suppression inputs, through the same code as `dyronet verify`: every
//! case of `postprocess_nms/expected.json`, rows compared exactly.

use dyronet_data::fixtures;
use dyronet_detectors::verify::verify_postprocess;

#[test]
fn postprocess_matches_yolox() {
    let dir = fixtures::root().join("postprocess_nms");
    let r = verify_postprocess(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    assert!(r.checks.len() >= 9, "{} checks", r.checks.len());
    assert!(r.ok(), "{}", r.failures().join("\n"));
}
