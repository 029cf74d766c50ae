//! The frames of an Argoverse-HD-layout split, per sequence, or of a video file (one sequence),
//! and a loader that decodes and letterboxes them on demand for the live path (only the frames a
//! schedule touches are letterboxed; a video is decoded forward once, a window of recent frames
//! kept for the history a branch reads back).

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
    /// Set when the frames are those of one video file (frame k of `seqs[0]` is its k-th frame).
    pub video: Option<PathBuf>,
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
        Ok(Self {
            seqs,
            cat_ids,
            video: None,
        })
    }

    /// The frames of video `path` as one sequence: image id k = frame k, and an annotation skeleton
    /// for them ([`video_gt`]) with the Argoverse-HD categories. Returns the frames, the skeleton
    /// and the probe (size, frame rate, frame count).
    pub fn of_video(path: &Path) -> Result<(Self, CocoGt, crate::video::VideoInfo), RuntimeError> {
        let info = crate::video::probe(path)?;
        if info.frames == 0 {
            return Err(RuntimeError::Frames(format!(
                "{}: no frames",
                path.display()
            )));
        }
        let gt = video_gt(path, &info)?;
        let seqs = vec![(0..info.frames)
            .map(|k| (k as i64, path.to_path_buf()))
            .collect()];
        let cat_ids = (0..dyronet_data::argoverse::CLASSES.len() as i64).collect();
        Ok((
            Self {
                seqs,
                cat_ids,
                video: Some(path.to_path_buf()),
            },
            gt,
            info,
        ))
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

/// The annotation skeleton of a video: one sequence (named after the file), image k = frame k
/// (sid 0, fid k, the video's size), no boxes, the Argoverse-HD categories and the video's frame
/// rate as `"fps"` — what the streaming path needs to run and write results (ids, categories,
/// timing) where no annotations exist.
pub fn video_gt(path: &Path, info: &crate::video::VideoInfo) -> Result<CocoGt, RuntimeError> {
    let name = path
        .file_stem()
        .map_or_else(|| "video".to_string(), |s| s.to_string_lossy().into_owned());
    let images: Vec<serde_json::Value> = (0..info.frames)
        .map(|k| {
            serde_json::json!({"id": k, "width": info.width, "height": info.height, "sid": 0,
                "fid": k, "name": format!("{name}#{k}")})
        })
        .collect();
    let categories: Vec<serde_json::Value> = dyronet_data::argoverse::CLASSES
        .iter()
        .enumerate()
        .map(|(i, c)| serde_json::json!({"id": i, "name": c}))
        .collect();
    let v = serde_json::json!({"images": images, "annotations": [], "categories": categories,
        "sequences": [name], "seq_dirs": [""], "fps": info.fps});
    CocoGt::from_json_str(&path.display().to_string(), &v.to_string())
        .map_err(|e| RuntimeError::Frames(e.to_string()))
}

/// A video decoded forward once: the frames read so far beyond a window of recent ones are
/// dropped; asking for an earlier frame than the window holds reopens the file.
#[derive(Debug)]
struct VideoCursor {
    path: PathBuf,
    reader: crate::video::VideoReader,
    /// The index the reader returns next.
    next: usize,
    window: VecDeque<(usize, dyronet_data::preprocess::BgrImage)>,
    keep: usize,
}

impl VideoCursor {
    fn open(path: &Path) -> Result<Self, RuntimeError> {
        Ok(Self {
            path: path.to_path_buf(),
            reader: crate::video::VideoReader::open(path)?,
            next: 0,
            window: VecDeque::new(),
            keep: 16,
        })
    }

    fn frame(&mut self, k: usize) -> Result<dyronet_data::preprocess::BgrImage, RuntimeError> {
        if let Some((_, img)) = self.window.iter().find(|(i, _)| *i == k) {
            return Ok(img.clone());
        }
        if k < self.next {
            // Behind the window: start again (the live path reads forward; this stays rare).
            *self = Self::open(&self.path)?;
        }
        while self.next <= k {
            let img = self.reader.next_frame()?.ok_or_else(|| {
                RuntimeError::Frames(format!(
                    "{}: frame {k} asked for, the video ends after {}",
                    self.path.display(),
                    self.next
                ))
            })?;
            self.window.push_back((self.next, img));
            self.next += 1;
            while self.window.len() > self.keep {
                self.window.pop_front();
            }
        }
        self.window
            .back()
            .map(|(_, img)| img.clone())
            .ok_or_else(|| RuntimeError::Frames(format!("{}: no frame {k}", self.path.display())))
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
    /// The decoder of a video's frames (opened at the first frame asked for).
    video: Option<VideoCursor>,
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
            video: None,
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
        let img = match &self.frames.video {
            Some(v) => {
                if self.video.is_none() {
                    self.video = Some(VideoCursor::open(v)?);
                }
                self.video
                    .as_mut()
                    .ok_or_else(|| RuntimeError::Frames(format!("{}: not open", v.display())))?
                    .frame(k)?
            }
            None => decode_file(path).map_err(|e| RuntimeError::Frames(format!("{e:#}")))?,
        };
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
