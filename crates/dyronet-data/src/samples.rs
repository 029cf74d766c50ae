//! Streaming training samples exactly as the upstream datasets build them (SPEC §5.5, §5.7).
//!
//! * StreamYOLO pairs (`StreamYOLO:exps/dataset/tal_flip_one_future_argoversedataset.py`): input
//!   frames (t, support), labels (future, current).
//! * LongShortNet / DAMO-StreamNet tuples
//!   (`LongShortNet:exps/dataset/longshort/tal_flip_long_short_argoversedataset.py`): short frame t,
//!   long frames t−δ, t−2δ, … clamped to the sequence start; DAMO adds the future frame for the
//!   teacher.
//!
//! Multi-scale training sizes are [`crate::preprocess::multiscale_size`].
//!
//! Indices are positions in `images` (upstream: image id = position; [`crate::argoverse`] checks it).
//! Labels are `[x1, y1, x2, y2]` in **input pixels** (scaled by `r = min(H_in / h, W_in / w)`) with a
//! class index = position of the category id among the sorted category ids.

use serde::Serialize;

use crate::{CocoGt, DataError};

/// One label box in input pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LabelBox {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
    /// Index into the sorted category ids (Argoverse-HD: equals the id).
    pub class: usize,
}

/// Which sample layout to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleKind {
    /// StreamYOLO: frames `[t, support]`.
    StreamYolo,
    /// LongShortNet: frames `[t, long_1, …, long_n]`.
    LongShort,
    /// DAMO-StreamNet: LongShortNet frames plus the future frame for the teacher, last.
    Damo,
}

/// How the horizontal flip is applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FlipMode {
    /// Every frame and every label set of a sample flips together (the paper's intent).
    #[default]
    Consistent,
    /// Upstream YOLOX `TrainTransform`: a frame whose label set is empty, or loses all boxes to the
    /// `min(w, h) > 1` filter, is returned un-flipped with its unfiltered labels.
    Compat,
}

/// Options of the sample builder.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SampleOptions {
    pub kind: SampleKind,
    /// Number of long (past) frames for LongShortNet / DAMO (upstream: 3).
    pub past_frames: usize,
    /// Stride δt between past frames (upstream: 1).
    pub stride: usize,
    /// Network input size (H, W); labels are scaled by `min(H / h, W / w)`.
    pub input_hw: (usize, usize),
    pub flip_mode: FlipMode,
}

impl Default for SampleOptions {
    fn default() -> Self {
        Self {
            kind: SampleKind::StreamYolo,
            past_frames: 3,
            stride: 1,
            input_hw: (600, 960),
            flip_mode: FlipMode::Consistent,
        }
    }
}

/// One training sample: which frames to load and the two label sets.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sample {
    /// The image position this sample is built around (frame t).
    pub index: usize,
    /// Image positions of the input frames, in the model's channel order (t first).
    pub frames: Vec<usize>,
    /// Labels the model is trained to predict (frame t+1, or t at the sequence edges).
    pub future: Vec<LabelBox>,
    /// Labels of frame t (used for the trend-aware weights).
    pub current: Vec<LabelBox>,
    /// Per input frame: whether its pixels are mirrored (all equal in `Consistent` mode).
    pub flipped: Vec<bool>,
}

/// Builds samples for every image of a split.
#[derive(Debug)]
pub struct SampleBuilder<'a> {
    gt: &'a CocoGt,
    opts: SampleOptions,
    fid: Vec<i64>,
    /// Annotation indices per image position.
    anns: Vec<Vec<usize>>,
    class_of: std::collections::HashMap<i64, usize>,
}

impl<'a> SampleBuilder<'a> {
    /// Requires image ids equal to their list position and a `fid` on every image (the upstream
    /// datasets index images by id; [`crate::argoverse::check`] reports violations in detail).
    pub fn new(gt: &'a CocoGt, opts: SampleOptions) -> Result<Self, DataError> {
        let err = |m: String| Err(DataError::invalid("annotations", m));
        if opts.stride == 0 {
            return err("the frame stride must be at least 1".into());
        }
        let mut fid = Vec::with_capacity(gt.images.len());
        for (i, im) in gt.images.iter().enumerate() {
            if im.id != i as i64 {
                return err(format!(
                    "images[{i}] has id {}: training samples need ids equal to list positions",
                    im.id
                ));
            }
            match im.fid {
                Some(f) => fid.push(f),
                None => return err(format!("images[{i}] (id {}) has no \"fid\"", im.id)),
            }
        }
        let mut anns = vec![Vec::new(); gt.images.len()];
        for (j, a) in gt.annotations.iter().enumerate() {
            match usize::try_from(a.image_id).ok().filter(|&p| p < anns.len()) {
                Some(p) => anns[p].push(j),
                None => {
                    return err(format!(
                        "annotations[{j}] (id {}) refers to image {} which does not exist",
                        a.id, a.image_id
                    ))
                }
            }
        }
        let mut cats: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
        cats.sort_unstable();
        let class_of = cats.iter().enumerate().map(|(k, &c)| (c, k)).collect();
        Ok(Self {
            gt,
            opts,
            fid,
            anns,
            class_of,
        })
    }

    pub fn len(&self) -> usize {
        self.fid.len()
    }

    pub fn is_empty(&self) -> bool {
        self.fid.is_empty()
    }

    /// `labels(i)` of SPEC §5.5: non-crowd boxes, clipped as YOLOX clips them
    /// (`x2 = min(W - 1, x1 + max(0, w))` with the clipped `x1`), kept iff `area > 0`, `x2 >= x1`,
    /// `y2 >= y1`, then scaled by `r`.
    pub fn labels(&self, i: usize) -> Vec<LabelBox> {
        let im = &self.gt.images[i];
        let (w_img, h_img) = (im.width.unwrap_or(0.0), im.height.unwrap_or(0.0));
        let r = self.scale(i);
        let mut out = Vec::new();
        for &j in &self.anns[i] {
            let a = &self.gt.annotations[j];
            if a.iscrowd {
                continue;
            }
            let [x, y, w, h] = a.bbox;
            let x1 = x.max(0.0);
            let y1 = y.max(0.0);
            let x2 = (w_img - 1.0).min(x1 + w.max(0.0));
            let y2 = (h_img - 1.0).min(y1 + h.max(0.0));
            if a.area.unwrap_or(0.0) > 0.0 && x2 >= x1 && y2 >= y1 {
                let class = self
                    .class_of
                    .get(&a.category_id)
                    .copied()
                    .unwrap_or(usize::MAX);
                out.push(LabelBox {
                    x1: x1 * r,
                    y1: y1 * r,
                    x2: x2 * r,
                    y2: y2 * r,
                    class,
                });
            }
        }
        out
    }

    /// `r = min(H_in / h, W_in / w)` of image `i`.
    pub fn scale(&self, i: usize) -> f64 {
        let im = &self.gt.images[i];
        let (w, h) = (im.width.unwrap_or(1.0), im.height.unwrap_or(1.0));
        (self.opts.input_hw.0 as f64 / h).min(self.opts.input_hw.1 as f64 / w)
    }

    /// The width of image `i` after resizing (`int(w * r)`), the mirror axis of the flip.
    pub fn resized_width(&self, i: usize) -> f64 {
        let w = self.gt.images[i].width.unwrap_or(0.0);
        (w * self.scale(i)).trunc()
    }

    /// True at a sequence edge: `fid(i) = 0`, `i = N − 1` or `fid(i + 1) = 0`.
    fn at_edge(&self, i: usize) -> bool {
        let n = self.fid.len();
        self.fid[i] == 0 || i + 1 == n || self.fid[i + 1] == 0
    }

    /// The frame whose labels are the future labels, or `None` where upstream has none
    /// (`i ∈ {N − 1, N − 2}`: it asks for image id N, which does not exist).
    pub fn future_frame(&self, i: usize) -> Option<usize> {
        let n = self.fid.len();
        if i + 1 == n || i + 2 == n {
            None
        } else if self.fid[i] == 0 || self.fid[i + 1] == 0 {
            Some(i)
        } else {
            Some(i + 1)
        }
    }

    /// The input frames of sample `i` (without the flip).
    pub fn frames(&self, i: usize) -> Vec<usize> {
        let edge = self.at_edge(i);
        let start = i - usize::try_from(self.fid[i]).unwrap_or(0).min(i);
        match self.opts.kind {
            SampleKind::StreamYolo => vec![
                i,
                if edge {
                    i
                } else {
                    i.saturating_sub(self.opts.stride).max(start)
                },
            ],
            SampleKind::LongShort | SampleKind::Damo => {
                let mut f = vec![i];
                for k in 1..=self.opts.past_frames {
                    f.push(if edge {
                        i
                    } else {
                        i.saturating_sub(k * self.opts.stride).max(start)
                    });
                }
                if self.opts.kind == SampleKind::Damo {
                    // The teacher sees the frame whose labels are the future labels (t at the edges).
                    f.push(self.future_frame(i).unwrap_or(i));
                }
                f
            }
        }
    }

    /// Build sample `i`; `flip` is the sample's flip decision (drawn once per sample by the caller's
    /// seeded RNG, p = 0.5 upstream).
    pub fn sample(&self, i: usize, flip: bool) -> Sample {
        let frames = self.frames(i);
        let mut future = self
            .future_frame(i)
            .map(|f| self.labels(f))
            .unwrap_or_default();
        let mut current = self.labels(i);
        let width = self.resized_width(i);
        let mirror = |v: &mut Vec<LabelBox>| {
            for b in v.iter_mut() {
                let (x1, x2) = (width - b.x2, width - b.x1);
                b.x1 = x1;
                b.x2 = x2;
            }
        };
        let keep = |v: &Vec<LabelBox>| {
            v.iter()
                .filter(|b| (b.x2 - b.x1).min(b.y2 - b.y1) > 1.0)
                .copied()
                .collect::<Vec<_>>()
        };
        let mut flipped = vec![flip; frames.len()];
        match self.opts.flip_mode {
            FlipMode::Consistent => {
                if flip {
                    mirror(&mut future);
                    mirror(&mut current);
                }
                future = keep(&future);
                current = keep(&current);
            }
            FlipMode::Compat => {
                // YOLOX TrainTransform per (image, targets): frame 0 carries the future labels,
                // frame 1 the current ones. Empty or fully filtered label sets: un-flipped, unfiltered.
                let apply = |v: &mut Vec<LabelBox>, frame: usize, flipped: &mut Vec<bool>| {
                    let mut m = v.clone();
                    if flip {
                        mirror(&mut m);
                    }
                    let kept = keep(&m);
                    if kept.is_empty() {
                        if let Some(f) = flipped.get_mut(frame) {
                            *f = false;
                        }
                    } else {
                        *v = kept;
                    }
                };
                apply(&mut future, 0, &mut flipped);
                apply(&mut current, 1, &mut flipped);
            }
        }
        Sample {
            index: i,
            frames,
            future,
            current,
            flipped,
        }
    }
}

/// A small deterministic generator (splitmix64) for sample order and flip decisions: the same seed
/// gives the same epoch plan on every machine.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in 0..n (n > 0), by rejection (no modulo bias).
    pub fn below(&mut self, n: u64) -> u64 {
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let v = self.next_u64();
            if v < zone {
                return v % n;
            }
        }
    }
}

/// The order and flip decisions of one epoch: `(sample index, flip)` for every sample, shuffled
/// (Fisher–Yates) when `shuffle`, each flip drawn once per sample with probability `flip_p`.
/// Deterministic in (`seed`, `epoch`).
pub fn epoch_plan(
    n: usize,
    seed: u64,
    epoch: u64,
    shuffle: bool,
    flip_p: f64,
) -> Vec<(usize, bool)> {
    let mut rng = SplitMix64::new(seed ^ epoch.wrapping_mul(0xA24B_AED4_963E_E407));
    let mut order: Vec<usize> = (0..n).collect();
    if shuffle {
        for i in (1..n).rev() {
            let j = rng.below(i as u64 + 1) as usize;
            order.swap(i, j);
        }
    }
    order
        .into_iter()
        .map(|i| (i, rng.next_f64() < flip_p))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Annotation, Category, Image};

    /// Two sequences of 4 and 3 frames at 1200x1920; one box per frame moving right by 10 px.
    fn world() -> CocoGt {
        let mut images = Vec::new();
        let mut annotations = Vec::new();
        for (sid, n) in [(0i64, 4i64), (1, 3)] {
            for fid in 0..n {
                let id = images.len() as i64;
                images.push(Image {
                    id,
                    width: Some(1920.0),
                    height: Some(1200.0),
                    file_name: None,
                    sid: Some(sid),
                    fid: Some(fid),
                    name: Some(format!("{id}.jpg")),
                    extra: Default::default(),
                });
                annotations.push(Annotation {
                    id: id + 1,
                    image_id: id,
                    category_id: 2,
                    bbox: [100.0 + 10.0 * id as f64, 50.0, 40.0, 20.0],
                    area: Some(800.0),
                    iscrowd: false,
                    ignore: None,
                    track: Some(1),
                });
            }
        }
        let categories = (0..8)
            .map(|c| Category {
                id: c,
                name: format!("c{c}"),
            })
            .collect();
        CocoGt {
            images,
            annotations,
            categories,
            sequences: Some(vec!["a".into(), "b".into()]),
            seq_dirs: None,
        }
    }

    #[test]
    fn streamyolo_edge_rules() {
        let gt = world();
        let b = SampleBuilder::new(&gt, SampleOptions::default()).expect("builder");
        // Support: i at fid 0, at the last frame of a sequence and at N-1; else i-1.
        let support: Vec<usize> = (0..7).map(|i| b.frames(i)[1]).collect();
        assert_eq!(support, vec![0, 0, 1, 3, 4, 4, 6]);
        // Future labels: none for N-1, N-2; own labels at fid 0 and at a sequence's last frame.
        let fut: Vec<Option<usize>> = (0..7).map(|i| b.future_frame(i)).collect();
        assert_eq!(
            fut,
            vec![Some(0), Some(2), Some(3), Some(3), Some(4), None, None]
        );
        let s = b.sample(1, false);
        assert_eq!(s.future[0].x1, (100.0 + 20.0) * 0.5);
        assert_eq!(s.current[0].x1, (100.0 + 10.0) * 0.5);
    }

    #[test]
    fn longshort_frames_clamp_and_edges() {
        let gt = world();
        let opts = SampleOptions {
            kind: SampleKind::LongShort,
            ..SampleOptions::default()
        };
        let b = SampleBuilder::new(&gt, opts).expect("builder");
        assert_eq!(b.frames(0), vec![0, 0, 0, 0]);
        assert_eq!(b.frames(1), vec![1, 0, 0, 0]);
        assert_eq!(b.frames(2), vec![2, 1, 0, 0]);
        assert_eq!(b.frames(3), vec![3, 3, 3, 3]); // last frame of sequence 0: all long = t
        assert_eq!(b.frames(5), vec![5, 4, 4, 4]); // clamped to the start of sequence 1
        let opts = SampleOptions {
            kind: SampleKind::Damo,
            stride: 2,
            past_frames: 2,
            ..SampleOptions::default()
        };
        let b = SampleBuilder::new(&gt, opts).expect("builder");
        assert_eq!(b.frames(2), vec![2, 0, 0, 3]);
    }

    #[test]
    fn consistent_flip_mirrors_every_label_set() {
        let gt = world();
        let b = SampleBuilder::new(&gt, SampleOptions::default()).expect("builder");
        let s = b.sample(1, true);
        assert!(s.flipped.iter().all(|&f| f));
        assert_eq!(s.current[0].x1, 960.0 - (110.0 + 40.0) * 0.5);
        assert_eq!(s.future[0].x2, 960.0 - 120.0 * 0.5);
    }

    #[test]
    fn compat_flip_skips_frames_without_boxes() {
        let mut gt = world();
        gt.annotations.retain(|a| a.image_id != 2); // frame 2 (the future of sample 1) is empty
        let opts = SampleOptions {
            flip_mode: FlipMode::Compat,
            ..SampleOptions::default()
        };
        let b = SampleBuilder::new(&gt, opts).expect("builder");
        let s = b.sample(1, true);
        assert_eq!(s.flipped, vec![false, true]);
        assert!(s.future.is_empty());
        let b = SampleBuilder::new(&gt, SampleOptions::default()).expect("builder");
        assert_eq!(b.sample(1, true).flipped, vec![true, true]);
    }

    #[test]
    fn crowd_and_tiny_boxes_are_dropped_and_boxes_clipped() {
        let mut gt = world();
        gt.annotations[0].iscrowd = true;
        gt.annotations[1].bbox = [-10.0, 5.0, 2.0, 30.0]; // 2 px wide -> 1 px after r = 0.5 -> dropped
        gt.annotations[2].bbox = [1900.0, 5.0, 100.0, 30.0]; // clipped to x2 = 1919
        let b = SampleBuilder::new(&gt, SampleOptions::default()).expect("builder");
        assert!(b.labels(0).is_empty());
        assert_eq!(b.labels(1)[0].x1, 0.0);
        assert!(b.sample(1, false).current.is_empty());
        assert_eq!(b.labels(2)[0].x2, 1919.0 * 0.5);
    }

    #[test]
    fn epoch_plans_are_deterministic_permutations() {
        let a = epoch_plan(500, 7, 0, true, 0.5);
        assert_eq!(a, epoch_plan(500, 7, 0, true, 0.5));
        assert_ne!(a, epoch_plan(500, 7, 1, true, 0.5));
        let mut idx: Vec<usize> = a.iter().map(|p| p.0).collect();
        idx.sort_unstable();
        assert_eq!(idx, (0..500).collect::<Vec<_>>());
        let flips = a.iter().filter(|p| p.1).count();
        assert!((200..300).contains(&flips), "{flips}");
        assert!(epoch_plan(10, 1, 0, false, 0.0)
            .iter()
            .enumerate()
            .all(|(i, p)| *p == (i, false)));
    }
}
