//! The model zoo: what a checkpoint is (family, scale, classes, branch layout), detected from its
//! keys and shapes, and one [`Detector`] type that runs any family.

use dyronet_ckpt::Checkpoint;
use dyronet_nn::precision::{Fuse, FuseSpec, Inference};
use tch::{nn, Device, Kind, Tensor};

use crate::damo::{is_teacher_key, split_teacher, DamoConfig, DamoStreamNet, NeckConfig};
use crate::longshort::{LongShortConfig, LongShortNet, MergeForm};
use crate::streamyolo::StreamYolo;
use crate::yolox::Yolox;
use crate::{DetectorError, Scale};

/// Detector families.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    Yolox,
    StreamYolo,
    LongShortNet,
    DamoStreamNet,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Self::Yolox => "yolox",
            Self::StreamYolo => "streamyolo",
            Self::LongShortNet => "longshortnet",
            Self::DamoStreamNet => "damo_streamnet",
        }
    }

    /// Whether `s` names this family (`damo` and `damo-streamnet` are accepted for DAMO-StreamNet,
    /// as the fixtures and key lists call it `damo`).
    pub fn matches_name(self, s: &str) -> bool {
        let s = s.to_ascii_lowercase().replace('-', "_");
        s == self.name() || (self == Self::DamoStreamNet && s == "damo")
    }
}

/// Everything needed to build a model for a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub family: Family,
    pub scale: Scale,
    pub num_classes: i64,
    /// LongShortNet and DAMO-StreamNet: the branch layout.
    pub longshort: Option<LongShortConfig>,
    /// DAMO-StreamNet only: the GiraffeNeckV2 settings.
    pub neck: Option<NeckConfig>,
}

impl ModelSpec {
    /// Detect the spec from keys and shapes: the family from family-specific modules, the width
    /// from the stem (`64·w` channels), the depth from the dark2 bottleneck count (`round(3d)`),
    /// depthwise-separable convs from `dconv` keys,
    /// the classes from `cls_preds`, LongShortNet's groups from its `group_j_jian*` shapes (frames per
    /// group as released: one group takes 3 frames, two groups take 2 + 1).
    pub fn from_checkpoint(ck: &Checkpoint) -> Result<Self, DetectorError> {
        let has = |p: &str| ck.tensors.iter().any(|(k, _)| k.starts_with(p));
        let family = if has("backbone.neck.merge_3") {
            Family::DamoStreamNet
        } else if has("long_backbone.") {
            Family::LongShortNet
        } else if has("backbone.jian0.") {
            Family::StreamYolo
        } else if has("backbone.backbone.stem.") && has("head.cls_preds.") {
            Family::Yolox
        } else {
            return Err(DetectorError::NotYoloxFamily);
        };
        let stem = ck
            .get("backbone.backbone.stem.conv.conv.weight")
            .ok_or_else(|| DetectorError::MissingKey {
                key: "backbone.backbone.stem.conv.conv.weight".into(),
                what: Some("stem conv"),
            })?;
        let width = stem.shape[0] as f64 / 64.0;
        let n1 = ck
            .tensors
            .iter()
            .filter(|(k, _)| {
                k.starts_with("backbone.backbone.dark2.1.m.") && k.ends_with(".conv1.conv.weight")
            })
            .count();
        let depth = match n1 {
            1 => 0.33,
            2 => 0.67,
            3 => 1.0,
            n => return Err(DetectorError::UnknownDepth { bottlenecks: n }),
        };
        let num_classes = ck
            .get("head.cls_preds.0.weight")
            .ok_or_else(|| DetectorError::MissingKey {
                key: "head.cls_preds.0.weight".into(),
                what: None,
            })?
            .shape[0] as i64;
        let longshort = if matches!(family, Family::LongShortNet | Family::DamoStreamNet) {
            let groups = |branch: &str| -> Vec<[i64; 3]> {
                (0..)
                    .map_while(|j| {
                        let ch = |l: &str| {
                            ck.get(&format!("{branch}.group_{j}_jian{l}.conv.weight"))
                                .map(|t| t.shape[0] as i64)
                        };
                        Some([ch("2")?, ch("1")?, ch("0")?])
                    })
                    .collect()
            };
            let short = groups("short_backbone");
            let long = groups("long_backbone");
            let frames: Vec<usize> = match long.len() {
                1 => vec![3],
                2 => vec![2, 1],
                n => return Err(DetectorError::UnknownLongGroups { groups: n }),
            };
            let mut cfg = LongShortConfig {
                short: short.into_iter().map(|c| (c, 1)).collect(),
                long: long.into_iter().zip(frames).collect(),
                merge: MergeForm::PureConcat,
                // Not visible in the weights (no parameters); every released config has it.
                shortcut: true,
            };
            // The fusion form from the model-level jian and the channel counts: `concat`'s jian
            // takes the full short output, `long_fusion`'s the long one; without jian, `add` needs
            // both branches at the neck width, `pure_concat` their sum.
            let c0 = (256.0 * width) as i64;
            cfg.merge = match ck.get("jian2.conv.weight").map(|t| t.shape[1] as i64) {
                Some(c_in) if c_in == cfg.short_total(0) && c_in == c0 => MergeForm::Concat,
                Some(_) => MergeForm::LongFusion,
                None if cfg.short_total(0) == c0 && cfg.long_total(0) == c0 => MergeForm::Add,
                None => MergeForm::PureConcat,
            };
            Some(cfg)
        } else {
            None
        };
        let scale = Scale {
            depth,
            width,
            depthwise: has("backbone.backbone.dark2.0.dconv."),
        };
        let neck = if family == Family::DamoStreamNet {
            Some(damo_neck(ck, scale)?)
        } else {
            None
        };
        Ok(Self {
            family,
            scale,
            num_classes,
            longshort,
            neck,
        })
    }
}

/// GiraffeNeckV2 settings from a DAMO-StreamNet state_dict: channels from the scale, blocks per
/// stage from `merge_3.convs.*`, the hidden ratio from the RepConv shapes (`hid = int(mid·r)`, the
/// released 0.75 or 1.0, checked on every stage).
fn damo_neck(ck: &Checkpoint, s: Scale) -> Result<NeckConfig, DetectorError> {
    let blocks = (0..)
        .take_while(|i| {
            ck.get(&format!("backbone.neck.merge_3.convs.{i}.conv1.weight"))
                .is_some()
        })
        .count();
    let shapes: Vec<(i64, i64)> = ["merge_3", "merge_4", "merge_5", "merge_7", "merge_6"]
        .iter()
        .map(|m| {
            let k = format!("backbone.neck.{m}.convs.0.conv2.rbr_dense.conv.weight");
            ck.get(&k)
                .map(|t| (t.shape[0] as i64, t.shape[1] as i64))
                .ok_or(DetectorError::MissingKey { key: k, what: None })
        })
        .collect::<Result<_, _>>()?;
    let ratio = [0.75, 1.0, 0.5]
        .into_iter()
        .find(|r| {
            shapes
                .iter()
                .all(|&(hid, mid)| (mid as f64 * r) as i64 == hid)
        })
        .ok_or(DetectorError::NeckRatio { shapes })?;
    Ok(NeckConfig {
        blocks,
        ..NeckConfig::for_scale(s, ratio)
    })
}

/// A built model of any family.
#[derive(Debug)]
pub enum Model {
    Yolox(Yolox),
    StreamYolo(StreamYolo),
    LongShortNet(LongShortNet),
    /// Boxed: by far the largest variant.
    DamoStreamNet(Box<DamoStreamNet>),
}

/// A model with its weights.
#[derive(Debug)]
pub struct Detector {
    pub spec: ModelSpec,
    pub model: Model,
    pub vs: nn::VarStore,
    /// The form [`Detector::prepare_inference`] put it in (the f32 training form until then).
    pub inference: Inference,
}

impl ModelSpec {
    /// The spec of a fresh model: `family` = yolox | streamyolo | longshortnet, a scale preset (or the
    /// fixtures' plain-conv nano as `nano-fixture`). LongShortNet uses its released layout at s / m /
    /// l and the S recipe (short C/2, long 3 × ⌊C/6⌋ with `long_fusion`) at other widths, which
    /// reproduces the nano fixture's layout.
    pub fn new(family: &str, scale: &str, num_classes: i64) -> Result<Self, DetectorError> {
        let family = match family.to_ascii_lowercase().replace('-', "_").as_str() {
            "yolox" => Family::Yolox,
            "streamyolo" => Family::StreamYolo,
            "longshortnet" | "lsn" => Family::LongShortNet,
            "damo_streamnet" | "damo" => Family::DamoStreamNet,
            other => {
                return Err(DetectorError::UnknownFamily {
                    family: other.to_string(),
                })
            }
        };
        let s = if scale.eq_ignore_ascii_case("nano-fixture") {
            Scale::NANO_FIXTURE
        } else {
            Scale::preset(scale).ok_or_else(|| DetectorError::UnknownScale {
                scale: scale.to_string(),
            })?
        };
        if family == Family::DamoStreamNet {
            let (ps, cfg) = DamoConfig::preset(&scale.to_ascii_lowercase()).ok_or_else(|| {
                DetectorError::DamoScale {
                    scale: scale.to_string(),
                }
            })?;
            return Ok(Self {
                family,
                scale: ps,
                num_classes,
                longshort: Some(cfg.longshort),
                neck: Some(cfg.neck),
            });
        }
        let longshort = (family == Family::LongShortNet).then(|| {
            LongShortConfig::preset(&scale.to_ascii_lowercase()).unwrap_or_else(|| {
                let c = [s.ch(256.0), s.ch(512.0), s.ch(1024.0)];
                LongShortConfig {
                    short: vec![(c.map(|x| x / 2), 1)],
                    long: vec![(c.map(|x| x / 6), 3)],
                    merge: MergeForm::LongFusion,
                    shortcut: true,
                }
            })
        });
        Ok(Self {
            family,
            scale: s,
            num_classes,
            longshort,
            neck: None,
        })
    }
}

const NO_BRANCH_LAYOUT: DetectorError = DetectorError::MissingSpecField {
    field: "branch layout",
};

impl Model {
    /// Build the (randomly initialised) model of `spec` under `root`.
    pub fn build(root: &nn::Path, spec: &ModelSpec) -> Result<Self, DetectorError> {
        Ok(match spec.family {
            Family::Yolox => Model::Yolox(Yolox::new(root, spec.scale, spec.num_classes)),
            Family::StreamYolo => {
                Model::StreamYolo(StreamYolo::new(root, spec.scale, spec.num_classes))
            }
            Family::LongShortNet => Model::LongShortNet(LongShortNet::new(
                root,
                spec.scale,
                spec.num_classes,
                spec.longshort.clone().ok_or(NO_BRANCH_LAYOUT)?,
            )),
            Family::DamoStreamNet => Model::DamoStreamNet(Box::new(DamoStreamNet::new(
                root,
                spec.scale,
                spec.num_classes,
                DamoConfig {
                    longshort: spec.longshort.clone().ok_or(NO_BRANCH_LAYOUT)?,
                    neck: spec.neck.ok_or(DetectorError::MissingSpecField {
                        field: "neck layout",
                    })?,
                },
            ))),
        })
    }

    /// How many past frames the family needs (StreamYOLO 1, LongShortNet its long frames, YOLOX 0).
    pub fn history(&self) -> usize {
        match self {
            Model::Yolox(_) => 0,
            Model::StreamYolo(_) => 1,
            Model::LongShortNet(m) => m.config.long_frames(),
            Model::DamoStreamNet(m) => m.config.longshort.long_frames(),
        }
    }

    /// The head of the model.
    pub fn head(&self) -> &crate::yolox::Head {
        match self {
            Model::Yolox(m) => &m.head,
            Model::StreamYolo(m) => &m.head,
            Model::LongShortNet(m) => &m.head,
            Model::DamoStreamNet(m) => &m.head,
        }
    }

    /// Offline forward on frame t and its history (`past[0]` = t−1, …; shorter histories repeat
    /// the oldest available frame, as the upstream sequence-start rule does): the raw head outputs
    /// per level and the decoded `[B, A, 5 + C]`. Keeps the autograd graph (training).
    pub fn forward_frames(
        &self,
        frame: &Tensor,
        past: &[Tensor],
        train: bool,
    ) -> (Vec<crate::yolox::LevelRaw>, Tensor) {
        let get = |k: usize| {
            past.get(k)
                .or_else(|| past.last())
                .unwrap_or(frame)
                .shallow_clone()
        };
        match self {
            Model::Yolox(m) => {
                let o = m.forward_all(frame, train);
                (o.raw, o.decoded)
            }
            Model::StreamYolo(m) => {
                let o = m.forward_offline(&Tensor::cat(&[frame.shallow_clone(), get(0)], 1), train);
                (o.raw, o.decoded)
            }
            Model::LongShortNet(m) => {
                let long: Vec<Tensor> = (0..m.config.long_frames()).map(get).collect();
                let o = m.forward(frame, &Tensor::cat(&long, 1), train);
                (o.raw, o.decoded)
            }
            Model::DamoStreamNet(m) => {
                let long: Vec<Tensor> = (0..m.config.longshort.long_frames()).map(get).collect();
                let o = m.forward(frame, &Tensor::cat(&long, 1), train);
                (o.raw, o.decoded)
            }
        }
    }
}

impl Fuse for Model {
    fn fuse(&mut self, kind: FuseSpec) {
        match self {
            Model::Yolox(m) => m.fuse(kind),
            Model::StreamYolo(m) => m.fuse(kind),
            Model::LongShortNet(m) => m.fuse(kind),
            Model::DamoStreamNet(m) => m.fuse(kind),
        }
    }
}

impl Model {
    /// The dtype the model computes in (inputs are cast to it at the stem; the head's outputs
    /// come back as float32).
    pub fn kind(&self) -> Kind {
        match self {
            Model::Yolox(m) => m.darknet.kind(),
            Model::StreamYolo(m) => m.darknet.kind(),
            Model::LongShortNet(m) => m.darknet.kind(),
            Model::DamoStreamNet(m) => m.darknet.kind(),
        }
    }
}

impl Detector {
    /// Turn the loaded model into its inference form (the one entry point; see
    /// [`dyronet_nn::precision`]): with `inf.fuse`, every BatchNorm folded into its conv, every
    /// RepConv fused, LoRA merged, the fused weights cast to `inf.precision`; without, the model
    /// stays in its float32 training form. Errors when the precision is not available on the
    /// model's device (f16 on a CPU) or unfused reduced precision is asked for. Call once, after
    /// loading and before inference; training must use a model that was not prepared.
    pub fn prepare_inference(&mut self, inf: Inference) -> Result<(), DetectorError> {
        inf.check(self.vs.device())?;
        if inf.fuse {
            self.model.fuse(inf.fuse_spec());
        }
        self.inference = inf;
        Ok(())
    }

    /// Build the model the checkpoint describes and load it (strictly unless `strict = false`).
    /// A DAMO-StreamNet distillation teacher (`backbone_t.*`, `head_t.*`) is set aside and listed
    /// in the report's `ignored` (see [`crate::teacher::load_teacher`] to build it).
    pub fn from_checkpoint(
        ck: &Checkpoint,
        strict: bool,
        device: Device,
    ) -> Result<(Self, dyronet_nn::LoadReport), DetectorError> {
        let spec = ModelSpec::from_checkpoint(ck)?;
        let mut det = Self::build(&spec, device)?;
        let (student, _teacher) = split_teacher(ck);
        let mut report = dyronet_nn::load_checkpoint(&mut det.vs, &student, strict)?;
        report.ignored = ck
            .tensors
            .iter()
            .map(|(k, _)| k.clone())
            .filter(|k| is_teacher_key(k))
            .collect();
        Ok((det, report))
    }

    /// Build the model `spec` describes with freshly initialised variables (no weights loaded).
    /// Built inside [`dyronet_nn::lora::build_with_lora`], its convs come out LoRA-wrapped.
    pub fn build(spec: &ModelSpec, device: Device) -> Result<Self, DetectorError> {
        let spec = spec.clone();
        let vs = nn::VarStore::new(device);
        let model = Model::build(&vs.root(), &spec)?;
        Ok(Self {
            spec,
            model,
            vs,
            inference: Inference::UNFUSED_F32,
        })
    }

    /// How many past frames the family needs (StreamYOLO 1, LongShortNet its long frames, YOLOX 0).
    pub fn history(&self) -> usize {
        self.model.history()
    }

    /// Offline inference on frame t and its history (see [`Model::forward_frames`]).
    ///
    /// # Shapes
    /// each frame `[B, 3, H, W]` → decoded `[B, A, 5 + C]`.
    pub fn detect(&self, frame: &Tensor, past: &[Tensor]) -> Tensor {
        tch::no_grad(|| self.model.forward_frames(frame, past, false).1)
    }
}
