//! The frames of an Argoverse-HD-layout split, per sequence, and a loader that decodes and
//! letterboxes them on demand for the live path (only the frames a schedule touches are read).

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::{decode_file, letterbox};
use dyronet_data::CocoGt;
use tch::Tensor;

use crate::RuntimeError;

/// The frames of a split, per sequence in annotation order: (image id, file).
#[derive(Debug, Clone)]
pub struct SplitFrames {
    pub seqs: Vec<Vec<(i64, PathBuf)>>,
    /// Category id of each class index (sorted category ids).
    pub cat_ids: Vec<i64>,
}

impl SplitFrames {
    /// The frames of `gt` (read from `ann`) under `ROOT/Argoverse-1.1/tracking`.
    pub fn of(gt: &CocoGt, ann: &Path, root: &Path) -> Result<Self, RuntimeError> {
        let layout = Layout::under_root(ann, root);
        let frames = gt
            .frames_by_sequence(&ann.display().to_string())
            .map_err(|e| RuntimeError::Frames(e.to_string()))?;
        let seqs = frames
            .iter()
            .map(|f| {
                f.iter()
                    .map(|&i| {
                        let p = layout.image_path(gt, i).ok_or_else(|| {
                            RuntimeError::Frames(format!(
                                "{}: images[{i}] names no file",
                                ann.display()
                            ))
                        })?;
                        Ok((gt.images[i].id, p))
                    })
                    .collect::<Result<Vec<_>, RuntimeError>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
        cat_ids.sort_unstable();
        Ok(Self { seqs, cat_ids })
    }

    /// The image ids of each sequence, in frame order.
    pub fn image_ids(&self) -> Vec<Vec<i64>> {
        self.seqs
            .iter()
            .map(|s| s.iter().map(|f| f.0).collect())
            .collect()
    }

    /// Frames in all sequences.
    pub fn len(&self) -> usize {
        self.seqs.iter().map(Vec::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A letterboxed frame `[1, 3, H, W]` (BGR 0..255, f32) and its resize ratio.
pub type Prepared = (Tensor, f64);

/// Decodes and letterboxes frames on demand, keeping the most recent ones.
#[derive(Debug)]
pub struct Loader {
    pub frames: SplitFrames,
    cache: HashMap<(usize, usize, usize, usize), Prepared>,
    order: VecDeque<(usize, usize, usize, usize)>,
    /// Frames decoded so far.
    pub decoded: usize,
    /// Prepared frames kept (the oldest is dropped beyond this).
    pub capacity: usize,
    /// Where prepared frames live: each decoded frame is moved there once, when it is cached,
    /// and every use (current frame, history, support, ΔI) reads it from there.
    pub device: tch::Device,
}

impl Loader {
    pub fn new(frames: SplitFrames) -> Self {
        Self {
            frames,
            cache: HashMap::new(),
            order: VecDeque::new(),
            decoded: 0,
            capacity: 24,
            device: tch::Device::Cpu,
        }
    }

    /// Prepared frames on `device` (see [`Loader::device`]).
    pub fn on(mut self, device: tch::Device) -> Self {
        self.device = device;
        self.clear();
        self
    }

    /// Drop every prepared frame.
    pub fn clear(&mut self) {
        self.cache.clear();
        self.order.clear();
    }

    /// Frame `k` of sequence `sid` letterboxed to `h`×`w`.
    pub fn get(
        &mut self,
        sid: usize,
        k: usize,
        h: usize,
        w: usize,
    ) -> Result<Prepared, RuntimeError> {
        let key = (sid, k, h, w);
        if let Some((t, r)) = self.cache.get(&key) {
            return Ok((t.shallow_clone(), *r));
        }
        let (_, path) = self
            .frames
            .seqs
            .get(sid)
            .and_then(|s| s.get(k))
            .ok_or_else(|| RuntimeError::Frames(format!("no frame {k} in sequence {sid}")))?;
        let img = decode_file(path).map_err(|e| RuntimeError::Frames(format!("{e:#}")))?;
        let (chw, r) = letterbox(&img, h, w);
        let t = Tensor::from_slice(&chw)
            .reshape([1, 3, h as i64, w as i64])
            .to_device(self.device);
        self.decoded += 1;
        self.cache.insert(key, (t.shallow_clone(), r));
        self.order.push_back(key);
        while self.order.len() > self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.cache.remove(&old);
            }
        }
        Ok((t, r))
    }

    /// Decode every frame of sequence `sid` at each of `sizes` and keep them all (the real-time
    /// loop preloads a sequence before its clock starts).
    pub fn preload(&mut self, sid: usize, sizes: &[(usize, usize)]) -> Result<(), RuntimeError> {
        let n = self.frames.seqs.get(sid).map_or(0, Vec::len);
        self.capacity = self.capacity.max(n * sizes.len() + 8);
        for k in 0..n {
            for &(h, w) in sizes {
                let _ = self.get(sid, k, h, w)?;
            }
        }
        Ok(())
    }
}
