//! Scale presets (nano / tiny / s / m / l), the depthwise variant, and the LongShortNet fusion
//! variants: structure checks against published facts and round trips through the zoo's
//! checkpoint detection.

use dyronet_detectors::longshort::{LongShortConfig, LongShortNet, MergeForm};
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::zoo::{Detector, Family, ModelSpec};
use dyronet_detectors::Scale;
use tch::{nn, Device, Tensor};

fn param_count(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(Tensor::numel)
        .sum::<usize>() as i64
}

/// Save a VarStore as safetensors and read it back with the project's own reader.
fn as_checkpoint(vs: &nn::VarStore, name: &str) -> dyronet_ckpt::Checkpoint {
    let path = std::env::temp_dir().join(format!(
        "dyronet-presets-{}-{name}.safetensors",
        std::process::id()
    ));
    vs.save(&path).expect("save");
    let ck = dyronet_ckpt::read(&path).expect("read back");
    let _ = std::fs::remove_file(&path);
    ck
}

/// A deterministic image-like input `[1, c, h, w]` in 0..255 (no RNG: smooth waves per channel).
fn pattern(c: i64, h: i64, w: i64) -> Tensor {
    let v: Vec<f32> = (0..c * h * w)
        .map(|i| {
            let (ch, y, x) = (i / (h * w), (i / w) % h, i % w);
            let t = 0.37 * x as f32 + 0.23 * y as f32 + 1.1 * ch as f32;
            127.5 + 100.0 * t.sin() + 27.0 * (0.61 * (x * y) as f32).cos()
        })
        .collect();
    Tensor::from_slice(&v).reshape([1, c, h, w])
}

/// The YOLOX README's model table: YOLOX-Nano 0.91 M and YOLOX-Tiny 5.06 M parameters (COCO, 80
/// classes). An independent check of the depthwise structure (DWConv in stages, bottlenecks,
/// PAFPN down-sampling and head) and of the tiny width.
#[test]
fn yolox_nano_and_tiny_parameter_counts_match_the_published_table() {
    for (scale, published_m) in [(Scale::NANO, 0.91), (Scale::TINY, 5.06)] {
        let vs = nn::VarStore::new(Device::Cpu);
        let _m = Yolox::new(&vs.root(), scale, 80);
        let n = param_count(&vs) as f64 / 1e6;
        eprintln!("{scale:?}: {n:.4} M parameters (published {published_m} M)");
        assert!(
            (n - published_m).abs() < 0.005,
            "{scale:?}: {n:.4} M parameters, published {published_m} M"
        );
    }
}

#[test]
fn preset_table_names_round_trip() {
    for (name, s) in Scale::PRESETS {
        assert_eq!(Scale::preset(name), Some(s));
        assert_eq!(Scale::preset(&name.to_uppercase()), Some(s));
        assert_eq!(s.name(), Some(name));
    }
    assert_eq!(
        Scale::NANO_FIXTURE.name(),
        None,
        "the fixtures' nano is not YOLOX-Nano"
    );
    assert!(Scale::preset("xl").is_none());
}

#[test]
fn depthwise_checkpoints_are_detected_and_run() {
    let vs = nn::VarStore::new(Device::Cpu);
    let _m = Yolox::new(&vs.root(), Scale::NANO, 8);
    let keys: Vec<String> = vs.variables().into_keys().collect();
    assert!(keys
        .iter()
        .any(|k| k == "backbone.backbone.dark2.0.dconv.conv.weight"));
    assert!(keys
        .iter()
        .any(|k| k == "head.cls_convs.0.1.pconv.bn.running_var"));
    assert!(keys
        .iter()
        .any(|k| k == "backbone.bu_conv2.dconv.conv.weight"));
    let ck = as_checkpoint(&vs, "nano");
    let spec = ModelSpec::from_checkpoint(&ck).expect("spec");
    assert_eq!(spec.family, Family::Yolox);
    assert_eq!(spec.scale, Scale::NANO);
    let (det, report) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("load");
    assert!(report.is_exact());
    let x = pattern(3, 64, 96);
    let out = tch::no_grad(|| det.detect(&x, &[]));
    // 8×12 + 4×6 + 2×3 anchors, 5 + 8 channels.
    assert_eq!(out.size(), [1, 126, 13]);
}

fn tiny_config(merge: MergeForm, shortcut: bool) -> LongShortConfig {
    // Width 0.25: neck channels C = (64, 128, 256).
    let c = [64, 128, 256];
    let half = [32, 64, 128];
    let (short, long) = match merge {
        // cat[short, long] = C
        MergeForm::PureConcat => (vec![(half, 1)], vec![([10, 21, 42], 2), ([12, 22, 44], 1)]),
        // cat[short, jian(long)]: short C/2, long anything
        MergeForm::LongFusion => (vec![(half, 1)], vec![([10, 21, 42], 3)]),
        // jian(short), jian(long): both at C
        MergeForm::Concat => (vec![(c, 1)], vec![([20, 42, 84], 2), ([24, 44, 88], 1)]),
        // short + long: both at C
        MergeForm::Add => (vec![(c, 1)], vec![([20, 42, 84], 2), ([24, 44, 88], 1)]),
    };
    LongShortConfig {
        short,
        long,
        merge,
        shortcut,
    }
}

/// All four LSFM forms, with and without the model-level shortcut: the model builds, runs, and its
/// checkpoint is recognised as the same layout (the shortcut has no parameters and is reported as
/// the released default).
#[test]
fn longshort_fusion_variants_build_run_and_round_trip() {
    let x = pattern(3, 64, 64);
    let long = pattern(9, 64, 64);
    for merge in [
        MergeForm::PureConcat,
        MergeForm::LongFusion,
        MergeForm::Concat,
        MergeForm::Add,
    ] {
        let mut outs = Vec::new();
        let mut first: Option<nn::VarStore> = None;
        for shortcut in [true, false] {
            let cfg = tiny_config(merge, shortcut);
            let mut vs = nn::VarStore::new(Device::Cpu);
            let m = LongShortNet::new(&vs.root(), Scale::NANO_FIXTURE, 8, cfg.clone());
            // Same weights for both shortcut settings: the second model gets the first's values
            // (the shortcut has no parameters, so both have the same variables).
            if let Some(vs1) = &first {
                vs.copy(vs1).expect("same variables");
                let (a, b) = (vs1.variables(), vs.variables());
                assert_eq!(a.len(), b.len());
                for (k, t) in &a {
                    assert!(t.equal(&b[k]), "{merge:?}: {k} differs after the copy");
                }
            }
            let o = tch::no_grad(|| m.forward(&x, &long, false));
            for (k, f) in o.fused.iter().enumerate() {
                assert_eq!(f.size()[1], [64, 128, 256][k], "{merge:?} level {k}");
            }
            assert_eq!(o.decoded.size(), [1, 84, 13]);
            if merge == MergeForm::Concat || merge == MergeForm::LongFusion {
                assert!(vs.variables().contains_key("jian2.conv.weight"));
            } else {
                assert!(!vs.variables().contains_key("jian2.conv.weight"));
            }
            let ck = as_checkpoint(&vs, &format!("{merge:?}-{shortcut}"));
            let spec = ModelSpec::from_checkpoint(&ck).expect("spec");
            let got = spec.longshort.expect("layout");
            assert_eq!(got.merge, merge);
            assert_eq!(got.short, cfg.short);
            assert_eq!(got.long, cfg.long);
            outs.push((o.fused, o.frames));
            first.get_or_insert(vs);
        }
        // The shortcut adds the short frame's backbone-neck output: the two settings differ, by
        // exactly that output (same weights, same input).
        let ((with, frames), (without, frames_without)) = (&outs[0], &outs[1]);
        let d = (&with[0] - &without[0]).abs().max().double_value(&[]);
        assert!(d > 0.0, "{merge:?}: shortcut made no difference");
        for k in 0..3 {
            assert!(
                frames[0][k].equal(&frames_without[0][k]),
                "{merge:?} level {k}: the backbone-neck differs between the two models"
            );
            let added = &with[k] - &without[k];
            let want = &frames[0][k];
            let e = (&added - want).abs().max().double_value(&[]);
            assert!(
                want.abs().max().double_value(&[]) > 0.0,
                "{merge:?} level {k}: zero backbone-neck output"
            );
            // (a + f) − a = f up to float32 rounding of the sums' magnitude.
            let mag = with[k].abs().max().double_value(&[]);
            assert!(
                e <= 1e-5 * (1.0 + mag),
                "{merge:?} level {k}: shortcut on − off differs from the frame-t features by {e}"
            );
        }
    }
}
