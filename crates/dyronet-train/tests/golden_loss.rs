//! Loss parity with the upstream PyTorch heads through the same code as `dyronet verify`: every
//! model fixture under the fixtures root whose manifest carries loss data is checked (SimOTA
//! assignments identical, every loss component within 1e-4 relative, on the stored head outputs
//! and through the rebuilt model); and a backward pass through a model gives usable gradients.

use std::path::PathBuf;

use dyronet_data::fixtures;
use dyronet_detectors::verify::{manifest_of, tensor, weights_files};
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_train::loss::{detection_loss, HeadOutputs, LossConfig, TalParams, Targets};
use dyronet_train::loss_verify::{verify_loss, LossCheck};
use serde_json::Value;
use tch::Device;

/// Every model fixture directory with its manifest.
fn model_fixtures() -> Vec<(PathBuf, Value)> {
    let root = fixtures::root();
    let rd = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()));
    let mut dirs: Vec<_> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    dirs.into_iter()
        .filter_map(|d| manifest_of(&d).ok().map(|(_, m)| (d, m)))
        .filter(|(_, m)| m["family"].is_string())
        .collect()
}

/// The fixtures whose manifest has a `loss` object (loss data).
fn loss_fixtures() -> Vec<(PathBuf, Value)> {
    model_fixtures()
        .into_iter()
        .filter(|(_, m)| m["loss"].is_object())
        .collect()
}

#[test]
fn loss_matches_upstream_on_every_fixture_with_loss_data() {
    let mut fails = Vec::new();
    let mut families = Vec::new();
    for (dir, m) in model_fixtures() {
        let weights = weights_files(&dir, &m);
        let Some(w) = weights.first() else {
            assert!(
                m["loss"].is_null(),
                "{}: loss data but no weights file",
                dir.display()
            );
            continue;
        };
        match verify_loss(&dir, &m, w).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            LossCheck::Absent => {}
            LossCheck::NotCovered(why) => eprintln!("{}: loss not covered: {why}", dir.display()),
            LossCheck::Checked(r) => {
                families.push(m["family"].as_str().unwrap_or_default().to_string());
                // Non-vacuous: the assignments of every call and every bn_eval component.
                let calls = m["loss"]["simota_calls"].as_array().map_or(0, Vec::len);
                assert!(
                    calls > 0,
                    "{}: no SimOTA calls in the manifest",
                    dir.display()
                );
                for tag in ["[stored head]", "[model]"] {
                    for j in 0..calls {
                        for k in [
                            "fg_mask",
                            "matched_gt_inds",
                            "gt_matched_classes",
                            "pred_ious",
                        ] {
                            let name = format!("loss.simota.call{j}.{k} {tag}");
                            assert!(
                                r.checks.iter().any(|c| c.name == name),
                                "{}: no check {name}",
                                dir.display()
                            );
                        }
                    }
                    let comps = r
                        .checks
                        .iter()
                        .filter(|c| c.name.starts_with("bn_eval") && c.name.ends_with(tag))
                        .count();
                    assert!(comps >= 6, "{}: {comps} bn_eval components", dir.display());
                }
                eprintln!("== {} ({w})", dir.display());
                for c in &r.checks {
                    eprintln!(
                        "  {:<58} abs {:.2e} rel {:.2e} {}",
                        c.name,
                        c.max_abs_err,
                        c.max_rel_err,
                        if c.ok { "ok" } else { "FAIL" }
                    );
                }
                fails.extend(
                    r.failures()
                        .into_iter()
                        .map(|f| format!("{}: {f}", dir.display())),
                );
            }
        }
    }
    for fam in ["yolox", "streamyolo", "longshortnet"] {
        assert!(
            families.iter().any(|f| f == fam),
            "no {fam} fixture with loss data under {}",
            fixtures::root().display()
        );
    }
    assert!(fails.is_empty(), "failures:\n{}", fails.join("\n"));
}

/// A manifest that lists loss data over a tensors file without it is an error naming the tensors.
#[test]
fn loss_data_listed_but_missing_is_an_error() {
    let (dir, mut m) = loss_fixtures()
        .into_iter()
        .next()
        .expect("a fixture with loss data");
    let tmp = std::env::temp_dir().join(format!("dyronet-loss-missing-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
        .expect("tensors file");
    // Keep the inputs, drop the stored head outputs.
    let kept: Vec<(String, tch::Tensor)> = tf
        .tensors
        .iter()
        .filter(|(k, _)| k.starts_with("loss.input") || k.starts_with("loss.targets"))
        .map(|(k, t)| (k.clone(), tensor(t)))
        .collect();
    assert!(!kept.is_empty());
    tch::Tensor::write_safetensors(&kept, tmp.join("partial.safetensors")).expect("write");
    m["tensors_file"] = "partial.safetensors".into();
    let e = verify_loss(&tmp, &m, "none.pth").expect_err("missing loss tensors must fail");
    let msg = e.to_string();
    assert!(
        msg.contains("loss.head_train_outputs") && msg.contains("loss.simota.call0.fg_mask"),
        "{msg}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}

/// One backward pass through each nano model with loss data (BatchNorm on batch statistics, as in
/// training): every trainable tensor gets a finite gradient, nonzero everywhere except the class
/// branch and `reg_preds` of levels without foreground anchors, which must be exactly zero.
#[test]
fn gradients_flow_through_nano_models() {
    let mut n = 0;
    for (dir, m) in loss_fixtures() {
        if m["width"].as_f64().unwrap_or(1.0) > 0.25 {
            continue;
        }
        n += 1;
        let w = weights_files(&dir, &m);
        let ck = dyronet_ckpt::read(&dir.join(&w[0])).expect("checkpoint");
        let (det, _) = Detector::from_checkpoint(&ck, true, Device::Cpu).expect("model");
        let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
            .expect("tensors");
        let get = |k: &str| tensor(tf.get(k).unwrap_or_else(|| panic!("{k}")));
        let nc = m["num_classes"].as_i64().expect("num_classes");
        let (raw, strides, cfg, targets) = match &det.model {
            Model::Yolox(y) => (
                y.forward_all(&get("loss.input"), true).raw,
                y.head.strides,
                LossConfig::yolox(nc, true),
                Targets {
                    future: get("loss.targets"),
                    current: None,
                },
            ),
            Model::StreamYolo(s) => (
                s.forward_offline(&get("loss.input"), true).raw,
                s.head.strides,
                LossConfig::tal(nc, TalParams::DYRONET_UPSTREAM),
                Targets {
                    future: get("loss.targets.future"),
                    current: Some(get("loss.targets.current")),
                },
            ),
            Model::LongShortNet(l) => (
                l.forward(&get("loss.input.short"), &get("loss.input.long"), true)
                    .raw,
                l.head.strides,
                LossConfig::tal(nc, TalParams::DYRONET_UPSTREAM),
                Targets {
                    future: get("loss.targets.future"),
                    current: Some(get("loss.targets.current")),
                },
            ), // DAMO fixtures carry no loss data (the loss needs the distillation teacher).
            Model::DamoStreamNet(_) => continue,
        };
        // Levels that hold foreground anchors: only their class branch and reg_preds see the
        // cls / IoU / L1 terms; objectness reaches every level through reg_convs.
        let sizes: Vec<i64> = raw
            .iter()
            .map(|l| l.reg.size()[2] * l.reg.size()[3])
            .collect();
        let h = HeadOutputs::from_raw(&raw, &strides).expect("head outputs");
        let out = detection_loss(&h, &targets, &cfg).expect("loss");
        assert!(out.num_fg > 0);
        let mut has_fg = vec![false; sizes.len()];
        for img in &out.images {
            let idx = img.assignment.fg_mask.nonzero().squeeze_dim(1);
            for a in Vec::<i64>::try_from(&idx).expect("indices") {
                let mut start = 0;
                for (k, &s) in sizes.iter().enumerate() {
                    if a >= start && a < start + s {
                        has_fg[k] = true;
                    }
                    start += s;
                }
            }
        }
        out.total.backward();
        let mut wrong = Vec::new();
        let mut count = 0;
        for (name, v) in det.vs.variables() {
            if !v.requires_grad() {
                continue;
            }
            count += 1;
            let g = v.grad();
            assert!(g.defined(), "{}: {name} has no gradient", dir.display());
            assert!(
                bool::try_from(g.isfinite().all()).unwrap_or(false),
                "{}: {name} has a non-finite gradient",
                dir.display()
            );
            let fg_only_level = ["head.cls_convs.", "head.cls_preds.", "head.reg_preds."]
                .iter()
                .find_map(|p| name.strip_prefix(p))
                .and_then(|rest| rest.split('.').next()?.parse::<usize>().ok());
            let want_nonzero = fg_only_level.is_none_or(|k| has_fg[k]);
            let nonzero = g.abs().max().double_value(&[]) > 0.0;
            if nonzero != want_nonzero {
                wrong.push(format!("{name}: nonzero {nonzero}"));
            }
        }
        eprintln!(
            "{}: total {:.4}, {count} trainable tensors, fg on levels {has_fg:?}",
            dir.display(),
            out.total.double_value(&[]),
        );
        assert!(count > 100);
        assert!(wrong.is_empty(), "{}: {wrong:?}", dir.display());
    }
    assert!(n > 0, "no nano fixture with loss data");
}

/// The checker is not vacuous: a manifest whose TAL `ignore_value` and one stored component are
/// changed fails exactly there. (The TAL weights cannot change a loss *value*: Σ ŵ ℓ = Σ ℓ by their
/// normalisation, so they show only in the per-GT IoUs and in the gradients, tested below.)
#[test]
fn perturbed_expectations_fail() {
    let (dir, mut m) = loss_fixtures()
        .into_iter()
        .find(|(_, m)| m["tal"].is_object() && m["width"].as_f64() == Some(0.25))
        .expect("a nano TAL fixture with loss data");
    let v = &mut m["loss"]["variants"]["bn_eval__l1_on"];
    let cls = v["cls_loss"].as_f64().expect("cls_loss");
    v["cls_loss"] = (cls * 1.001).into();
    m["tal"]["ignore_value"] = 1.7.into();
    let w = weights_files(&dir, &m);
    let LossCheck::Checked(r) = verify_loss(&dir, &m, &w[0]).expect("verify") else {
        panic!("no loss report");
    };
    let mut failed: Vec<&str> = r
        .checks
        .iter()
        .filter(|c| !c.ok)
        .map(|c| c.name.as_str())
        .collect();
    failed.sort();
    assert_eq!(
        failed,
        [
            "bn_eval__l1_on.cls_loss [model]",
            "bn_eval__l1_on.cls_loss [stored head]",
            "loss.tal_iou_per_gt.b0 [stored head]",
            "loss.tal_iou_per_gt.b1 [stored head]",
        ]
    );
}

/// The TAL weights act on the gradients (SPEC §4.4): on the stored head outputs, the gradient of
/// the IoU term (and of the L1 term) at each foreground anchor is ŵ_f times the unweighted one, and
/// ŵ_f ∝ ω_f = 1/(iou_g^γ + 1e−8) with iou_g the *stored* per-GT TAL IoU of the anchor's stored
/// matched GT: the ratio (weighted / unweighted) / ω_f is one constant over the batch.
#[test]
fn tal_weights_scale_the_gradients() {
    let mut n = 0;
    for (dir, m) in loss_fixtures() {
        if !m["tal"].is_object() {
            continue;
        }
        n += 1;
        let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
            .expect("tensors");
        let get = |k: &str| tensor(tf.get(k).unwrap_or_else(|| panic!("{k}")));
        let nc = m["num_classes"].as_i64().expect("num_classes");
        let gamma = m["tal"]["gamma"].as_f64().expect("gamma");
        let hw = m["input_size_hw"].as_array().expect("input_size_hw");
        let (ih, iw) = (hw[0].as_i64().expect("h"), hw[1].as_i64().expect("w"));
        let level_hw: Vec<(i64, i64)> = [8, 16, 32].iter().map(|s| (ih / s, iw / s)).collect();
        let tal = TalParams {
            gamma,
            ignore_thr: m["tal"]["ignore_thr"].as_f64().expect("thr"),
            ignore_value: m["tal"]["ignore_value"].as_f64().expect("value"),
        };
        // d(term)/d(input) for the TAL loss and for the same loss without TAL weights.
        let grads = |cfg: &LossConfig, l1: bool| {
            let p = get("loss.head_train_outputs").set_requires_grad(true);
            let o = get("loss.origin_preds").set_requires_grad(true);
            let h = HeadOutputs::from_tensors(
                p.shallow_clone(),
                o.shallow_clone(),
                &level_hw,
                &[8, 16, 32],
            )
            .expect("head outputs");
            let t = Targets {
                future: get("loss.targets.future"),
                current: Some(get("loss.targets.current")),
            };
            let out = detection_loss(&h, &t, cfg).expect("loss");
            if l1 {
                out.l1.backward();
                o.grad()
            } else {
                out.iou.backward();
                p.grad().narrow(2, 0, 4)
            }
        };
        let plain = LossConfig {
            tal: None,
            ..LossConfig::tal(nc, tal)
        };
        for l1 in [false, true] {
            let (g1, g0) = (grads(&LossConfig::tal(nc, tal), l1), grads(&plain, l1));
            let mut ratios = Vec::new();
            let mut omegas = Vec::new();
            let mut call = 0;
            for b in 0..g1.size()[0] {
                let key = format!("loss.tal_iou_per_gt.b{b}");
                let Some(ious) = tf.get(&key) else { continue };
                let ious = ious.to_f32();
                let p = format!("loss.simota.call{call}");
                call += 1;
                let mask = tf.get(&format!("{p}.fg_mask")).expect("fg_mask").to_f32();
                let gt = tf
                    .get(&format!("{p}.matched_gt_inds"))
                    .expect("gt")
                    .to_f32();
                let fg = mask
                    .iter()
                    .enumerate()
                    .filter(|(_, &v)| v != 0.0)
                    .map(|(a, _)| a);
                for (a, &g) in fg.zip(&gt) {
                    let row = |t: &tch::Tensor| {
                        Vec::<f64>::try_from(&t.get(b).get(a as i64).to_kind(tch::Kind::Double))
                            .expect("row")
                    };
                    let (w, u) = (row(&g1), row(&g0));
                    let uu: f64 = u.iter().map(|x| x * x).sum();
                    if uu == 0.0 {
                        continue;
                    }
                    ratios.push(w.iter().zip(&u).map(|(x, y)| x * y).sum::<f64>() / uu);
                    omegas.push(1.0 / (f64::from(ious[g as usize]).powf(gamma) + 1e-8));
                }
            }
            assert!(
                ratios.len() > 5,
                "{}: {} fg anchors",
                dir.display(),
                ratios.len()
            );
            let distinct = omegas
                .iter()
                .any(|w| (w - omegas[0]).abs() > 1e-3 * omegas[0]);
            assert!(
                distinct,
                "{}: every ω equal, the test shows nothing",
                dir.display()
            );
            let c: Vec<f64> = ratios.iter().zip(&omegas).map(|(r, w)| r / w).collect();
            let spread = c
                .iter()
                .map(|x| (x - c[0]).abs() / c[0].abs())
                .fold(0.0, f64::max);
            eprintln!(
                "{} {}: {} fg anchors, (weighted/unweighted)/ω = {:.5} ± {spread:.1e}",
                dir.display(),
                if l1 { "L1" } else { "IoU" },
                c.len(),
                c[0]
            );
            assert!(spread < 1e-4, "{}: spread {spread}", dir.display());
        }
    }
    assert!(n > 0, "no TAL fixture with loss data");
}
