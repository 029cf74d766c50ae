//! Loss parity with a model fixture's `loss.*` data (SPEC §4; fixtures README "Loss fixtures"),
//! shared by the golden tests and `dyronet verify`.
//!
//! Two sources of head outputs are checked against every stored value:
//! * `[stored head]`: the loss alone on the stored `loss.head_train_outputs` / `loss.origin_preds`
//!   (the `bn_eval` head outputs): the SimOTA assignment must be identical (fg mask, matched GT,
//!   classes exactly, IoUs to 1e-6) and every `bn_eval` loss component within 1e-4 relative;
//! * `[model]`: the fixture's model rebuilt from its checkpoint and run on `loss.input*` in train
//!   mode with BatchNorm on running statistics (`bn_eval`): head outputs within the `verify`
//!   tolerance, assignments identical (IoUs within 1e-4 relative), components within 1e-4 relative;
//!   and with BatchNorm on batch statistics (`bn_train`): components within 1e-4 relative.

use std::collections::BTreeSet;
use std::path::Path;

use dyronet_ckpt::Checkpoint;
use dyronet_detectors::verify::{tensor, Check, Report, VerifyError};
use dyronet_detectors::zoo::{Detector, Model};
use serde_json::Value;
use tch::{Device, Kind, Tensor};

use crate::loss::{detection_loss, HeadOutputs, LossConfig, LossOutput, TalParams, Targets};

/// Relative tolerance of every loss component.
pub const COMPONENT_REL_TOL: f64 = 1e-4;
/// Absolute tolerance of the matched IoUs when the loss runs on the stored head outputs.
pub const STORED_IOU_TOL: f64 = 1e-6;

/// What a fixture says about the loss.
#[derive(Debug)]
pub enum LossCheck {
    /// The manifest has no `loss` entry.
    Absent,
    /// The manifest says the loss is not covered (e.g. DAMO-StreamNet needs its teacher).
    NotCovered(String),
    Checked(Report),
}

/// One `manifest.loss.variants` entry, e.g. `bn_eval__l1_on`.
#[derive(Debug)]
struct Variant<'a> {
    name: &'a str,
    bn_eval: bool,
    use_l1: bool,
    values: &'a Value,
}

fn fixture_err(m: impl Into<String>) -> VerifyError {
    VerifyError::Fixture(m.into())
}

fn variants(loss: &Value) -> Result<Vec<Variant<'_>>, VerifyError> {
    let vs = loss["variants"]
        .as_object()
        .ok_or_else(|| fixture_err("manifest loss has no variants object"))?;
    vs.iter()
        .map(|(name, values)| {
            let (bn, l1) = name.split_once("__").ok_or_else(|| {
                fixture_err(format!(
                    "loss variant {name:?} is not <bn_eval|bn_train>__<l1_on|l1_off>"
                ))
            })?;
            let bn_eval = match bn {
                "bn_eval" => true,
                "bn_train" => false,
                _ => {
                    return Err(fixture_err(format!(
                        "loss variant {name:?}: unknown BN mode"
                    )))
                }
            };
            let use_l1 = match l1 {
                "l1_on" => true,
                "l1_off" => false,
                _ => {
                    return Err(fixture_err(format!(
                        "loss variant {name:?}: unknown L1 mode"
                    )))
                }
            };
            Ok(Variant {
                name,
                bn_eval,
                use_l1,
                values,
            })
        })
        .collect()
}

struct Checker<'a> {
    tf: &'a Checkpoint,
    checks: Vec<Check>,
    compared: BTreeSet<String>,
}

impl Checker<'_> {
    fn push(&mut self, key: &str, tag: &str, abs: f64, rel: f64, ok: bool, note: Option<String>) {
        self.compared.insert(key.to_string());
        self.checks.push(Check {
            name: format!("{key} {tag}"),
            max_abs_err: abs,
            max_rel_err: rel,
            ok,
            note,
        });
    }

    fn stored(&self, key: &str) -> Result<Vec<f32>, VerifyError> {
        self.tf
            .get(key)
            .map(|t| t.to_f32())
            .ok_or_else(|| fixture_err(format!("tensors file has no {key}")))
    }

    /// Element-wise: max abs / rel error, ok iff every |a − b| ≤ abs_tol + rel_tol·|b|.
    fn values(
        &mut self,
        key: &str,
        tag: &str,
        ours: &[f64],
        abs_tol: f64,
        rel_tol: f64,
    ) -> Result<(), VerifyError> {
        let tol: Vec<f64> = self
            .stored(key)?
            .iter()
            .map(|&b| abs_tol + rel_tol * f64::from(b).abs())
            .collect();
        self.values_within(key, tag, ours, &tol)
    }

    /// `ours` against the stored values, element by element within `tol`.
    fn values_within(
        &mut self,
        key: &str,
        tag: &str,
        ours: &[f64],
        tol: &[f64],
    ) -> Result<(), VerifyError> {
        let want = self.stored(key)?;
        if want.len() != ours.len() || tol.len() != ours.len() {
            self.push(
                key,
                tag,
                f64::INFINITY,
                f64::INFINITY,
                false,
                Some(format!("{} values, expected {}", ours.len(), want.len())),
            );
            return Ok(());
        }
        let (mut abs, mut rel, mut bad) = (0f64, 0f64, 0usize);
        for ((&a, &b), &t) in ours.iter().zip(&want).zip(tol) {
            let b = f64::from(b);
            let d = (a - b).abs();
            abs = abs.max(d);
            rel = rel.max(if b == 0.0 { d } else { d / b.abs() });
            if d > t || d.is_nan() {
                bad += 1;
            }
        }
        let note = (bad > 0).then(|| format!("{bad} of {} differ", want.len()));
        self.push(key, tag, abs, rel, bad == 0, note);
        Ok(())
    }

    fn assignments(
        &mut self,
        out: &LossOutput,
        calls: &[Value],
        tag: &str,
        iou_abs: f64,
        iou_rel: f64,
    ) -> Result<(), VerifyError> {
        let ok = out.images.len() == calls.len();
        self.push(
            "loss.simota",
            tag,
            0.0,
            0.0,
            ok,
            (!ok).then(|| {
                format!(
                    "{} images with GT, the fixture has {} SimOTA calls",
                    out.images.len(),
                    calls.len()
                )
            }),
        );
        for (j, (img, call)) in out.images.iter().zip(calls).enumerate() {
            let a = &img.assignment;
            let p = format!("loss.simota.call{j}");
            let f = |t: &Tensor| -> Vec<f64> {
                Vec::<f64>::try_from(&t.to_device(Device::Cpu).to_kind(Kind::Double))
                    .unwrap_or_default()
            };
            if let Some(n) = call["num_fg"].as_i64() {
                let ok = n == a.num_fg;
                self.push(
                    &format!("{p}.num_fg"),
                    tag,
                    (n - a.num_fg).abs() as f64,
                    0.0,
                    ok,
                    (!ok).then(|| format!("{} foreground anchors, expected {n}", a.num_fg)),
                );
            }
            self.values(&format!("{p}.fg_mask"), tag, &f(&a.fg_mask), 0.0, 0.0)?;
            self.values(
                &format!("{p}.matched_gt_inds"),
                tag,
                &f(&a.matched_gt),
                0.0,
                0.0,
            )?;
            self.values(
                &format!("{p}.gt_matched_classes"),
                tag,
                &f(&a.classes),
                0.0,
                0.0,
            )?;
            self.values(
                &format!("{p}.pred_ious"),
                tag,
                &f(&a.pred_ious),
                iou_abs,
                iou_rel,
            )?;
        }
        Ok(())
    }

    fn components(&mut self, v: &Variant, out: &LossOutput, tag: &str) -> Result<(), VerifyError> {
        let got = out.values();
        for (key, ours) in [
            ("total_loss", got.total),
            ("iou_loss", got.iou),
            ("conf_loss", got.obj),
            ("cls_loss", got.cls),
            ("l1_loss", got.l1),
            ("num_fg", got.fg_per_gt),
        ] {
            let want = v.values[key].as_f64().ok_or_else(|| {
                fixture_err(format!("manifest loss.variants.{}.{key} missing", v.name))
            })?;
            let d = (ours - want).abs();
            let rel = if want == 0.0 { d } else { d / want.abs() };
            let ok = d <= COMPONENT_REL_TOL * want.abs() + 1e-7;
            self.checks.push(Check {
                name: format!("{}.{key} {tag}", v.name),
                max_abs_err: d,
                max_rel_err: rel,
                ok,
                note: (!ok).then(|| format!("{ours} vs {want}")),
            });
        }
        Ok(())
    }
}

/// Forward the fixture's loss batch through the model in training form.
fn head_outputs(
    det: &Detector,
    input: &dyn Fn(&str) -> Result<Tensor, VerifyError>,
    train: bool,
) -> Result<HeadOutputs, VerifyError> {
    let (raw, strides) = tch::no_grad(|| -> Result<_, VerifyError> {
        Ok(match &det.model {
            Model::Yolox(m) => (
                m.forward_all(&input("loss.input")?, train).raw,
                m.head.strides,
            ),
            Model::StreamYolo(m) => (
                m.forward_offline(&input("loss.input")?, train).raw,
                m.head.strides,
            ),
            Model::LongShortNet(m) => (
                m.forward(
                    &input("loss.input.short")?,
                    &input("loss.input.long")?,
                    train,
                )
                .raw,
                m.head.strides,
            ),
            Model::DamoStreamNet(m) => (
                m.forward(
                    &input("loss.input.short")?,
                    &input("loss.input.long")?,
                    train,
                )
                .raw,
                m.head.strides,
            ),
        })
    })?;
    HeadOutputs::from_raw(&raw, &strides).map_err(|e| fixture_err(e.to_string()))
}

/// Check the loss data of the fixture in `dir` (manifest `m`) with its weights file `weights`.
pub fn verify_loss(dir: &Path, m: &Value, weights: &str) -> Result<LossCheck, VerifyError> {
    let loss = &m["loss"];
    if loss.is_null() {
        return Ok(LossCheck::Absent);
    }
    if let Some(s) = loss.as_str() {
        return Ok(LossCheck::NotCovered(s.to_string()));
    }
    let family = m["family"]
        .as_str()
        .ok_or_else(|| fixture_err("manifest has no family"))?
        .to_string();
    let nc = m["num_classes"]
        .as_i64()
        .ok_or_else(|| fixture_err("manifest has no num_classes"))?;
    let tal = match family.as_str() {
        "yolox" => None,
        "streamyolo" | "longshortnet" => {
            let t = &m["tal"];
            let f = |k: &str| {
                t[k].as_f64()
                    .ok_or_else(|| fixture_err(format!("manifest tal.{k} missing")))
            };
            Some(TalParams {
                gamma: f("gamma")?,
                ignore_thr: f("ignore_thr")?,
                ignore_value: f("ignore_value")?,
            })
        }
        other => {
            return Err(fixture_err(format!(
                "family {other:?}: its loss is not built (yolox, streamyolo, longshortnet)"
            )))
        }
    };
    let calls = loss["simota_calls"]
        .as_array()
        .ok_or_else(|| fixture_err("manifest loss has no simota_calls"))?;
    let variants = variants(loss)?;

    let tf_name = m["tensors_file"]
        .as_str()
        .ok_or_else(|| fixture_err("manifest has no tensors_file"))?;
    let tf = dyronet_ckpt::read(&dir.join(tf_name))?;
    // Everything the manifest's loss entry implies must be stored.
    let mut required: Vec<String> =
        vec!["loss.head_train_outputs".into(), "loss.origin_preds".into()];
    required.extend(
        match family.as_str() {
            "yolox" => vec!["loss.input", "loss.targets"],
            "streamyolo" => vec!["loss.input", "loss.targets.future", "loss.targets.current"],
            _ => vec![
                "loss.input.short",
                "loss.input.long",
                "loss.targets.future",
                "loss.targets.current",
            ],
        }
        .into_iter()
        .map(String::from),
    );
    for j in 0..calls.len() {
        for k in [
            "fg_mask",
            "matched_gt_inds",
            "pred_ious",
            "gt_matched_classes",
        ] {
            required.push(format!("loss.simota.call{j}.{k}"));
        }
    }
    let missing: Vec<&str> = required
        .iter()
        .map(String::as_str)
        .filter(|k| tf.get(k).is_none())
        .collect();
    if !missing.is_empty() {
        return Err(fixture_err(format!(
            "{}: the manifest lists loss data but {tf_name} lacks {}",
            dir.display(),
            missing.join(", ")
        )));
    }
    let input = |k: &str| -> Result<Tensor, VerifyError> {
        tf.get(k)
            .map(tensor)
            .ok_or_else(|| fixture_err(format!("tensors file has no {k}")))
    };
    let targets = || -> Result<Targets, VerifyError> {
        Ok(if tal.is_some() {
            Targets {
                future: input("loss.targets.future")?,
                current: Some(input("loss.targets.current")?),
            }
        } else {
            Targets {
                future: input("loss.targets")?,
                current: None,
            }
        })
    };
    let cfg = |use_l1: bool| match tal {
        Some(p) => LossConfig::tal(nc, p),
        None => LossConfig::yolox(nc, use_l1),
    };
    let run = |h: &HeadOutputs, use_l1: bool| -> Result<LossOutput, VerifyError> {
        let t = targets()?;
        tch::no_grad(|| detection_loss(h, &t, &cfg(use_l1))).map_err(|e| fixture_err(e.to_string()))
    };
    let mut ck = Checker {
        tf: &tf,
        checks: Vec::new(),
        compared: BTreeSet::new(),
    };

    // 1. The loss alone on the stored bn_eval head outputs.
    let preds = input("loss.head_train_outputs")?;
    let ps = preds.size();
    let hw = m["input_size_hw"]
        .as_array()
        .and_then(|v| Some((v.first()?.as_i64()?, v.get(1)?.as_i64()?)))
        .ok_or_else(|| fixture_err("manifest input_size_hw must be [h, w]"))?;
    let strides = [8i64, 16, 32];
    let level_hw: Vec<(i64, i64)> = strides
        .iter()
        .map(|s| ((hw.0 + s - 1) / s, (hw.1 + s - 1) / s))
        .collect();
    if level_hw.iter().map(|(h, w)| h * w).sum::<i64>() != ps[1] {
        return Err(fixture_err(format!(
            "loss.head_train_outputs has {} anchors, input {}x{} gives {level_hw:?}",
            ps[1], hw.0, hw.1
        )));
    }
    let stored = HeadOutputs::from_tensors(preds, input("loss.origin_preds")?, &level_hw, &strides)
        .map_err(|e| fixture_err(e.to_string()))?;
    let tag = "[stored head]";
    let mut first = true;
    for v in variants.iter().filter(|v| v.bn_eval) {
        let out = run(&stored, v.use_l1)?;
        ck.components(v, &out, tag)?;
        if first {
            first = false;
            ck.assignments(&out, calls, tag, STORED_IOU_TOL, 0.0)?;
            for img in &out.images {
                if let Some(t) = &img.tal_iou {
                    let vals = Vec::<f64>::try_from(&t.to_kind(Kind::Double)).unwrap_or_default();
                    ck.values(
                        &format!("loss.tal_iou_per_gt.b{}", img.image),
                        tag,
                        &vals,
                        1e-6,
                        0.0,
                    )?;
                }
            }
        }
    }

    // 2. The model, BN on running statistics, then on batch statistics.
    let ckpt = dyronet_ckpt::read(&dir.join(weights))?;
    let (det, _) = Detector::from_checkpoint(&ckpt, true, Device::Cpu).map_err(fixture_err)?;
    if det.spec.family.name() != family {
        return Err(fixture_err(format!(
            "{weights} is a {} checkpoint, the manifest says {family}",
            det.spec.family.name()
        )));
    }
    let tag = "[model]";
    let h = head_outputs(&det, &input, false)?;
    let flat = |t: &Tensor| {
        Vec::<f64>::try_from(&t.flatten(0, -1).to_kind(Kind::Double)).unwrap_or_default()
    };
    // The training outputs are decoded boxes (objectness and class logits): the tolerance of the
    // undecoded values carried through decode.
    let want = input("loss.head_train_outputs")?;
    let tol = dyronet_detectors::yolox::decoded_tolerance(&want, &level_hw, &strides, 1e-3, 1e-4);
    ck.values_within("loss.head_train_outputs", tag, &flat(&h.preds), &flat(&tol))?;
    ck.values("loss.origin_preds", tag, &flat(&h.origin_preds), 1e-3, 1e-4)?;
    let mut first = true;
    for v in variants.iter().filter(|v| v.bn_eval) {
        let out = run(&h, v.use_l1)?;
        ck.components(v, &out, tag)?;
        if first {
            first = false;
            ck.assignments(&out, calls, tag, 0.0, 1e-4)?;
        }
    }
    if variants.iter().any(|v| !v.bn_eval) {
        let tag = "[model, BN batch statistics]";
        let h = head_outputs(&det, &input, true)?;
        for v in variants.iter().filter(|v| !v.bn_eval) {
            let out = run(&h, v.use_l1)?;
            ck.components(v, &out, tag)?;
        }
    }

    let not_compared = tf
        .tensors
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| {
            k.starts_with("loss.")
                && !k.starts_with("loss.input")
                && !k.starts_with("loss.targets")
                && !ck.compared.contains(*k)
        })
        .map(str::to_string)
        .collect();
    Ok(LossCheck::Checked(Report {
        fixture: dir.display().to_string(),
        family: format!("{family} loss"),
        weights: weights.to_string(),
        checks: ck.checks,
        not_compared,
    }))
}
