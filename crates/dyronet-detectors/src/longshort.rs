//! LongShortNet (`LongShortNet:exps/model/yolox_longshort_v3.py` and friends; SPEC §3.7): one
//! backbone-neck (CSPDarknet + PAFPN, no `jian`) shared by 1 short and N long frames, per-group
//! `jian` 1×1 convs in each branch, and the long-short fusion module (LSFM).

use dyronet_nn::blocks::BaseConv;
use dyronet_nn::precision::{Fuse, FuseSpec};
use tch::{nn, Tensor};

use crate::yolox::{CspDarknet, Head, LevelRaw, Pafpn};
use crate::Scale;

/// How the short and long features are fused per level (`merge_form` upstream).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MergeForm {
    /// `cat[short, long]` (M, L).
    PureConcat,
    /// `cat[short, jian(long)]` with model-level `jian{2,1,0}`: Σlong → C/2 (S).
    LongFusion,
    /// `short + long` (channel counts must agree).
    Add,
    /// `cat[jian(short), jian(long)]` with model-level `jian{2,1,0}`: C → C/2, shared by both
    /// branches (upstream `concat`, unused by the released configs).
    Concat,
}

/// Frame groups of a branch: per group its per-level output channels and its number of frames.
pub type Groups = Vec<([i64; 3], usize)>;

/// The branch layout of a LongShortNet.
#[derive(Debug, Clone, PartialEq)]
pub struct LongShortConfig {
    pub short: Groups,
    pub long: Groups,
    pub merge: MergeForm,
    /// Model-level shortcut: add the short frame's backbone-neck output (all released configs).
    pub shortcut: bool,
}

impl LongShortConfig {
    /// The released S / M / L layouts (SPEC §3.7).
    pub fn preset(scale: &str) -> Option<Self> {
        Some(match scale {
            "s" => Self {
                short: vec![([64, 128, 256], 1)],
                long: vec![([21, 42, 85], 3)],
                merge: MergeForm::LongFusion,
                shortcut: true,
            },
            "m" => Self {
                short: vec![([96, 192, 384], 1)],
                long: vec![([32, 64, 128], 3)],
                merge: MergeForm::PureConcat,
                shortcut: true,
            },
            "l" => Self {
                short: vec![([128, 256, 512], 1)],
                long: vec![([42, 85, 170], 2), ([44, 86, 172], 1)],
                merge: MergeForm::PureConcat,
                shortcut: true,
            },
            _ => return None,
        })
    }

    pub fn long_frames(&self) -> usize {
        self.long.iter().map(|g| g.1).sum()
    }

    /// Channels of the concatenated long-branch output at level `l` (0 = stride 8).
    pub fn long_total(&self, l: usize) -> i64 {
        self.long.iter().map(|(ch, n)| ch[l] * *n as i64).sum()
    }

    /// Channels of the short-branch output at level `l`.
    pub fn short_total(&self, l: usize) -> i64 {
        self.short.iter().map(|(ch, n)| ch[l] * *n as i64).sum()
    }
}

/// One branch: `group_{j}_jian{2,1,0}` per group (also DAMO-StreamNet's).
#[derive(Debug)]
pub(crate) struct FrameBranch {
    /// Per group: (jian per level in stride order, number of frames).
    groups: Vec<([BaseConv; 3], usize)>,
}

impl FrameBranch {
    pub(crate) fn new(p: &nn::Path, groups: &Groups, c_in: [i64; 3]) -> Self {
        let groups = groups
            .iter()
            .enumerate()
            .map(|(j, (ch, n))| {
                let names = ["jian2", "jian1", "jian0"];
                (
                    std::array::from_fn(|l| {
                        BaseConv::new(
                            &(p / format!("group_{j}_{}", names[l])),
                            c_in[l],
                            ch[l],
                            1,
                            1,
                        )
                    }),
                    *n,
                )
            })
            .collect();
        Self { groups }
    }

    /// `feats[f]` are the backbone-neck outputs of the branch's frames in order.
    pub(crate) fn forward_t(&self, feats: &[[Tensor; 3]], train: bool) -> [Tensor; 3] {
        std::array::from_fn(|l| {
            let mut parts = Vec::new();
            let mut f = 0;
            for (jian, n) in &self.groups {
                for _ in 0..*n {
                    parts.push(jian[l].forward_t(&feats[f][l], train));
                    f += 1;
                }
            }
            Tensor::cat(&parts, 1)
        })
    }
}

impl Fuse for FrameBranch {
    fn fuse(&mut self, kind: FuseSpec) {
        for (jian, _) in &mut self.groups {
            jian.fuse(kind);
        }
    }
}

/// LongShortNet with the upstream key layout (`backbone.*`, `short_backbone.*`, `long_backbone.*`,
/// `jian{0,1,2}` for `long_fusion`, `head.*`).
#[derive(Debug)]
pub struct LongShortNet {
    pub darknet: CspDarknet,
    pub pafpn: Pafpn,
    short: FrameBranch,
    long: FrameBranch,
    jian: Option<[BaseConv; 3]>,
    pub head: Head,
    pub config: LongShortConfig,
}

/// Everything one forward pass computes.
#[derive(Debug)]
pub struct LongShortOutputs {
    /// Backbone-neck outputs of frames t, t−1, … (short first).
    pub frames: Vec<[Tensor; 3]>,
    pub fused: [Tensor; 3],
    pub raw: Vec<LevelRaw>,
    pub undecoded: Tensor,
    pub decoded: Tensor,
}

impl Fuse for LongShortNet {
    fn fuse(&mut self, kind: FuseSpec) {
        self.darknet.fuse(kind);
        self.pafpn.fuse(kind);
        self.short.fuse(kind);
        self.long.fuse(kind);
        self.jian.fuse(kind);
        self.head.fuse(kind);
    }
}

impl LongShortNet {
    pub fn new(root: &nn::Path, s: Scale, num_classes: i64, config: LongShortConfig) -> Self {
        let b = root / "backbone";
        let c = [s.ch(256.0), s.ch(512.0), s.ch(1024.0)];
        let jian_in: Option<[i64; 3]> = match config.merge {
            MergeForm::LongFusion => Some(std::array::from_fn(|l| config.long_total(l))),
            MergeForm::Concat => Some(c),
            MergeForm::PureConcat | MergeForm::Add => None,
        };
        let jian = jian_in.map(|c_in| {
            let names = ["jian2", "jian1", "jian0"];
            std::array::from_fn(|l| BaseConv::new(&(root / names[l]), c_in[l], c[l] / 2, 1, 1))
        });
        Self {
            darknet: CspDarknet::new(&(&b / "backbone"), s),
            pafpn: Pafpn::new(&b, s),
            short: FrameBranch::new(&(root / "short_backbone"), &config.short, c),
            long: FrameBranch::new(&(root / "long_backbone"), &config.long, c),
            jian,
            head: Head::new(&(root / "head"), s, num_classes),
            config,
        }
    }

    /// The shared backbone-neck on one frame.
    pub fn features(&self, x: &Tensor, train: bool) -> [Tensor; 3] {
        self.pafpn
            .forward_t(&self.darknet.forward_t(x, train), train)
    }

    /// # Shapes
    /// short `[B, 3, H, W]` (frame t), long `[B, 3·N, H, W]` (frames t−1, t−2, … in channel order).
    pub fn forward(&self, short: &Tensor, long: &Tensor, train: bool) -> LongShortOutputs {
        let n = self.config.long_frames() as i64;
        let mut frames = vec![self.features(short, train)];
        for f in 0..n {
            frames.push(self.features(&long.narrow(1, 3 * f, 3), train));
        }
        self.fuse_and_head(frames, train)
    }

    /// Fusion + head on precomputed backbone-neck outputs (frame t first); the streaming runtime
    /// reuses past frames' features through this.
    pub fn fuse_and_head(&self, frames: Vec<[Tensor; 3]>, train: bool) -> LongShortOutputs {
        let s = self.short.forward_t(&frames[..1], train);
        let l = self.long.forward_t(&frames[1..], train);
        let fused: [Tensor; 3] = std::array::from_fn(|k| {
            let mut out = match (self.config.merge, &self.jian) {
                (MergeForm::LongFusion, Some(j)) => {
                    Tensor::cat(&[s[k].shallow_clone(), j[k].forward_t(&l[k], train)], 1)
                }
                (MergeForm::Concat, Some(j)) => Tensor::cat(
                    &[j[k].forward_t(&s[k], train), j[k].forward_t(&l[k], train)],
                    1,
                ),
                (MergeForm::Add, _) => &s[k] + &l[k],
                _ => Tensor::cat(&[s[k].shallow_clone(), l[k].shallow_clone()], 1),
            };
            if self.config.shortcut {
                out += &frames[0][k];
            }
            out
        });
        let (raw, und, decoded) = self.head.forward_all(&fused, train);
        LongShortOutputs {
            frames,
            fused,
            raw,
            undecoded: und,
            decoded,
        }
    }
}
