//! `dyronet verify`: rebuild the model a fixture manifest names, load its checkpoint strictly, run
//! it on the stored inputs and compare **every** stored output tensor (features, fused neck, raw
//! head, undecoded, decoded, post-processed detections, StreamYOLO streaming steps).
//!
//! Tolerance: |a − b| ≤ 1e-3 + 1e-4·|b| per element; detections: matched sets (same classes,
//! values within the tolerance carried through decode; near-ties in order, at the score threshold
//! or at NMS explained by the sets' own evidence, [`dyronet_geom::matching`]). Stored tensors that are inputs (`input*`, `*.input`) or loss data
//! (`loss.*`, checked by the training crate) are skipped by name; any other stored tensor this code
//! does not produce is a failure.

use std::path::{Path, PathBuf};

use dyronet_ckpt::{Checkpoint, RawTensor};
use dyronet_geom::matching::{compare, DetTol, Detection, Rules};
use dyronet_nn::precision::{Fuse, Inference, Precision};
use serde::Serialize;
use serde_json::Value;
use tch::{nn, Device, Kind, Tensor};

use crate::damo::{split_teacher, DamoConfig, DamoStreamNet, NeckConfig};
use crate::longshort::{Groups, LongShortConfig, LongShortNet, MergeForm};
use crate::postprocess::{postprocess, Det};
use crate::streamyolo::StreamYolo;
use crate::yolox::{decoded_tolerance, level_hw, LevelRaw, Yolox};
use crate::{DetectorError, Scale};

/// The families this crate can verify.
pub const FAMILIES: [&str; 4] = ["yolox", "streamyolo", "longshortnet", "damo"];

/// One compared tensor or detection set.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub max_abs_err: f64,
    pub max_rel_err: f64,
    pub ok: bool,
    pub note: Option<String>,
}

/// The result of verifying one fixture with one weights file.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub fixture: String,
    pub family: String,
    pub weights: String,
    pub checks: Vec<Check>,
    /// Stored output tensors nobody compared (a failure).
    pub not_compared: Vec<String>,
    /// The inference form the model ran in and the tolerance that applied (`None`: the
    /// float32 training form at [`ATOL`] / [`RTOL`], and every loss report).
    pub inference: Option<InferenceCheck>,
}

/// How a model fixture was run by [`verify_in`].
#[derive(Debug, Clone, Serialize)]
pub struct InferenceCheck {
    pub precision: String,
    pub fused: bool,
    /// The rule every tensor was held to ([`tolerance`]).
    pub tolerance: Tolerance,
}

/// What a compared tensor must satisfy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Tolerance {
    /// Every element: `|ours − upstream| ≤ atol + rtol·|upstream|` (float32: the parity check);
    /// detections as matched sets.
    Elementwise { atol: f64, rtol: f64 },
    /// A 16-bit forward of these random-weight fixtures: the rounding of ~60 layers compounds to
    /// errors of the order of the values themselves, so no element bound holds. Each tensor must
    /// be finite with `max |ours − upstream| ≤ scale · max |upstream|` (a sanity bound: a wrong
    /// fold, cast or layout is far outside it); the relative RMS error is reported; detection
    /// sets are compared and reported, not judged.
    Scale { scale: f64 },
}

impl std::fmt::Display for Tolerance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Elementwise { atol, rtol } => write!(f, "|a-b| <= {atol:e} + {rtol:e}|b|"),
            Self::Scale { scale } => write!(
                f,
                "max|a-b| <= {scale} max|b| per tensor (reduced-precision sanity bound; detections reported only)"
            ),
        }
    }
}

impl Report {
    pub fn ok(&self) -> bool {
        self.not_compared.is_empty() && self.checks.iter().all(|c| c.ok)
    }

    pub fn failures(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .checks
            .iter()
            .filter(|c| !c.ok)
            .map(|c| {
                format!(
                    "{}: {}: max abs err {:.3e}{}",
                    self.weights,
                    c.name,
                    c.max_abs_err,
                    c.note
                        .as_deref()
                        .map(|n| format!(" ({n})"))
                        .unwrap_or_default()
                )
            })
            .collect();
        v.extend(self.not_compared.iter().map(|n| {
            format!(
                "{}: {n}: stored but not produced by the model",
                self.weights
            )
        }));
        v
    }
}

/// Verification errors (bad fixture, unreadable files, checkpoint that does not fit): the crate's
/// [`DetectorError`], under the name the verification code has always used.
pub type VerifyError = DetectorError;

/// The `*.manifest.json` of a fixture directory (exactly one).
pub fn manifest_of(dir: &Path) -> Result<(PathBuf, Value), VerifyError> {
    let rd = std::fs::read_dir(dir).map_err(|source| VerifyError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut found: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".manifest.json"))
        .collect();
    found.sort();
    let Some(p) = found.first() else {
        return Err(VerifyError::NoManifest {
            dir: dir.to_path_buf(),
        });
    };
    let text = std::fs::read_to_string(p).map_err(|source| VerifyError::Io {
        path: p.clone(),
        source,
    })?;
    let v: Value = serde_json::from_str(&text).map_err(|source| VerifyError::Json {
        path: p.clone(),
        source,
    })?;
    Ok((p.clone(), v))
}

/// Every sub-directory of `root` (sorted) that holds a readable manifest, with it.
fn manifests_under(root: &Path) -> Result<Vec<(PathBuf, Value)>, DetectorError> {
    let rd = std::fs::read_dir(root).map_err(|source| DetectorError::FixturesRoot {
        root: root.to_path_buf(),
        source,
    })?;
    let mut dirs: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    Ok(dirs
        .into_iter()
        .filter_map(|d| manifest_of(&d).ok().map(|(_, m)| (d, m)))
        .collect())
}

/// Every sub-directory of `root` (sorted) whose manifest has `"fixture": fixture`, with its
/// manifest. Errors when `root` cannot be read or none is found (tests must fail, not skip).
pub fn fixtures_of_kind(
    root: &Path,
    fixture: &str,
) -> Result<Vec<(PathBuf, Value)>, DetectorError> {
    let found: Vec<(PathBuf, Value)> = manifests_under(root)?
        .into_iter()
        .filter(|(_, m)| m["fixture"].as_str() == Some(fixture))
        .collect();
    if found.is_empty() {
        return Err(DetectorError::NoFixture {
            kind: fixture.to_string(),
            root: root.to_path_buf(),
        });
    }
    Ok(found)
}

/// Every model fixture under `root` (sorted) of a family this crate builds ([`FAMILIES`]), with
/// its manifest.
pub fn model_fixtures(root: &Path) -> Result<Vec<(PathBuf, Value)>, DetectorError> {
    Ok(manifests_under(root)?
        .into_iter()
        .filter(|(_, m)| m["family"].as_str().is_some_and(|f| FAMILIES.contains(&f)))
        .collect())
}

fn field<'a>(m: &'a Value, path: &[&str]) -> Result<&'a Value, VerifyError> {
    let mut v = m;
    for k in path {
        v = &v[*k];
    }
    if v.is_null() {
        return Err(VerifyError::ManifestMissing {
            field: path.join("."),
        });
    }
    Ok(v)
}

fn f64_of(m: &Value, path: &[&str]) -> Result<f64, VerifyError> {
    field(m, path)?
        .as_f64()
        .ok_or_else(|| VerifyError::ManifestType {
            field: path.join("."),
            expected: "a number",
        })
}

fn str_of<'a>(m: &'a Value, path: &[&str]) -> Result<&'a str, VerifyError> {
    field(m, path)?
        .as_str()
        .ok_or_else(|| VerifyError::ManifestType {
            field: path.join("."),
            expected: "a string",
        })
}

/// A stored tensor as float32.
pub fn tensor(t: &RawTensor) -> Tensor {
    dyronet_nn::load::to_tensor(t).to_kind(Kind::Float)
}

const DARK: [&str; 3] = ["dark3", "dark4", "dark5"];
const OUT: [&str; 3] = ["out0", "out1", "out2"];

struct Run<'a> {
    tf: &'a Checkpoint,
    /// Element tolerance `atol + rtol·|upstream|` (with [`Tolerance::Scale`]: the loose element
    /// bound detection sets are matched with, for the report).
    atol: f64,
    rtol: f64,
    /// `Some(scale)`: [`Tolerance::Scale`].
    scale: Option<f64>,
    nc: usize,
    conf: f32,
    nms: f64,
    checks: Vec<Check>,
    /// Appended to the check names (a second pass of the same model in another form).
    suffix: &'static str,
    /// Stored tensors consumed as inputs of a check (not outputs to compare).
    used: Vec<String>,
    /// Where the model and its inputs are; outputs are compared on the CPU.
    device: Device,
}

impl Run<'_> {
    /// Compare only the leading batch elements the file stores (DAMO stores some intermediates
    /// for batch element 0 only).
    fn compare_lead(&mut self, key: &str, ours: &Tensor) {
        let n = self.tf.get(key).and_then(|t| t.shape.first().copied());
        match n {
            Some(n) if (n as i64) < ours.size()[0] => {
                self.compare(key, &ours.narrow(0, 0, n as i64))
            }
            _ => self.compare(key, ours),
        }
    }

    fn compare(&mut self, key: &str, ours: &Tensor) {
        let Some(want) = self.tf.get(key) else { return };
        let want = tensor(want);
        let tol = want.abs() * self.rtol + self.atol;
        self.compare_within(key, ours, &want, &tol);
    }

    /// `ours` against `want` element-wise within `tol` (same shape).
    fn compare_within(&mut self, key: &str, ours: &Tensor, want: &Tensor, tol: &Tensor) {
        if ours.size() != want.size() {
            self.checks.push(Check {
                name: format!("{key}{}", self.suffix),
                max_abs_err: f64::INFINITY,
                max_rel_err: f64::INFINITY,
                ok: false,
                note: Some(format!("shape {:?} vs {:?}", ours.size(), want.size())),
            });
            return;
        }
        let d = (ours.to_device(Device::Cpu).to_kind(Kind::Float) - want).abs();
        let nan = d.isnan().any().int64_value(&[]) != 0;
        let rel = (&d / (want.abs() + 1e-6)).max().double_value(&[]);
        let max_abs_err = d.max().double_value(&[]);
        let (ok, note) = match self.scale {
            None => {
                let bad = d.gt_tensor(tol).sum(Kind::Int64).int64_value(&[]);
                (
                    bad == 0 && !nan,
                    (bad > 0).then(|| format!("{bad} of {} values outside tolerance", d.numel())),
                )
            }
            Some(scale) => {
                let peak = want.abs().max().double_value(&[]);
                let rms = |t: &Tensor| t.square().mean(Kind::Double).sqrt().double_value(&[]);
                let rel_rms = rms(&d) / rms(want).max(1e-30);
                (
                    !nan && max_abs_err <= scale * peak,
                    Some(format!("rel rms {rel_rms:.2e}, max|upstream| {peak:.3e}")),
                )
            }
        };
        self.checks.push(Check {
            name: format!("{key}{}", self.suffix),
            max_abs_err,
            max_rel_err: rel,
            ok,
            note,
        });
    }

    /// A decoded tensor, within the undecoded tolerance carried through decode
    /// ([`decoded_tolerance`]); returns that tolerance (for the detections), if the file has `key`.
    fn compare_decoded(&mut self, key: &str, ours: &Tensor, raw: &[LevelRaw]) -> Option<Tensor> {
        let want = tensor(self.tf.get(key)?);
        let hw = level_hw(raw);
        let tol = decoded_tolerance(&want, &hw, &STRIDES[..hw.len()], self.atol, self.rtol);
        self.compare_within(key, ours, &want, &tol);
        Some(tol)
    }

    fn compare3(&mut self, prefix: &str, names: [&str; 3], t: &[Tensor; 3]) {
        for (n, x) in names.iter().zip(t) {
            self.compare(&format!("{prefix}{n}"), x);
        }
    }

    fn compare_head(&mut self, raw: &[LevelRaw], und: &Tensor, dec: &Tensor) {
        for (k, l) in raw.iter().enumerate() {
            self.compare(&format!("head.raw.level{k}.reg"), &l.reg);
            self.compare(&format!("head.raw.level{k}.obj_logits"), &l.obj);
            self.compare(&format!("head.raw.level{k}.cls_logits"), &l.cls);
        }
        self.compare("head.undecoded", und);
        let tol = self.compare_decoded("decoded", dec, raw);
        for i in 0..dec.size()[0] {
            let t = tol.as_ref().map(|t| t.get(i));
            self.compare_detections(&format!("detections.b{i}"), &dec.get(i), t.as_ref());
        }
    }

    /// Post-processed detections of one image against the stored rows, as matched sets
    /// ([`dyronet_geom::matching::compare`]): same class, box and scores within tolerance; rows in
    /// another order only where near-tied, rows on one side only where the score threshold or an
    /// NMS near-tie explains them. A row's tolerance is its anchor's decoded tolerance
    /// `decoded_tol` (`[A, 5 + C]`) carried through cxcywh → xyxy; without it, `ATOL + RTOL·|value|`.
    fn compare_detections(
        &mut self,
        key: &str,
        decoded_one: &Tensor,
        decoded_tol: Option<&Tensor>,
    ) {
        let Some(want) = self.tf.get(key) else { return };
        let pred: Vec<f32> = Vec::<f32>::try_from(decoded_one.flatten(0, -1)).unwrap_or_default();
        let tol: Option<Vec<f32>> =
            decoded_tol.and_then(|t| Vec::<f32>::try_from(t.flatten(0, -1)).ok());
        let dets = postprocess(&pred, self.nc, self.conf, self.nms, false);
        let width = 5 + self.nc;
        let ours: Vec<Detection> = dets
            .iter()
            .map(|d| {
                let mut m = detection_of(d, self.atol, self.rtol);
                let anchor = tol.as_ref().and_then(|t| {
                    let a = pred.chunks_exact(width).position(|p| {
                        p[4] == d.obj
                            && p[5 + d.class] == d.class_conf
                            && (f64::from(p[0] - p[2] / 2.0) - d.bbox.x1).abs() < 1e-9
                            && (f64::from(p[1] - p[3] / 2.0) - d.bbox.y1).abs() < 1e-9
                    })?;
                    Some(&t[a * width..(a + 1) * width])
                });
                if let Some(t) = anchor {
                    let t = |c: usize| f64::from(t[c]) * 1.0001;
                    let (cx, cy) = (t(0) + t(2) / 2.0, t(1) + t(3) / 2.0);
                    for (k, v) in [cx, cy, cx, cy].into_iter().enumerate() {
                        m.tol.bbox[k] = m.tol.bbox[k].max(v);
                    }
                    let (to, tc) = (t(4), t(5 + d.class));
                    m.tol.extra[0] = m.tol.extra[0].max(to);
                    m.tol.extra[1] = m.tol.extra[1].max(tc);
                    let (o, c) = (f64::from(d.obj), f64::from(d.class_conf));
                    m.tol.score = m.tol.score.max(to * c + tc * o + to * tc);
                }
                m
            })
            .collect();
        let want = detections_of_rows(&want.to_f32(), self.atol, self.rtol);
        let r = compare(&ours, &want, &self.match_rules());
        let (ok, note) = match self.scale {
            None => (r.ok(), (!r.ok() || r.tolerated() > 0).then(|| r.summary())),
            // Reported, not judged: 16-bit rounding moves scores across the threshold and NMS.
            Some(_) => (
                true,
                Some(format!(
                    "reported only: {} of {} upstream detections matched (|a-b| <= {} + {}|b|)",
                    r.matched.len(),
                    want.len(),
                    self.atol,
                    self.rtol
                )),
            ),
        };
        self.checks.push(Check {
            name: format!("{key}{}", self.suffix),
            max_abs_err: r.max_abs_err,
            max_rel_err: r.max_rel_err,
            ok,
            note,
        });
    }

    /// What a tie may explain in this fixture's post-processing.
    fn match_rules(&self) -> Rules {
        Rules {
            score_threshold: Some(f64::from(self.conf)),
            nms_iou: Some(self.nms),
            class_agnostic: false,
            ..Rules::default()
        }
    }
}

/// A post-processed detection for [`dyronet_geom::matching::compare`]: score obj·class_conf,
/// objectness and class confidence as extra values, each within `atol + rtol·|v|`.
pub fn detection_of(d: &Det, atol: f64, rtol: f64) -> Detection {
    let b = d.bbox;
    let mut m = Detection {
        class: d.class as i64,
        bbox: [b.x1, b.y1, b.x2, b.y2],
        score: f64::from(d.obj) * f64::from(d.class_conf),
        extra: vec![f64::from(d.obj), f64::from(d.class_conf)],
        tol: DetTol::default(),
    };
    m.tol = DetTol::relative(&m, atol, rtol);
    m
}

/// YOLOX output rows `(x1, y1, x2, y2, obj, class_conf, class)` as detections (see
/// [`detection_of`]).
pub fn detections_of_rows(rows: &[f32], atol: f64, rtol: f64) -> Vec<Detection> {
    rows.chunks_exact(7)
        .map(|r| {
            let f = |c: usize| f64::from(r[c]);
            let mut m = Detection {
                class: r[6] as i64,
                bbox: [f(0), f(1), f(2), f(3)],
                score: f(4) * f(5),
                extra: vec![f(4), f(5)],
                tol: DetTol::default(),
            };
            m.tol = DetTol::relative(&m, atol, rtol);
            m
        })
        .collect()
}

/// Element tolerance of the parity checks: `|ours − upstream| ≤ ATOL + RTOL·|upstream|`.
pub const ATOL: f64 = 1e-3;
pub const RTOL: f64 = 1e-4;

/// The rule a model fixture run in `precision` is held to: float32 (fused or not) keeps the
/// parity tolerance [`ATOL`] / [`RTOL`]; a 16-bit forward gets [`Tolerance::Scale`] (float16's 11
/// significant bits: 0.25 of the tensor's peak; bfloat16's 8 bits: the peak itself — measured
/// bf16 errors on the fixtures reach 0.76 of it, see bench/results/precision.md).
pub fn tolerance(precision: Precision) -> Tolerance {
    match precision {
        Precision::F32 => Tolerance::Elementwise {
            atol: ATOL,
            rtol: RTOL,
        },
        Precision::F16 => Tolerance::Scale { scale: 0.25 },
        Precision::Bf16 => Tolerance::Scale { scale: 1.0 },
    }
}

/// The element bound detection sets are matched with (for the report) under
/// [`Tolerance::Scale`]: 1 pixel / 0.05 of the value.
const REDUCED_MATCH: (f64, f64) = (1.0, 5e-2);
/// The head's strides, level by level.
const STRIDES: [i64; 3] = [8, 16, 32];

fn groups_of(v: &Value) -> Result<Groups, VerifyError> {
    let bad = || VerifyError::ManifestLayout {
        field: "out_channels",
        expected: "[[[c0, c1, c2], n], ...]",
    };
    v.as_array()
        .ok_or_else(bad)?
        .iter()
        .map(|g| {
            let ch: Vec<i64> = g[0]
                .as_array()
                .ok_or_else(bad)?
                .iter()
                .filter_map(Value::as_i64)
                .collect();
            let n = g[1].as_u64().ok_or_else(bad)? as usize;
            if ch.len() != 3 {
                return Err(bad());
            }
            Ok(([ch[0], ch[1], ch[2]], n))
        })
        .collect()
}

/// LongShortNet's branch layout and fusion from a manifest (`short_cfg`, `long_cfg`, `yolox_cfg`).
fn longshort_of(m: &Value) -> Result<LongShortConfig, VerifyError> {
    let merge = match str_of(m, &["yolox_cfg", "merge_form"])? {
        "long_fusion" => MergeForm::LongFusion,
        "pure_concat" => MergeForm::PureConcat,
        "add" => MergeForm::Add,
        other => {
            return Err(VerifyError::Fixture(format!(
                "merge_form {other:?} is not supported"
            )))
        }
    };
    Ok(LongShortConfig {
        short: groups_of(field(m, &["short_cfg", "out_channels"])?)?,
        long: groups_of(field(m, &["long_cfg", "out_channels"])?)?,
        merge,
        shortcut: field(m, &["yolox_cfg", "with_short_cut"])?
            .as_bool()
            .unwrap_or(true),
    })
}

/// DAMO-StreamNet: the frame-t backbone-neck, both branches, the fused neck, the 15 DCNs' stored
/// input/offset/output, the head and detections; the stand-alone DCN case (`dcn_op.*`); then the
/// same model with every RepConv fused into one 3×3 conv, compared again (names end in
/// `(RepConv fused)`). A distillation teacher in the weights file is set aside.
fn verify_damo(
    run: &mut Run<'_>,
    m: &Value,
    ck: &Checkpoint,
    scale: Scale,
    nc: i64,
    inf: Inference,
) -> Result<(), VerifyError> {
    let nc_ = |k: &str| field(m, &["neck_cfg", k]);
    let ints = |v: &Value| -> Result<[i64; 3], VerifyError> {
        let x: Vec<i64> = v
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_i64).collect())
            .unwrap_or_default();
        <[i64; 3]>::try_from(x)
            .map_err(|_| VerifyError::Fixture("neck_cfg channels must be [c3, c4, c5]".into()))
    };
    let channels = ints(nc_("in_channels")?)?;
    if ints(nc_("out_channels")?)? != channels {
        return Err(VerifyError::Fixture(
            "GiraffeNeckV2 with out_channels != in_channels is not supported".into(),
        ));
    }
    let block = nc_("block_name")?.as_str().unwrap_or_default();
    if block != "BasicBlock_3x3_Reverse" || nc_("dcn")?.as_bool() != Some(true) {
        return Err(VerifyError::Fixture(format!(
            "neck blocks {block:?} with dcn = {}: only BasicBlock_3x3_Reverse with DCN is built",
            nc_("dcn")?
        )));
    }
    if nc_("spp")?.as_bool() == Some(true) {
        return Err(VerifyError::Fixture(
            "GiraffeNeckV2 with spp is not built".into(),
        ));
    }
    let depth = f64_of(m, &["neck_cfg", "depth"])?;
    let cfg = DamoConfig {
        longshort: longshort_of(m)?,
        neck: NeckConfig {
            channels,
            blocks: (3.0 * depth).round() as usize,
            hidden_ratio: f64_of(m, &["neck_cfg", "hidden_ratio"])?,
        },
    };
    let device = run.device;
    let mut vs = nn::VarStore::new(device);
    let mut model = DamoStreamNet::new(&vs.root(), scale, nc, cfg);
    let (student, _teacher) = split_teacher(ck);
    dyronet_nn::load_checkpoint(&mut vs, &student, true)?;
    if inf.fuse {
        model.fuse(inf.fuse_spec());
    }
    let tf = run.tf;
    let input = |k: &str| {
        tf.get(k)
            .map(|t| tensor(t).to_device(device))
            .ok_or_else(|| VerifyError::MissingTensor { key: k.to_string() })
    };
    let (short, long) = (input("input.short")?, input("input.long")?);
    let o = tch::no_grad(|| model.forward_traced(&short, &long));
    for (f, feats) in o.frames.iter().enumerate() {
        let tag = if f == 0 {
            "t".to_string()
        } else {
            format!("t-{f}")
        };
        for (n, x) in OUT.iter().zip(feats) {
            run.compare_lead(&format!("backbone_neck.frame[{tag}].{n}"), x);
        }
    }
    for (prefix, t) in [
        ("short_branch.", &o.short),
        ("long_branch.", &o.long),
        ("neck.", &o.fused),
    ] {
        for (n, x) in OUT.iter().zip(t) {
            run.compare_lead(&format!("{prefix}{n}"), x);
        }
    }
    for (name, [i, off, out]) in &o.dcn {
        run.compare_lead(&format!("dcn[{name}].input"), i);
        run.compare_lead(&format!("dcn[{name}].offset"), off);
        run.compare_lead(&format!("dcn[{name}].output"), out);
    }
    run.compare_head(&o.raw, &o.undecoded, &o.decoded);
    // The stand-alone DCN: offsets by its conv_offset, then the deformable convolution.
    if tf.get("dcn_op.input").is_some() {
        let keys = [
            "dcn_op.weight",
            "dcn_op.conv_offset.weight",
            "dcn_op.conv_offset.bias",
        ];
        let x = input("dcn_op.input")?;
        let [w, ow, ob] = keys.map(input);
        let (w, ow, ob) = (w?, ow?, ob?);
        let g = dyronet_nn::dcn::DeformGeometry::default();
        // In the model's precision (the op's float32 sampling of a 16-bit input included).
        let k = if inf.fuse {
            inf.precision.kind()
        } else {
            Kind::Float
        };
        let (x, w, ow, ob) = (x.to_kind(k), w.to_kind(k), ow.to_kind(k), ob.to_kind(k));
        let off = x.conv2d(&ow, Some(&ob), [g.stride], [g.padding], [g.dilation], 1);
        let y = dyronet_nn::dcn::deform_conv2d(&x, &off, &w, g);
        run.compare("dcn_op.offset", &off);
        run.compare("dcn_op.output", &y);
        run.used.extend(keys.map(String::from));
    }
    if inf.fuse {
        // Already in the inference form: RepConv fused with everything else.
        return Ok(());
    }
    // Inference-time re-parameterisation must not change anything.
    let fused = model.fuse_repconv();
    if fused == 0 {
        return Err(VerifyError::Fixture("no RepConv to fuse".into()));
    }
    run.suffix = " (RepConv fused)";
    let o = tch::no_grad(|| model.forward(&short, &long, false));
    for (n, x) in OUT.iter().zip(&o.frames[0]) {
        run.compare_lead(&format!("backbone_neck.frame[t].{n}"), x);
    }
    run.compare_head(&o.raw, &o.undecoded, &o.decoded);
    run.suffix = "";
    Ok(())
}

/// Verify the fixture in `dir` (manifest `m`) with its weights file `weights` (a file name in `dir`)
/// in the model's float32 training form (BatchNorm unfolded).
pub fn verify(dir: &Path, m: &Value, weights: &str) -> Result<Report, VerifyError> {
    verify_with(dir, m, weights, Inference::UNFUSED_F32, Device::Cpu)
}

/// [`verify`] with the model and the stored inputs on `device` (outputs are compared with the
/// stored tensors on the CPU, at the same tolerances).
pub fn verify_on(
    dir: &Path,
    m: &Value,
    weights: &str,
    device: Device,
) -> Result<Report, VerifyError> {
    verify_with(dir, m, weights, Inference::UNFUSED_F32, device)
}

/// [`verify`] with the model in the inference form `inf` on the CPU.
pub fn verify_in(
    dir: &Path,
    m: &Value,
    weights: &str,
    inf: Inference,
) -> Result<Report, VerifyError> {
    verify_with(dir, m, weights, inf, Device::Cpu)
}

/// [`verify`] with the model in the inference form `inf` on `device`: BatchNorm folded, RepConv
/// fused and weights cast when `inf.fuse`, the stored float32 inputs fed as they are (the model
/// casts them at its entry) and every output compared on the CPU at
/// [`tolerance`]`(inf.precision)`.
pub fn verify_with(
    dir: &Path,
    m: &Value,
    weights: &str,
    inf: Inference,
    device: Device,
) -> Result<Report, VerifyError> {
    inf.check(device)?;
    let tol = tolerance(inf.precision);
    let ((atol, rtol), peak_scale) = match tol {
        Tolerance::Elementwise { atol, rtol } => ((atol, rtol), None),
        Tolerance::Scale { scale } => (REDUCED_MATCH, Some(scale)),
    };
    let kind = inf.fuse.then(|| inf.fuse_spec());
    let family = str_of(m, &["family"])?.to_string();
    let scale = Scale {
        depth: f64_of(m, &["depth"])?,
        width: f64_of(m, &["width"])?,
        depthwise: m.get("depthwise").and_then(Value::as_bool).unwrap_or(false),
    };
    let nc = f64_of(m, &["num_classes"])? as i64;
    let ck = dyronet_ckpt::read(&dir.join(weights))?;
    let tf = dyronet_ckpt::read(&dir.join(str_of(m, &["tensors_file"])?))?;
    let mut run = Run {
        tf: &tf,
        atol,
        rtol,
        scale: peak_scale,
        nc: nc as usize,
        conf: f64_of(m, &["postprocess", "conf_thre"])? as f32,
        nms: f64_of(m, &["postprocess", "nms_thre"])?,
        checks: Vec::new(),
        suffix: "",
        used: Vec::new(),
        device,
    };
    let input = |k: &str| {
        tf.get(k)
            .map(|t| tensor(t).to_device(device))
            .ok_or_else(|| VerifyError::MissingTensor { key: k.to_string() })
    };
    let mut vs = nn::VarStore::new(device);
    match family.as_str() {
        "yolox" => {
            let mut model = Yolox::new(&vs.root(), scale, nc);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)?;
            if let Some(k) = kind {
                model.fuse(k);
            }
            let x = input("input")?;
            let o = tch::no_grad(|| model.forward_all(&x, false));
            run.compare3("darknet.frame[t].", DARK, &o.darknet);
            run.compare3("pan.frame[t].", OUT, &o.pan);
            run.compare3("neck.", OUT, &o.pan);
            run.compare_head(&o.raw, &o.undecoded, &o.decoded);
        }
        "streamyolo" => {
            let mut model = StreamYolo::new(&vs.root(), scale, nc);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)?;
            if let Some(k) = kind {
                model.fuse(k);
            }
            let x = input("input")?;
            let o = tch::no_grad(|| model.forward_offline(&x, false));
            run.compare3("darknet.frame[t].", DARK, &o.darknet_t);
            if let Some(d) = &o.darknet_prev {
                run.compare3("darknet.frame[t-1].", DARK, d);
            }
            run.compare3("pan.frame[t].", OUT, &o.pan_t);
            run.compare3("pan.frame[t-1].", OUT, &o.pan_prev);
            run.compare3("neck.", OUT, &o.fused);
            run.compare_head(&o.raw, &o.undecoded, &o.decoded);
            // on_pipe: the steps chained through the feature buffer, the first with none.
            let mut buffer: Option<[Tensor; 3]> = None;
            for step in 0.. {
                let Some(x) = tf.get(&format!("stream.step{step}.input")) else {
                    break;
                };
                let o = tch::no_grad(|| {
                    model.forward_streaming(&tensor(x).to_device(device), buffer.as_ref(), false)
                });
                let tol =
                    run.compare_decoded(&format!("stream.step{step}.decoded"), &o.decoded, &o.raw);
                run.compare3(&format!("stream.step{step}.buffer_"), OUT, &o.pan_t);
                let tol = tol.map(|t| t.get(0));
                run.compare_detections(
                    &format!("stream.step{step}.detections"),
                    &o.decoded.get(0),
                    tol.as_ref(),
                );
                buffer = Some(o.pan_t);
            }
        }
        "longshortnet" => {
            let mut model = LongShortNet::new(&vs.root(), scale, nc, longshort_of(m)?);
            dyronet_nn::load_checkpoint(&mut vs, &ck, true)?;
            if let Some(k) = kind {
                model.fuse(k);
            }
            let (short, long) = (input("input.short")?, input("input.long")?);
            let o = tch::no_grad(|| model.forward(&short, &long, false));
            for (f, feats) in o.frames.iter().enumerate() {
                let tag = if f == 0 {
                    "t".to_string()
                } else {
                    format!("t-{f}")
                };
                run.compare3(&format!("backbone_neck.frame[{tag}]."), OUT, feats);
            }
            run.compare3("neck.", OUT, &o.fused);
            run.compare_head(&o.raw, &o.undecoded, &o.decoded);
        }
        "damo" => verify_damo(&mut run, m, &ck, scale, nc, inf)?,
        other => {
            return Err(VerifyError::UnbuiltFamily {
                family: other.to_string(),
                known: &FAMILIES,
            })
        }
    }
    let compared: std::collections::BTreeSet<&str> =
        run.checks.iter().map(|c| c.name.as_str()).collect();
    let not_compared = tf
        .tensors
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| {
            !k.starts_with("input")
                && !k.ends_with(".input")
                && !k.starts_with("loss.")
                && !compared.contains(k)
                && !run.used.iter().any(|u| u == k)
        })
        .map(str::to_string)
        .collect();
    Ok(Report {
        fixture: dir.display().to_string(),
        family,
        weights: weights.to_string(),
        checks: run.checks,
        not_compared,
        inference: Some(InferenceCheck {
            precision: inf.precision.to_string(),
            fused: inf.fuse,
            tolerance: tol,
        }),
    })
}

/// The weights files a manifest names that exist (`checkpoint.pth`, `checkpoint.safetensors`).
pub fn weights_files(dir: &Path, m: &Value) -> Vec<String> {
    ["pth", "safetensors"]
        .iter()
        .filter_map(|k| m["checkpoint"][*k].as_str())
        .filter(|w| dir.join(w).is_file())
        .map(str::to_string)
        .collect()
}

/// Verify a post-processing fixture directory (`expected.json` with `cases`, and
/// `postprocess.safetensors` holding `prediction` and `<case>.detections.b<i>`): YOLOX
/// `postprocess` (threshold + class-aware or class-agnostic NMS) in plain Rust, rows compared
/// exactly.
pub fn verify_postprocess(dir: &Path) -> Result<Report, VerifyError> {
    let text =
        std::fs::read_to_string(dir.join("expected.json")).map_err(|source| VerifyError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    let exp: Value = serde_json::from_str(&text).map_err(|source| VerifyError::Json {
        path: dir.join("expected.json"),
        source,
    })?;
    let cases = exp["cases"]
        .as_object()
        .ok_or_else(|| VerifyError::NoCases {
            path: dir.join("expected.json"),
        })?;
    let tf = dyronet_ckpt::read(&dir.join("postprocess.safetensors"))?;
    let pred = tf
        .get("prediction")
        .ok_or_else(|| VerifyError::Fixture("postprocess.safetensors has no prediction".into()))?;
    let nc = f64_of(&exp, &["num_classes"])? as usize;
    if pred.shape.len() != 3 || pred.shape[2] != 5 + nc {
        return Err(VerifyError::PredictionShape {
            shape: pred.shape.clone(),
            num_classes: nc,
        });
    }
    let (b, a, ch) = (pred.shape[0], pred.shape[1], pred.shape[2]);
    let p = pred.to_f32();
    let mut checks = Vec::new();
    for (name, c) in cases {
        let conf = f64_of(c, &["conf_thre"])? as f32;
        let nms = f64_of(c, &["nms_thre"])?;
        let agnostic = c["class_agnostic"].as_bool().unwrap_or(false);
        for i in 0..b {
            let key = format!("{name}.detections.b{i}");
            let Some(want) = tf.get(&key) else { continue };
            let dets = postprocess(&p[i * a * ch..(i + 1) * a * ch], nc, conf, nms, agnostic);
            let w = want.to_f32();
            let mut check = Check {
                name: key,
                max_abs_err: 0.0,
                max_rel_err: 0.0,
                ok: dets.len() * 7 == w.len(),
                note: None,
            };
            if check.ok {
                for (d, r) in dets.iter().zip(w.chunks_exact(7)) {
                    let row = d.row();
                    for (x, y) in row.iter().zip(r) {
                        check.max_abs_err = check.max_abs_err.max(f64::from((x - y).abs()));
                    }
                }
                check.ok = check.max_abs_err == 0.0;
            } else {
                check.note = Some(format!("{} rows, expected {}", dets.len(), w.len() / 7));
            }
            checks.push(check);
        }
    }
    let compared: std::collections::BTreeSet<&str> =
        checks.iter().map(|c| c.name.as_str()).collect();
    let not_compared = tf
        .tensors
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| *k != "prediction" && !compared.contains(k))
        .map(str::to_string)
        .collect();
    Ok(Report {
        fixture: dir.display().to_string(),
        family: "postprocess".into(),
        weights: "-".into(),
        checks,
        not_compared,
        inference: None,
    })
}
