//! The inference form (BatchNorm folded, RepConv fused, weights cast) on every model fixture
//! under the fixtures root, found by manifest as the golden model test finds them:
//!
//! * float32 fused equals the unfused model (ours) within the fixtures' tolerance, on the raw
//!   head outputs and the decoded tensor, and still matches upstream at the parity tolerance
//!   through `verify_in`;
//! * bfloat16 on the CPU (where the CPU has bf16 instructions; otherwise skipped with the reason
//!   printed) matches upstream within the stated reduced-precision tolerance;
//! * float16 on the CPU is a clear error.

use std::path::PathBuf;

use dyronet_data::fixtures;
use dyronet_detectors::verify::{
    tensor, tolerance, verify_in, weights_files, Report, ATOL, FAMILIES, RTOL,
};
use dyronet_detectors::yolox::{decoded_tolerance, level_hw, LevelRaw};
use dyronet_detectors::zoo::Detector;
use dyronet_nn::precision::{cpu_bf16, Inference, Precision};
use serde_json::Value;
use tch::{Device, Kind, Tensor};

/// Every model fixture of a family this crate builds, with its manifest (at least one per family).
fn model_fixtures() -> Vec<(PathBuf, Value)> {
    let root = fixtures::root();
    let found = dyronet_detectors::verify::model_fixtures(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()));
    for fam in FAMILIES {
        assert!(
            found.iter().any(|(_, m)| m["family"].as_str() == Some(fam)),
            "no {fam} fixture under {}",
            root.display()
        );
    }
    found
}

fn first_weights(dir: &std::path::Path, m: &Value) -> String {
    weights_files(dir, m)
        .into_iter()
        .next()
        .unwrap_or_else(|| panic!("{}: no weights file", dir.display()))
}

/// Frame t and its history (t−1, t−2, …) from a fixture's stored inputs.
fn frames_of(tf: &dyronet_ckpt::Checkpoint) -> (Tensor, Vec<Tensor>) {
    let split = |t: &Tensor| -> Vec<Tensor> {
        (0..t.size()[1] / 3)
            .map(|k| t.narrow(1, 3 * k, 3))
            .collect()
    };
    if let Some(x) = tf.get("input") {
        let mut f = split(&tensor(x));
        let cur = f.remove(0);
        (cur, f)
    } else {
        let short = tensor(tf.get("input.short").expect("input.short"));
        let long = tensor(tf.get("input.long").expect("input.long"));
        (short, split(&long))
    }
}

fn worst_check(r: &Report) -> String {
    let c = r
        .checks
        .iter()
        .max_by(|a, b| a.max_abs_err.total_cmp(&b.max_abs_err))
        .expect("checks");
    format!("worst {}: {:.3e}", c.name, c.max_abs_err)
}

/// Model `b`'s head outputs and decoded boxes within the fixtures' f32 tolerance of model `a`'s
/// (raw: |b − a| <= ATOL + RTOL|a|; decoded: that bound carried through decode); returns the
/// largest raw difference.
fn assert_same_outputs(
    dir: &std::path::Path,
    a: (&[LevelRaw], &Tensor),
    b: (&[LevelRaw], &Tensor),
) -> f64 {
    let mut worst = 0.0f64;
    for (x, y) in a.0.iter().zip(b.0) {
        for (u, v) in [(&x.reg, &y.reg), (&x.obj, &y.obj), (&x.cls, &y.cls)] {
            let d = (v - u).abs();
            let tol = u.abs() * RTOL + ATOL;
            let over = d.gt_tensor(&tol).sum(Kind::Int64).int64_value(&[]);
            assert_eq!(over, 0, "{}: raw head outside tolerance", dir.display());
            worst = worst.max(d.max().double_value(&[]));
        }
    }
    let hw = level_hw(a.0);
    let tol = decoded_tolerance(a.1, &hw, &[8, 16, 32], ATOL, RTOL);
    let over = (b.1 - a.1)
        .abs()
        .gt_tensor(&tol)
        .sum(Kind::Int64)
        .int64_value(&[]);
    assert_eq!(over, 0, "{}: decoded outside tolerance", dir.display());
    worst
}

#[test]
fn fused_f32_equals_unfused_on_every_model_fixture() {
    for (dir, m) in model_fixtures() {
        let w = first_weights(&dir, &m);
        let ck = dyronet_ckpt::read(&dir.join(&w)).expect("checkpoint");
        let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
            .expect("tensors file");
        let (plain, _) = Detector::from_checkpoint(&ck, true, Device::Cpu)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        let (mut fused, _) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("load");
        fused
            .prepare_inference(Inference::default())
            .expect("f32 fused on the CPU");
        assert_eq!(fused.model.kind(), Kind::Float);
        let (x, past) = frames_of(&tf);
        let (raw0, dec0) = tch::no_grad(|| plain.model.forward_frames(&x, &past, false));
        let (raw1, dec1) = tch::no_grad(|| fused.model.forward_frames(&x, &past, false));
        let worst = assert_same_outputs(&dir, (&raw0, &dec0), (&raw1, &dec1));
        // Folding really changed the arithmetic (not the same forward run twice).
        assert!(
            !dec0.equal(&dec1),
            "{}: fused output bit-identical",
            dir.display()
        );
        eprintln!(
            "{}: fused f32 vs unfused: raw max abs diff {worst:.3e}",
            dir.display()
        );
        // And against upstream, exactly as `dyronet verify --precision f32` checks it.
        let r = verify_in(&dir, &m, &w, Inference::default())
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        assert!(r.checks.len() > 10, "{}: few checks", dir.display());
        assert!(
            r.ok(),
            "{} fused f32:\n{}",
            dir.display(),
            r.failures().join("\n")
        );
        eprintln!(
            "{}: verify f32 fused ok ({})",
            dir.display(),
            worst_check(&r)
        );
    }
}

/// Channels-last fused weights (`--channels-last`) give the contiguous fused form's outputs up
/// to the kernels' rounding, on every model fixture, with really different arithmetic.
#[test]
fn channels_last_equals_the_contiguous_fused_form_on_every_model_fixture() {
    for (dir, m) in model_fixtures() {
        let w = first_weights(&dir, &m);
        let ck = dyronet_ckpt::read(&dir.join(&w)).expect("checkpoint");
        let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
            .expect("tensors file");
        let load = |inf: Inference| {
            let (mut d, _) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("load");
            d.prepare_inference(inf).expect("prepare");
            d
        };
        let (plain, cl) = (
            load(Inference::default()),
            load(Inference::default().with_channels_last(true)),
        );
        let (x, past) = frames_of(&tf);
        let (raw0, dec0) = tch::no_grad(|| plain.model.forward_frames(&x, &past, false));
        let (raw1, dec1) = tch::no_grad(|| cl.model.forward_frames(&x, &past, false));
        let worst = assert_same_outputs(&dir, (&raw0, &dec0), (&raw1, &dec1));
        assert!(
            !dec0.equal(&dec1),
            "{}: channels-last output bit-identical (the layout did not reach the kernels)",
            dir.display()
        );
        eprintln!(
            "{}: channels-last vs contiguous fused f32: raw max abs diff {worst:.3e}",
            dir.display()
        );
    }
}

#[test]
fn bf16_on_the_cpu_matches_upstream_within_the_stated_tolerance() {
    let support = cpu_bf16();
    if !support.is_native() {
        eprintln!(
            "skipped: bf16 CPU inference is tested only where the CPU has bf16 instructions ({})",
            support.describe()
        );
        return;
    }
    let tol = tolerance(Precision::Bf16);
    let inf = Inference::new(Precision::Bf16, true);
    for (dir, m) in model_fixtures() {
        let w = first_weights(&dir, &m);
        let r = verify_in(&dir, &m, &w, inf).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        let i = r.inference.as_ref().expect("inference recorded");
        assert_eq!((i.precision.as_str(), i.fused), ("bf16", true));
        assert_eq!(i.tolerance, tol);
        // Reduced precision is really in use: the errors are far above float32 rounding.
        let max = r.checks.iter().map(|c| c.max_abs_err).fold(0.0, f64::max);
        assert!(
            max > 10.0 * ATOL,
            "{}: bf16 errors {max:.3e} look like f32",
            dir.display()
        );
        assert!(
            r.ok(),
            "{} bf16 ({tol}):\n{}",
            dir.display(),
            r.failures().join("\n")
        );
        eprintln!("{}: verify bf16 ok ({})", dir.display(), worst_check(&r));
    }
}

#[test]
fn f16_on_the_cpu_is_a_clear_error() {
    let (dir, m) = model_fixtures().remove(0);
    let w = first_weights(&dir, &m);
    let inf = Inference::new(Precision::F16, true);
    let e = verify_in(&dir, &m, &w, inf)
        .map(|_| ())
        .expect_err("f16 on the CPU must be refused");
    assert!(e.to_string().contains("f16 on the CPU"), "{e}");
    let ck = dyronet_ckpt::read(&dir.join(&w)).expect("checkpoint");
    let (mut det, _) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("load");
    let e = det
        .prepare_inference(inf)
        .expect_err("f16 refused")
        .to_string();
    assert!(e.contains("f16 on the CPU") && e.contains("bf16"), "{e}");
    // Nothing was changed by the refused call.
    assert_eq!(det.model.kind(), Kind::Float);
}
