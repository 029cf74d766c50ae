//! DAMO-StreamNet (`DAMO-StreamNet:exps/model/yolox_longshort_v3_oddil.py`,
//! `longshort_backbone_neck_v2.py`, `damo_yolo/base_models/necks/giraffe_fpn_btn.py`; SPEC §3.8):
//! LongShortNet's 1 short + N long frames through one shared backbone-neck, here CSPDarknet +
//! **GiraffeNeckV2** (RepGFPN whose CSP stages use `RepConv → DCNv1` blocks), the long-short fusion
//! with model-level `jian` convs and the shortcut, and the TAL head.
//!
//! Checkpoints use the upstream keys (`backbone.backbone.*`, `backbone.neck.*`,
//! `short_backbone.*`, `long_backbone.*`, `jian{0,1,2}.*`, `head.*`). Official training files may
//! also hold the frozen distillation teacher (`backbone_t.*`, `head_t.*`, a StreamYOLO-L "still"
//! model): [`split_teacher`] sets it aside, [`crate::teacher::load_teacher`] builds it as a
//! [`StreamYolo`](crate::streamyolo::StreamYolo).

use dyronet_ckpt::Checkpoint;
use dyronet_nn::blocks::{upsample_nearest_to, BaseConv};
use dyronet_nn::dcn::{DeformConv2d, DeformGeometry};
use dyronet_nn::precision::{Fuse, FuseSpec};
use dyronet_nn::rep::{ConvBnAct, RepConv};
use tch::{nn, Tensor};

use crate::longshort::{FrameBranch, LongShortConfig, MergeForm};
use crate::yolox::{CspDarknet, Head, LevelRaw};
use crate::Scale;

/// GiraffeNeckV2 settings (`neck_cfg` upstream). Input and output channels are equal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeckConfig {
    /// (c3, c4, c5) = the dark3/4/5 channels.
    pub channels: [i64; 3],
    /// Blocks per CSP stage, `round(3 · neck depth)`; 3 in every released config (depth 1.0).
    pub blocks: usize,
    /// `hid = int(mid · ratio)` inside each block: 0.75 (S) or 1.0 (M, L).
    pub hidden_ratio: f64,
}

impl NeckConfig {
    /// The released neck for a backbone scale: channels (int(256w), int(512w), int(1024w)), 3
    /// blocks, the given hidden ratio.
    pub fn for_scale(s: Scale, hidden_ratio: f64) -> Self {
        Self {
            channels: [s.ch(256.0), s.ch(512.0), s.ch(1024.0)],
            blocks: 3,
            hidden_ratio,
        }
    }
}

/// Everything that shapes a DAMO-StreamNet besides depth/width and classes.
#[derive(Debug, Clone, PartialEq)]
pub struct DamoConfig {
    /// Branch groups and fusion (LongShortNet's layout with `long_fusion`).
    pub longshort: LongShortConfig,
    pub neck: NeckConfig,
}

impl DamoConfig {
    /// The released `cfgs/streamnet_{s,m,l}.py` (SPEC §3.8): LongShortNet's branch splits with
    /// `long_fusion` for every size, hidden ratio 0.75 (S) / 1.0 (M, L).
    pub fn preset(scale: &str) -> Option<(Scale, Self)> {
        let (s, ratio) = match scale {
            "s" => (Scale::S, 0.75),
            "m" => (Scale::M, 1.0),
            "l" => (Scale::L, 1.0),
            _ => return None,
        };
        let mut longshort = LongShortConfig::preset(scale)?;
        longshort.merge = MergeForm::LongFusion;
        Some((
            s,
            Self {
                longshort,
                neck: NeckConfig::for_scale(s, ratio),
            },
        ))
    }
}

/// Per-DCN record of one pass: (layer key prefix, [input, offset, output]).
pub type DcnTrace = Vec<(String, [Tensor; 3])>;

/// `BasicBlock_3x3_Reverse_DCN(mid, ratio, mid)`: `x + conv1(conv2(x))` with `conv2` a RepConv
/// (mid → hid) and `conv1` a DCNv1 (hid → mid, no bias, no BN, no activation).
#[derive(Debug)]
struct DcnBlock {
    conv2: RepConv,
    conv1: DeformConv2d,
    name: String,
}

impl DcnBlock {
    fn new(p: &nn::Path, mid: i64, ratio: f64) -> Self {
        let hid = (mid as f64 * ratio) as i64;
        let q = p / "conv1";
        Self {
            conv2: RepConv::new(&(p / "conv2"), mid, hid, 1),
            name: q.components().collect::<Vec<_>>().join("."),
            conv1: DeformConv2d::new(&q, hid, mid, 3, DeformGeometry::default()),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool, trace: Option<&mut DcnTrace>) -> Tensor {
        let y = self.conv2.forward_t(x, train);
        let (off, out) = self.conv1.forward_with_offsets(&y);
        let r = x + &out;
        if let Some(t) = trace {
            t.push((self.name.clone(), [y, off, out]));
        }
        r
    }
}

impl Fuse for DcnBlock {
    fn fuse(&mut self, kind: FuseSpec) {
        Fuse::fuse(&mut self.conv2, kind);
        self.conv1.fuse(kind);
    }
}

/// `CSPStage(c_in, ratio, c_out, n)`: `conv3(cat[conv1(x), b0, b1, …])` where the blocks run in
/// sequence on `conv2(x)` and each one's output is kept.
#[derive(Debug)]
struct CspStage {
    conv1: ConvBnAct,
    conv2: ConvBnAct,
    convs: Vec<DcnBlock>,
    conv3: ConvBnAct,
}

impl CspStage {
    fn new(p: &nn::Path, c_in: i64, c_out: i64, cfg: &NeckConfig) -> Self {
        let first = c_out / 2;
        let mid = c_out - first;
        let cp = p / "convs";
        Self {
            conv1: ConvBnAct::new(&(p / "conv1"), c_in, first, 1, 1),
            conv2: ConvBnAct::new(&(p / "conv2"), c_in, mid, 1, 1),
            convs: (0..cfg.blocks)
                .map(|i| DcnBlock::new(&(&cp / i), mid, cfg.hidden_ratio))
                .collect(),
            conv3: ConvBnAct::new(&(p / "conv3"), first + mid * cfg.blocks as i64, c_out, 1, 1),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool, mut trace: Option<&mut DcnTrace>) -> Tensor {
        let mut parts = vec![self.conv1.forward_t(x, train)];
        let mut y = self.conv2.forward_t(x, train);
        for b in &self.convs {
            y = b.forward_t(&y, train, trace.as_deref_mut());
            parts.push(y.shallow_clone());
        }
        self.conv3.forward_t(&Tensor::cat(&parts, 1), train)
    }

    fn repconvs(&mut self) -> impl Iterator<Item = &mut RepConv> {
        self.convs.iter_mut().map(|b| &mut b.conv2)
    }
}

impl Fuse for CspStage {
    fn fuse(&mut self, kind: FuseSpec) {
        self.conv1.fuse(kind);
        self.conv2.fuse(kind);
        self.convs.fuse(kind);
        self.conv3.fuse(kind);
    }
}

/// GiraffeNeckV2 (SPEC §3.8 table): nodes x3, x4, x5, x7, x6; output (x5, x7, x6) at strides
/// 8, 16, 32 with the input channels.
#[derive(Debug)]
pub struct GiraffeNeckV2 {
    bu_conv13: ConvBnAct,
    merge_3: CspStage,
    bu_conv24: ConvBnAct,
    merge_4: CspStage,
    merge_5: CspStage,
    bu_conv57: ConvBnAct,
    merge_7: CspStage,
    bu_conv46: ConvBnAct,
    bu_conv76: ConvBnAct,
    merge_6: CspStage,
    pub config: NeckConfig,
}

impl GiraffeNeckV2 {
    pub fn new(p: &nn::Path, cfg: NeckConfig) -> Self {
        let [c3, c4, c5] = cfg.channels;
        let down = |name: &str, c: i64| ConvBnAct::new(&(p / name), c, c, 3, 2);
        let stage =
            |name: &str, c_in: i64, c_out: i64| CspStage::new(&(p / name), c_in, c_out, &cfg);
        Self {
            bu_conv13: down("bu_conv13", c4),
            merge_3: stage("merge_3", c4 + c5, c5),
            bu_conv24: down("bu_conv24", c3),
            merge_4: stage("merge_4", c3 + c4 + c5, c4),
            merge_5: stage("merge_5", c4 + c3, c3),
            bu_conv57: down("bu_conv57", c3),
            merge_7: stage("merge_7", c3 + c4, c4),
            bu_conv46: down("bu_conv46", c4),
            bu_conv76: down("bu_conv76", c4),
            merge_6: stage("merge_6", c4 + c4 + c5, c5),
            config: cfg,
        }
    }

    /// # Shapes
    /// (dark3, dark4, dark5) → (x5 `[B, c3, H/8, W/8]`, x7 `[B, c4, H/16, W/16]`, x6 `[B, c5, H/32, W/32]`).
    pub fn forward_t(
        &self,
        feats: &[Tensor; 3],
        train: bool,
        mut trace: Option<&mut DcnTrace>,
    ) -> [Tensor; 3] {
        let [x2, x1, x0] = feats;
        let hw = |t: &Tensor| {
            let s = t.size();
            (s[2], s[3])
        };
        let x3 = self.merge_3.forward_t(
            &Tensor::cat(
                &[x0.shallow_clone(), self.bu_conv13.forward_t(x1, train)],
                1,
            ),
            train,
            trace.as_deref_mut(),
        );
        let (h1, w1) = hw(x1);
        let x4 = self.merge_4.forward_t(
            &Tensor::cat(
                &[
                    x1.shallow_clone(),
                    self.bu_conv24.forward_t(x2, train),
                    upsample_nearest_to(&x3, h1, w1),
                ],
                1,
            ),
            train,
            trace.as_deref_mut(),
        );
        let (h2, w2) = hw(x2);
        let x5 = self.merge_5.forward_t(
            &Tensor::cat(&[x2.shallow_clone(), upsample_nearest_to(&x4, h2, w2)], 1),
            train,
            trace.as_deref_mut(),
        );
        let x7 = self.merge_7.forward_t(
            &Tensor::cat(
                &[x4.shallow_clone(), self.bu_conv57.forward_t(&x5, train)],
                1,
            ),
            train,
            trace.as_deref_mut(),
        );
        let x6 = self.merge_6.forward_t(
            &Tensor::cat(
                &[
                    x3,
                    self.bu_conv46.forward_t(&x4, train),
                    self.bu_conv76.forward_t(&x7, train),
                ],
                1,
            ),
            train,
            trace,
        );
        [x5, x7, x6]
    }

    /// Every RepConv of the neck (15 stages × blocks).
    pub fn repconvs(&mut self) -> impl Iterator<Item = &mut RepConv> {
        [
            &mut self.merge_3,
            &mut self.merge_4,
            &mut self.merge_5,
            &mut self.merge_7,
            &mut self.merge_6,
        ]
        .into_iter()
        .flat_map(CspStage::repconvs)
    }
}

impl Fuse for GiraffeNeckV2 {
    fn fuse(&mut self, kind: FuseSpec) {
        for c in [
            &mut self.bu_conv13,
            &mut self.bu_conv24,
            &mut self.bu_conv57,
            &mut self.bu_conv46,
            &mut self.bu_conv76,
        ] {
            c.fuse(kind);
        }
        for m in [
            &mut self.merge_3,
            &mut self.merge_4,
            &mut self.merge_5,
            &mut self.merge_7,
            &mut self.merge_6,
        ] {
            m.fuse(kind);
        }
    }
}

/// DAMO-StreamNet (`YOLOXLONGSHORTV3ODDIL`, student part) with the upstream key layout.
#[derive(Debug)]
pub struct DamoStreamNet {
    pub darknet: CspDarknet,
    pub neck: GiraffeNeckV2,
    short: FrameBranch,
    long: FrameBranch,
    jian: Option<[BaseConv; 3]>,
    pub head: Head,
    pub config: DamoConfig,
}

/// Everything one forward pass computes.
#[derive(Debug)]
pub struct DamoOutputs {
    /// Backbone-neck outputs of frames t, t−1, … (short first).
    pub frames: Vec<[Tensor; 3]>,
    /// Short branch (`group_0_jian*` of frame t).
    pub short: [Tensor; 3],
    /// Long branch before the model-level jian (per-frame jian outputs concatenated).
    pub long: [Tensor; 3],
    pub fused: [Tensor; 3],
    pub raw: Vec<LevelRaw>,
    pub undecoded: Tensor,
    pub decoded: Tensor,
    /// The 15 DCNs of the frame-t pass (only from [`DamoStreamNet::forward_traced`]).
    pub dcn: DcnTrace,
}

impl Fuse for DamoStreamNet {
    /// Every conv-BN folded, every RepConv fused, the DCNs' weights cast.
    fn fuse(&mut self, kind: FuseSpec) {
        self.darknet.fuse(kind);
        self.neck.fuse(kind);
        self.short.fuse(kind);
        self.long.fuse(kind);
        self.jian.fuse(kind);
        self.head.fuse(kind);
    }
}

impl DamoStreamNet {
    pub fn new(root: &nn::Path, s: Scale, num_classes: i64, config: DamoConfig) -> Self {
        let b = root / "backbone";
        let c = config.neck.channels;
        let ls = &config.longshort;
        let jian = (ls.merge == MergeForm::LongFusion).then(|| {
            let long_total: [i64; 3] =
                std::array::from_fn(|l| ls.long.iter().map(|(ch, n)| ch[l] * *n as i64).sum());
            let names = ["jian2", "jian1", "jian0"];
            std::array::from_fn(|l| {
                BaseConv::new(&(root / names[l]), long_total[l], c[l] / 2, 1, 1)
            })
        });
        Self {
            darknet: CspDarknet::new(&(&b / "backbone"), s),
            neck: GiraffeNeckV2::new(&(&b / "neck"), config.neck),
            short: FrameBranch::new(&(root / "short_backbone"), &ls.short, c),
            long: FrameBranch::new(&(root / "long_backbone"), &ls.long, c),
            jian,
            head: Head::new(&(root / "head"), s, num_classes),
            config,
        }
    }

    /// The shared backbone-neck (`BACKBONENECKV2`) on one frame.
    pub fn features(&self, x: &Tensor, train: bool) -> [Tensor; 3] {
        self.neck
            .forward_t(&self.darknet.forward_t(x, train), train, None)
    }

    /// # Shapes
    /// short `[B, 3, H, W]` (frame t), long `[B, 3·N, H, W]` (frames t−1, t−2, … in channel order).
    pub fn forward(&self, short: &Tensor, long: &Tensor, train: bool) -> DamoOutputs {
        self.run(short, long, train, false)
    }

    /// Like [`Self::forward`] (eval mode), also recording every DCN's input, offsets and output of
    /// the frame-t pass.
    pub fn forward_traced(&self, short: &Tensor, long: &Tensor) -> DamoOutputs {
        self.run(short, long, false, true)
    }

    fn run(&self, short: &Tensor, long: &Tensor, train: bool, traced: bool) -> DamoOutputs {
        let mut trace = DcnTrace::new();
        let d = self.darknet.forward_t(short, train);
        let mut frames = vec![self.neck.forward_t(&d, train, traced.then_some(&mut trace))];
        for f in 0..self.config.longshort.long_frames() as i64 {
            frames.push(self.features(&long.narrow(1, 3 * f, 3), train));
        }
        let mut o = self.fuse_and_head(frames, train);
        o.dcn = trace;
        o
    }

    /// Fusion + head on precomputed backbone-neck outputs (frame t first).
    pub fn fuse_and_head(&self, frames: Vec<[Tensor; 3]>, train: bool) -> DamoOutputs {
        let s = self.short.forward_t(&frames[..1], train);
        let l = self.long.forward_t(&frames[1..], train);
        let fused: [Tensor; 3] = std::array::from_fn(|k| {
            let mut out = match (self.config.longshort.merge, &self.jian) {
                (MergeForm::LongFusion, Some(j)) => {
                    Tensor::cat(&[s[k].shallow_clone(), j[k].forward_t(&l[k], train)], 1)
                }
                (MergeForm::Add, _) => &s[k] + &l[k],
                _ => Tensor::cat(&[s[k].shallow_clone(), l[k].shallow_clone()], 1),
            };
            if self.config.longshort.shortcut {
                out += &frames[0][k];
            }
            out
        });
        let (raw, undecoded, decoded) = self.head.forward_all(&fused, train);
        DamoOutputs {
            frames,
            short: s,
            long: l,
            fused,
            raw,
            undecoded,
            decoded,
            dcn: DcnTrace::new(),
        }
    }

    /// Re-parameterise every RepConv of the neck into one 3×3 conv (inference; see
    /// [`RepConv::fuse`]). Returns how many were fused.
    pub fn fuse_repconv(&mut self) -> usize {
        self.neck.repconvs().map(RepConv::fuse).count()
    }

    /// Back to the two-branch RepConvs.
    pub fn unfuse_repconv(&mut self) {
        self.neck.repconvs().for_each(RepConv::unfuse);
    }
}

/// True for the keys DAMO's trainer drops when saving: the distillation teacher.
pub fn is_teacher_key(k: &str) -> bool {
    k.contains("backbone_t") || k.contains("head_t")
}

/// Split a DAMO-StreamNet state_dict into the student (everything else) and, when present, the
/// teacher renamed to a plain StreamYOLO layout (`backbone_t.` → `backbone.`, `head_t.` → `head.`).
pub fn split_teacher(ck: &Checkpoint) -> (Checkpoint, Option<Checkpoint>) {
    let (t, s): (Vec<_>, Vec<_>) = ck
        .tensors
        .iter()
        .cloned()
        .partition(|(k, _)| is_teacher_key(k));
    let student = Checkpoint {
        format: ck.format.clone(),
        tensors: s,
        meta: ck.meta.clone(),
    };
    let teacher = (!t.is_empty()).then(|| Checkpoint {
        format: ck.format.clone(),
        tensors: t
            .into_iter()
            .map(|(k, v)| {
                let k = if let Some(r) = k.strip_prefix("backbone_t.") {
                    format!("backbone.{r}")
                } else if let Some(r) = k.strip_prefix("head_t.") {
                    format!("head.{r}")
                } else {
                    k
                };
                (k, v)
            })
            .collect(),
        meta: ck.meta.clone(),
    });
    (student, teacher)
}
