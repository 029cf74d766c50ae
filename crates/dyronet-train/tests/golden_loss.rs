//! Loss parity with the upstream PyTorch heads through the same code as `dyronet verify`: every
//! model fixture under the fixtures root whose manifest carries loss data is checked (SimOTA
//! assignments identical on the stored head outputs, identical up to near-ties the data evidences
//! through the rebuilt model; every loss component within 1e-4 relative); and a backward pass
//! through a model gives usable gradients. What the tests expect of a fixture is read from it.

use std::path::PathBuf;

use dyronet_data::fixtures;
use dyronet_detectors::verify::{manifest_of, tensor, weights_files};
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_train::loss::{detection_loss, HeadOutputs, LossConfig, TalParams, Targets};
use dyronet_train::loss_verify::{verify_loss, LossCheck, COMPONENT_REL_TOL};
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
                }
                // The near-tie evidence of the model's assignment, per call.
                for j in 0..calls {
                    let name = format!("loss.simota.call{j}.near_ties [model]");
                    let c = r.checks.iter().find(|c| c.name == name);
                    let c = c.unwrap_or_else(|| panic!("{}: no check {name}", dir.display()));
                    eprintln!("  {name}: {}", c.note.as_deref().unwrap_or_default());
                }
                // Every component the manifest lists, of every variant, in its runs.
                let variants = m["loss"]["variants"].as_object().expect("loss.variants");
                assert!(!variants.is_empty(), "{}: no loss variants", dir.display());
                for (name, values) in variants {
                    let keys = values.as_object().expect("variant values");
                    assert!(!keys.is_empty(), "{}: {name} has no values", dir.display());
                    let tags: &[&str] = if name.starts_with("bn_eval") {
                        &["[stored head]", "[model]"]
                    } else {
                        &["[model, BN batch statistics]"]
                    };
                    for tag in tags {
                        for key in keys.keys() {
                            let check = format!("{name}.{key} {tag}");
                            assert!(
                                r.checks.iter().any(|c| c.name == check),
                                "{}: no check {check}",
                                dir.display()
                            );
                        }
                    }
                }
                // Accepted near-ties (if any) are named in the notes of the assignment checks.
                let ties: Vec<String> = r
                    .checks
                    .iter()
                    .filter_map(|c| {
                        let n = c.note.as_deref()?;
                        n.contains("accepted (").then(|| format!("{}: {n}", c.name))
                    })
                    .collect();
                eprintln!(
                    "{}: {} assignment check(s) with accepted near-ties{}",
                    dir.display(),
                    ties.len(),
                    ties.iter()
                        .map(|t| format!("\n    {t}"))
                        .collect::<String>()
                );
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

/// One backward pass through each nano model with loss data (the narrowest `width` the fixtures
/// have; BatchNorm on batch statistics, as in training): every trainable tensor gets a finite
/// gradient, nonzero everywhere except the class branch and `reg_preds` of levels without
/// foreground anchors, which must be exactly zero.
#[test]
fn gradients_flow_through_nano_models() {
    let mut n = 0;
    let width = |m: &Value| m["width"].as_f64().unwrap_or(f64::INFINITY);
    let narrowest = loss_fixtures_narrowest_first()
        .first()
        .map_or(f64::INFINITY, |(_, m)| width(m));
    for (dir, m) in loss_fixtures() {
        if width(&m) > narrowest {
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

/// The loss fixtures, narrowest model first (the manifest's `width`).
fn loss_fixtures_narrowest_first() -> Vec<(PathBuf, Value)> {
    let mut v = loss_fixtures();
    v.sort_by(|a, b| {
        let w = |m: &Value| m["width"].as_f64().unwrap_or(f64::INFINITY);
        w(&a.1).total_cmp(&w(&b.1))
    });
    v
}

/// The stored per-GT TAL IoUs (`loss.tal_iou_per_gt.b*`) of a fixture, by key.
fn stored_tal_ious(dir: &std::path::Path, m: &Value) -> Vec<(String, Vec<f32>)> {
    let tf = dyronet_ckpt::read(&dir.join(m["tensors_file"].as_str().expect("tensors_file")))
        .expect("tensors file");
    tf.tensors
        .iter()
        .filter(|(k, _)| k.starts_with("loss.tal_iou_per_gt.b"))
        .map(|(k, t)| (k.clone(), t.to_f32()))
        .collect()
}

/// The checker is not vacuous: a manifest whose TAL `ignore_value` and one stored component are
/// changed fails exactly there. (The TAL weights cannot change a loss *value*: Σ ŵ ℓ = Σ ℓ by their
/// normalisation, so they show only in the per-GT IoUs and in the gradients, tested below.) What
/// must fail is read from the fixture: the first bn_eval variant of `loss.variants`, and the
/// stored `loss.tal_iou_per_gt.b*` that hold the manifest's `ignore_value`.
#[test]
fn perturbed_expectations_fail() {
    let (dir, mut m) = loss_fixtures_narrowest_first()
        .into_iter()
        .find(|(_, m)| m["tal"].is_object())
        .expect("a TAL fixture with loss data");
    let variant = m["loss"]["variants"]
        .as_object()
        .and_then(|vs| vs.keys().find(|k| k.starts_with("bn_eval")).cloned())
        .expect("a bn_eval loss variant");
    let ignore = m["tal"]["ignore_value"].as_f64().expect("tal.ignore_value");
    let mut expected: Vec<String> = stored_tal_ious(&dir, &m)
        .into_iter()
        .filter(|(_, v)| v.iter().any(|&x| f64::from(x) == ignore))
        .map(|(k, _)| format!("{k} [stored head]"))
        .collect();
    assert!(
        !expected.is_empty(),
        "{}: no stored TAL IoU holds ignore_value {ignore}: the perturbation shows nothing",
        dir.display()
    );
    expected.push(format!("{variant}.cls_loss [model]"));
    expected.push(format!("{variant}.cls_loss [stored head]"));
    expected.sort();
    let v = &mut m["loss"]["variants"][&variant];
    let cls = v["cls_loss"].as_f64().expect("cls_loss");
    // 10× the component tolerance.
    v["cls_loss"] = (cls * (1.0 + 10.0 * COMPONENT_REL_TOL)).into();
    m["tal"]["ignore_value"] = (ignore + 0.2).into();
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
    assert_eq!(failed, expected);
}

/// An assignment the fixture did not make fails through both runs, and no near-tie excuses it:
/// one foreground anchor of the first call (the one with the highest stored IoU) is given to the
/// GT whose box lies farthest from the anchor's stored predicted box and does not overlap it.
/// That GT's cost there carries 3·ln(1e8) ≈ 55 of IoU cost more than a matched GT's, so no cost
/// of it is near the anchor's real GT's (nor near its k-th lowest).
#[test]
fn perturbed_assignment_fails() {
    let (dir, m) = loss_fixtures_narrowest_first()
        .into_iter()
        .next()
        .expect("a fixture with loss data");
    let tf_name = m["tensors_file"].as_str().expect("tensors_file");
    let tf = dyronet_ckpt::read(&dir.join(tf_name)).expect("tensors file");
    let get = |k: &str| tf.get(k).unwrap_or_else(|| panic!("{k}")).to_f32();
    let mask = get("loss.simota.call0.fg_mask");
    let gts = get("loss.simota.call0.matched_gt_inds");
    let ious = get("loss.simota.call0.pred_ious");
    let fg: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] != 0.0).collect();
    let i = (0..ious.len())
        .max_by(|&a, &b| ious[a].total_cmp(&ious[b]))
        .expect("a foreground anchor");
    let anchor = fg[i];
    // The first image with future GT is call 0; its GT rows and the anchor's predicted box.
    let future = if m["tal"].is_object() {
        "loss.targets.future"
    } else {
        "loss.targets"
    };
    let shape = tf.get(future).expect("targets").shape.clone();
    let (rows, cols) = (shape[1], shape[2]);
    let t = get(future);
    let image = (0..shape[0])
        .find(|&b| (0..rows).any(|r| t[(b * rows + r) * cols..][..5].iter().sum::<f32>() > 0.0))
        .expect("an image with GT");
    let preds = tf.get("loss.head_train_outputs").expect("head outputs");
    let (a_n, ch) = (preds.shape[1], preds.shape[2]);
    let p = &preds.to_f32()[(image * a_n + anchor) * ch..][..4];
    let gt_box = |g: usize| &t[(image * rows + g) * cols + 1..][..4];
    let overlap = |b: &[f32]| {
        let d = |k: usize| (p[k] - b[k]).abs() < (p[k + 2] + b[k + 2]) / 2.0;
        d(0) && d(1)
    };
    let dist = |b: &[f32]| (p[0] - b[0]).hypot(p[1] - b[1]);
    let n_gt = (0..rows)
        .filter(|&r| t[(image * rows + r) * cols..][..5].iter().sum::<f32>() > 0.0)
        .count();
    let wrong = (0..n_gt)
        .filter(|&g| g != gts[i] as usize && !overlap(gt_box(g)))
        .max_by(|&a, &b| dist(gt_box(a)).total_cmp(&dist(gt_box(b))))
        .expect("a GT that does not overlap the anchor's box");
    let mut moved = gts.clone();
    moved[i] = wrong as f32;

    let tmp = std::env::temp_dir().join(format!("dyronet-loss-moved-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let mut all: Vec<(String, tch::Tensor)> = tf
        .tensors
        .iter()
        .filter(|(k, _)| k != "loss.simota.call0.matched_gt_inds")
        .map(|(k, t)| (k.clone(), tensor(t)))
        .collect();
    all.push((
        "loss.simota.call0.matched_gt_inds".into(),
        tch::Tensor::from_slice(&moved),
    ));
    tch::Tensor::write_safetensors(&all, tmp.join(tf_name)).expect("write");
    let w = weights_files(&dir, &m);
    let weights = dir.join(&w[0]).display().to_string();
    let LossCheck::Checked(r) = verify_loss(&tmp, &m, &weights).expect("verify") else {
        panic!("no loss report");
    };
    std::fs::remove_dir_all(&tmp).ok();
    for tag in ["[stored head]", "[model]"] {
        let name = format!("loss.simota.call0.matched_gt_inds {tag}");
        let c = r.checks.iter().find(|c| c.name == name).expect("check");
        assert!(
            !c.ok,
            "{name} passed with anchor {anchor} moved to GT {wrong}"
        );
        let note = c.note.as_deref().unwrap_or_default();
        assert!(note.contains(&format!("anchor {anchor}")), "{name}: {note}");
        assert!(!note.contains("accepted ("), "{name}: {note}");
    }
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

/// The first open decision a `near_ties` note lists: (anchor, its possible outcomes, `None` =
/// background).
fn first_open_decision(note: &str) -> Option<(usize, Vec<Option<usize>>)> {
    let rest = note.split_once("within tolerance: ")?.1;
    let (head, _) = rest.split_once(" (")?;
    let (a, outs) = head.strip_prefix("anchor ")?.split_once(": ")?;
    let outs = outs
        .split(" or ")
        .map(|o| match o {
            "background" => Some(None),
            _ => o.strip_prefix("GT ")?.parse().ok().map(Some),
        })
        .collect::<Option<Vec<_>>>()?;
    Some((a.parse().ok()?, outs))
}

/// End to end on real data: where the model's evidence shows a decision open within tolerance,
/// a fixture whose assignment takes the other outcome there is accepted through the model (one
/// near-tie, named) but not on the stored head outputs (exact), and the model's components are
/// then compared under the fixture's assignment: with the manifest's `num_fg` ratio moved to that
/// assignment, the model's passes (ours + Δ) while the stored head's fails.
#[test]
fn an_evidenced_tie_is_accepted_and_the_loss_follows_the_fixture_assignment() {
    // A fixture, call and anchor whose decision is open, from the model's own report.
    let mut found = None;
    for (dir, m) in loss_fixtures_narrowest_first() {
        let w = weights_files(&dir, &m);
        let LossCheck::Checked(r) = verify_loss(&dir, &m, &w[0]).expect("verify") else {
            continue;
        };
        let open = r.checks.iter().find_map(|c| {
            let j: usize = c
                .name
                .strip_prefix("loss.simota.call")?
                .strip_suffix(".near_ties [model]")?
                .parse()
                .ok()?;
            let (a, outs) = first_open_decision(c.note.as_deref()?)?;
            Some((j, a, outs))
        });
        if let Some(o) = open {
            found = Some((dir, m, w[0].clone(), o));
            break;
        }
    }
    let (dir, mut m, weights, (call, anchor, outcomes)) =
        found.expect("no fixture has a decision open within tolerance: nothing to show");
    let tf_name = m["tensors_file"]
        .as_str()
        .expect("tensors_file")
        .to_string();
    let tf = dyronet_ckpt::read(&dir.join(&tf_name)).expect("tensors file");
    let get = |k: &str| tf.get(k).unwrap_or_else(|| panic!("{k}")).to_f32();
    let p = format!("loss.simota.call{call}");
    let mut mask = get(&format!("{p}.fg_mask"));
    let fg: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] != 0.0).collect();
    let mut entries: Vec<(usize, f32, f32, f32)> = fg
        .iter()
        .zip(get(&format!("{p}.matched_gt_inds")))
        .zip(get(&format!("{p}.pred_ious")))
        .zip(get(&format!("{p}.gt_matched_classes")))
        .map(|(((&a, g), i), c)| (a, g, i, c))
        .collect();
    let now = entries.iter().find(|e| e.0 == anchor).map(|e| e.1 as usize);
    let other = *outcomes
        .iter()
        .find(|&&o| o != now)
        .expect("an outcome other than the fixture's");
    // The call's image (the call-th image with future GT) and its GT rows.
    let future = if m["tal"].is_object() {
        "loss.targets.future"
    } else {
        "loss.targets"
    };
    let shape = tf.get(future).expect("targets").shape.clone();
    let (rows, cols) = (shape[1], shape[2]);
    let t = get(future);
    let row = |b: usize, g: usize| &t[(b * rows + g) * cols..][..5];
    let with_gt = |b: usize| (0..rows).any(|g| row(b, g).iter().sum::<f32>() > 0.0);
    let image = (0..shape[0])
        .filter(|&b| with_gt(b))
        .nth(call)
        .expect("the call's image");
    entries.retain(|e| e.0 != anchor);
    match other {
        None => mask[anchor] = 0.0,
        Some(g) => {
            let preds = tf.get("loss.head_train_outputs").expect("head outputs");
            let (a_n, ch) = (preds.shape[1], preds.shape[2]);
            let b: Vec<f64> = preds.to_f32()[(image * a_n + anchor) * ch..][..4]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let gt: Vec<f64> = row(image, g)[1..].iter().map(|&v| f64::from(v)).collect();
            let side = |d: usize| {
                let lo = (b[d] - b[d + 2] / 2.0).max(gt[d] - gt[d + 2] / 2.0);
                let hi = (b[d] + b[d + 2] / 2.0).min(gt[d] + gt[d + 2] / 2.0);
                (hi - lo).max(0.0)
            };
            let inter = side(0) * side(1);
            let iou = inter / (b[2] * b[3] + gt[2] * gt[3] - inter);
            mask[anchor] = 1.0;
            entries.push((anchor, g as f32, iou as f32, row(image, g)[0]));
            entries.sort_by_key(|e| e.0);
        }
    }
    let n_old = fg.len() as f64;
    let n_new = entries.len() as f64;
    m["loss"]["simota_calls"][call]["num_fg"] = (entries.len() as i64).into();
    let variants: Vec<String> = m["loss"]["variants"]
        .as_object()
        .expect("variants")
        .keys()
        .filter(|k| k.starts_with("bn_eval"))
        .cloned()
        .collect();
    // num_fg / num_gt over the batch moves by (n_new − n_old) / num_gt.
    let total_fg: f64 = m["loss"]["simota_calls"]
        .as_array()
        .expect("calls")
        .iter()
        .map(|c| c["num_fg"].as_f64().expect("num_fg"))
        .sum();
    for v in &variants {
        let r = &mut m["loss"]["variants"][v]["num_fg"];
        let ratio = r.as_f64().expect("num_fg ratio");
        let old_total = total_fg - n_new + n_old;
        *r = (ratio * total_fg / old_total).into();
    }
    let tmp = std::env::temp_dir().join(format!("dyronet-loss-tie-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let replaced = [
        format!("{p}.fg_mask"),
        format!("{p}.matched_gt_inds"),
        format!("{p}.pred_ious"),
        format!("{p}.gt_matched_classes"),
    ];
    let mut all: Vec<(String, tch::Tensor)> = tf
        .tensors
        .iter()
        .filter(|(k, _)| !replaced.contains(k))
        .map(|(k, t)| (k.clone(), tensor(t)))
        .collect();
    let col = |f: fn(&(usize, f32, f32, f32)) -> f32| {
        tch::Tensor::from_slice(&entries.iter().map(f).collect::<Vec<f32>>())
    };
    all.push((replaced[0].clone(), tch::Tensor::from_slice(&mask)));
    all.push((replaced[1].clone(), col(|e| e.1)));
    all.push((replaced[2].clone(), col(|e| e.2)));
    all.push((replaced[3].clone(), col(|e| e.3)));
    tch::Tensor::write_safetensors(&all, tmp.join(&tf_name)).expect("write");
    let w = dir.join(&weights).display().to_string();
    let LossCheck::Checked(r) = verify_loss(&tmp, &m, &w).expect("verify") else {
        panic!("no loss report");
    };
    std::fs::remove_dir_all(&tmp).ok();
    let check = |name: &str| {
        r.checks
            .iter()
            .find(|c| c.name == name)
            .unwrap_or_else(|| panic!("no check {name}"))
    };
    let moved = |tag: &str| {
        let key = if other.is_none() || now.is_none() {
            "fg_mask"
        } else {
            "matched_gt_inds"
        };
        check(&format!("{p}.{key} {tag}"))
    };
    let c = moved("[stored head]");
    assert!(!c.ok, "{}: passed on identical inputs", c.name);
    let c = moved("[model]");
    let note = c.note.as_deref().unwrap_or_default();
    assert!(
        c.ok && note.contains("1 near-tie accepted"),
        "{}: {note}",
        c.name
    );
    assert!(note.contains(&format!("anchor {anchor}")), "{note}");
    for k in [
        "num_fg",
        "fg_mask",
        "matched_gt_inds",
        "gt_matched_classes",
        "pred_ious",
    ] {
        let c = check(&format!("{p}.{k} [model]"));
        assert!(c.ok, "{}: {:?}", c.name, c.note);
    }
    for v in &variants {
        let c = check(&format!("{v}.reference_loss [model]"));
        assert!(c.ok, "{}: {:?}", c.name, c.note);
        let c = check(&format!("{v}.num_fg [model]"));
        assert!(
            c.ok && c.note.as_deref().unwrap_or_default().contains("Δ"),
            "{c:?}"
        );
        let c = check(&format!("{v}.num_fg [stored head]"));
        assert!(!c.ok, "{}: passed with the moved ratio", c.name);
    }
    eprintln!(
        "{}: call {call} anchor {anchor} moved from {now:?} to {other:?}: {note}",
        dir.display()
    );
}
