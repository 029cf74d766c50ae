//! Video files as a frame source and a sink, through the `ffmpeg` / `ffprobe` programs of the
//! system's packages (`apt-get install ffmpeg`, or `bash scripts/setup-libtorch.sh --ffmpeg`).
//!
//! * [`probe`]: width, height, frame rate and frame count of a video's first video stream.
//! * [`VideoReader`]: the frames of a video as BGR u8 [`BgrImage`]s, decoded by `ffmpeg` into a
//!   pipe (`-f rawvideo -pix_fmt bgr24`).
//! * [`VideoWriter`]: fixed-size RGB or BGR frames piped into `ffmpeg`, encoded with libx264
//!   (yuv420p, crf 18 by default) or, where this ffmpeg has no libx264, mpeg4.
//! * [`write_video`]: a sequence of frames into a video file.
//!
//! The programs are found on `PATH`, or at `DYRONET_FFMPEG` (the ffmpeg binary; ffprobe is then
//! looked for beside it, or at `DYRONET_FFPROBE`).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use dyronet_data::preprocess::BgrImage;

use crate::RuntimeError;

const MISSING: &str =
    "install it (apt-get install ffmpeg, or `bash scripts/setup-libtorch.sh --ffmpeg`)";

fn on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// The `ffmpeg` program: `DYRONET_FFMPEG`, else the one on `PATH`; a clear error when missing.
pub fn ffmpeg() -> Result<PathBuf, RuntimeError> {
    if let Some(p) = std::env::var_os("DYRONET_FFMPEG") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        return Err(RuntimeError::Frames(format!(
            "ffmpeg not found at DYRONET_FFMPEG={}: {MISSING}",
            p.display()
        )));
    }
    on_path("ffmpeg").ok_or_else(|| RuntimeError::Frames(format!("ffmpeg not found: {MISSING}")))
}

/// The `ffprobe` program: `DYRONET_FFPROBE`, else beside [`ffmpeg`], else on `PATH`.
pub fn ffprobe() -> Result<PathBuf, RuntimeError> {
    if let Some(p) = std::env::var_os("DYRONET_FFPROBE") {
        return Ok(PathBuf::from(p));
    }
    let ff = ffmpeg()?;
    if let Some(dir) = ff.parent() {
        let p = dir.join("ffprobe");
        if p.is_file() {
            return Ok(p);
        }
    }
    on_path("ffprobe").ok_or_else(|| RuntimeError::Frames(format!("ffprobe not found: {MISSING}")))
}

/// Whether a file name looks like a video (mp4, avi, mkv, mov, webm, m4v).
pub fn is_video_path(p: &Path) -> bool {
    p.extension().is_some_and(|x| {
        matches!(
            x.to_string_lossy().to_lowercase().as_str(),
            "mp4" | "avi" | "mkv" | "mov" | "webm" | "m4v"
        )
    })
}

/// What [`probe`] reads of a video's first video stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoInfo {
    pub width: usize,
    pub height: usize,
    /// Frames per second (`r_frame_rate`, a ratio such as 30000/1001).
    pub fps: f64,
    /// Frames counted by reading the packets (`-count_packets`).
    pub frames: usize,
}

/// Width, height, frame rate and frame count of `path`'s first video stream (`ffprobe`).
pub fn probe(path: &Path) -> Result<VideoInfo, RuntimeError> {
    if !path.is_file() {
        return Err(RuntimeError::Frames(format!(
            "{}: no such video file",
            path.display()
        )));
    }
    let out = Command::new(ffprobe()?)
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-count_packets",
            "-show_entries",
            "stream=width,height,r_frame_rate,nb_read_packets",
            "-of",
            "json",
        ])
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| {
            RuntimeError::Frames(format!("{}: cannot run ffprobe: {e}", path.display()))
        })?;
    let bad = |why: &str| {
        RuntimeError::Frames(format!(
            "{}: ffprobe: {why}{}",
            path.display(),
            stderr_suffix(&out.stderr)
        ))
    };
    if !out.status.success() {
        return Err(bad(&format!("exited with {}", out.status)));
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| bad(&format!("unreadable output: {e}")))?;
    let s = v
        .get("streams")
        .and_then(|s| s.get(0))
        .ok_or_else(|| bad("no video stream"))?;
    let int = |k: &str| -> Result<usize, RuntimeError> {
        let x = s.get(k).ok_or_else(|| bad(&format!("no {k}")))?;
        x.as_u64()
            .or_else(|| x.as_str().and_then(|t| t.parse().ok()))
            .map(|n| n as usize)
            .ok_or_else(|| bad(&format!("{k} = {x} is not a count")))
    };
    let rate = s
        .get("r_frame_rate")
        .and_then(|r| r.as_str())
        .ok_or_else(|| bad("no r_frame_rate"))?;
    let fps = parse_rate(rate).ok_or_else(|| bad(&format!("frame rate {rate:?}")))?;
    Ok(VideoInfo {
        width: int("width")?,
        height: int("height")?,
        fps,
        frames: int("nb_read_packets")?,
    })
}

/// `"30000/1001"` or `"30"` as frames per second (positive, finite).
pub fn parse_rate(s: &str) -> Option<f64> {
    let v = match s.split_once('/') {
        Some((n, d)) => n.trim().parse::<f64>().ok()? / d.trim().parse::<f64>().ok()?,
        None => s.trim().parse().ok()?,
    };
    (v.is_finite() && v > 0.0).then_some(v)
}

fn stderr_suffix(err: &[u8]) -> String {
    let t = String::from_utf8_lossy(err);
    let t = t.trim();
    if t.is_empty() {
        String::new()
    } else {
        format!(": {t}")
    }
}

/// Wait for ffmpeg to exit and take what it wrote to stderr (collected by [`drain`]).
fn reap(
    child: &mut Child,
    stderr: &mut Option<std::thread::JoinHandle<Vec<u8>>>,
    path: &Path,
) -> Result<(std::process::ExitStatus, Vec<u8>), RuntimeError> {
    let status = child.wait().map_err(|e| {
        RuntimeError::Frames(format!("{}: waiting for ffmpeg: {e}", path.display()))
    })?;
    let err = stderr
        .take()
        .and_then(|t| t.join().ok())
        .unwrap_or_default();
    Ok((status, err))
}

/// Collect a child's stderr on a thread (so a full pipe never blocks it).
fn drain(child: &mut Child) -> std::thread::JoinHandle<Vec<u8>> {
    let mut err = child.stderr.take();
    std::thread::spawn(move || {
        let mut buf = Vec::new();
        if let Some(e) = &mut err {
            let _ = e.read_to_end(&mut buf);
        }
        buf
    })
}

/// The frames of a video file, decoded by `ffmpeg` into BGR u8 (one [`BgrImage`] per frame).
pub struct VideoReader {
    path: PathBuf,
    pub info: VideoInfo,
    child: Child,
    stdout: ChildStdout,
    stderr: Option<std::thread::JoinHandle<Vec<u8>>>,
    read: usize,
    done: bool,
}

impl VideoReader {
    /// Probe `path` and start decoding it.
    pub fn open(path: &Path) -> Result<Self, RuntimeError> {
        let info = probe(path)?;
        let mut child = Command::new(ffmpeg()?)
            .args(["-nostdin", "-v", "error", "-i"])
            .arg(path)
            .args(["-map", "0:v:0", "-f", "rawvideo", "-pix_fmt", "bgr24", "-"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                RuntimeError::Frames(format!("{}: cannot run ffmpeg: {e}", path.display()))
            })?;
        let stderr = Some(drain(&mut child));
        let stdout = child.stdout.take().ok_or_else(|| {
            RuntimeError::Frames(format!("{}: ffmpeg has no stdout", path.display()))
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            info,
            child,
            stdout,
            stderr,
            read: 0,
            done: false,
        })
    }

    /// Frames read so far.
    pub fn frames_read(&self) -> usize {
        self.read
    }

    /// The next frame, `None` at the end; an error names the file, the frame and ffmpeg's stderr.
    pub fn next_frame(&mut self) -> Result<Option<BgrImage>, RuntimeError> {
        if self.done {
            return Ok(None);
        }
        let (w, h) = (self.info.width, self.info.height);
        let mut buf = vec![0u8; w * h * 3];
        let mut got = 0;
        while got < buf.len() {
            match self.stdout.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(RuntimeError::Frames(format!(
                        "{}: reading frame {}: {e}",
                        self.path.display(),
                        self.read
                    )))
                }
            }
        }
        if got == buf.len() {
            self.read += 1;
            return BgrImage::new(h, w, buf)
                .map(Some)
                .map_err(|e| RuntimeError::Frames(format!("{}: {e}", self.path.display())));
        }
        self.done = true;
        let (status, err) = reap(&mut self.child, &mut self.stderr, &self.path)?;
        if !status.success() || got != 0 {
            return Err(RuntimeError::Frames(format!(
                "{}: ffmpeg stopped after {} frames ({}{}){}",
                self.path.display(),
                self.read,
                status,
                if got != 0 {
                    format!(", a partial frame of {got} bytes")
                } else {
                    String::new()
                },
                stderr_suffix(&err)
            )));
        }
        Ok(None)
    }
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("info", &self.info)
            .field("read", &self.read)
            .finish_non_exhaustive()
    }
}

impl Iterator for VideoReader {
    type Item = Result<BgrImage, RuntimeError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_frame().transpose()
    }
}

impl Drop for VideoReader {
    fn drop(&mut self) {
        if !self.done {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Channel order of the frames given to a [`VideoWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelOrder {
    Rgb,
    Bgr,
}

/// The encoder settings of a [`VideoWriter`].
#[derive(Debug, Clone, PartialEq)]
pub struct Encoding {
    /// x264 constant rate factor (0 = lossless; 18 ≈ visually lossless). mpeg4 uses `-q:v`
    /// 2 instead.
    pub crf: u32,
    /// Output pixel format: yuv420p (plays everywhere; needs even width and height, odd sizes
    /// are padded by one pixel) or yuv444p (no chroma subsampling).
    pub pix_fmt: String,
}

impl Default for Encoding {
    fn default() -> Self {
        Self {
            crf: 18,
            pix_fmt: "yuv420p".into(),
        }
    }
}

/// Whether this ffmpeg has the libx264 encoder (`ffmpeg -encoders`).
pub fn has_libx264() -> Result<bool, RuntimeError> {
    let out = Command::new(ffmpeg()?)
        .args(["-hide_banner", "-encoders"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| RuntimeError::Frames(format!("cannot run ffmpeg -encoders: {e}")))?;
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .any(|l| l.split_whitespace().nth(1) == Some("libx264")))
}

/// Frames of one fixed size piped into `ffmpeg`, encoded into a video file.
pub struct VideoWriter {
    path: PathBuf,
    width: usize,
    height: usize,
    order: PixelOrder,
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Option<std::thread::JoinHandle<Vec<u8>>>,
    written: usize,
    scratch: Vec<u8>,
}

impl VideoWriter {
    /// Start writing `path` (overwritten) with frames of `width`×`height` at `fps`.
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        fps: f64,
        order: PixelOrder,
        enc: &Encoding,
    ) -> Result<Self, RuntimeError> {
        let fail = |why: String| RuntimeError::Frames(format!("{}: {why}", path.display()));
        if width == 0 || height == 0 {
            return Err(fail(format!("frame size {width}x{height}")));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(fail(format!("frame rate {fps}")));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| fail(format!("cannot create {}: {e}", dir.display())))?;
        }
        let mut cmd = Command::new(ffmpeg()?);
        cmd.args([
            "-nostdin", "-y", "-v", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
        ])
        .args(["-s", &format!("{width}x{height}"), "-r", &format!("{fps}")])
        .args(["-i", "-"]);
        if enc.pix_fmt == "yuv420p" && (width % 2 == 1 || height % 2 == 1) {
            // yuv420p needs even sizes: pad by one pixel (bottom/right).
            cmd.args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"]);
        }
        if has_libx264()? {
            cmd.args(["-c:v", "libx264", "-crf", &enc.crf.to_string()]);
        } else {
            cmd.args(["-c:v", "mpeg4", "-q:v", "2"]);
        }
        cmd.args(["-pix_fmt", &enc.pix_fmt]).arg(path);
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| fail(format!("cannot run ffmpeg: {e}")))?;
        let stderr = Some(drain(&mut child));
        let stdin = child.stdin.take();
        Ok(Self {
            path: path.to_path_buf(),
            width,
            height,
            order,
            child,
            stdin,
            stderr,
            written: 0,
            scratch: Vec::new(),
        })
    }

    /// Frames written so far.
    pub fn frames_written(&self) -> usize {
        self.written
    }

    /// One HWC u8 frame in the writer's [`PixelOrder`], `width * height * 3` bytes.
    pub fn write_frame(&mut self, data: &[u8]) -> Result<(), RuntimeError> {
        let want = self.width * self.height * 3;
        if data.len() != want {
            return Err(RuntimeError::Frames(format!(
                "{}: frame {} has {} bytes, {}x{}x3 = {want} expected",
                self.path.display(),
                self.written,
                data.len(),
                self.width,
                self.height
            )));
        }
        let bytes: &[u8] = match self.order {
            PixelOrder::Bgr => data,
            PixelOrder::Rgb => {
                self.scratch.clear();
                self.scratch
                    .extend(data.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]));
                &self.scratch
            }
        };
        let res = match &mut self.stdin {
            Some(s) => s.write_all(bytes),
            None => Err(std::io::Error::other("already finished")),
        };
        if let Err(e) = res {
            // ffmpeg exited: its stderr says why.
            self.stdin = None;
            let err = reap(&mut self.child, &mut self.stderr, &self.path)
                .map(|r| r.1)
                .unwrap_or_default();
            return Err(RuntimeError::Frames(format!(
                "{}: writing frame {}: {e}{}",
                self.path.display(),
                self.written,
                stderr_suffix(&err)
            )));
        }
        self.written += 1;
        Ok(())
    }

    /// A [`BgrImage`] of the writer's size (converted if the writer takes RGB).
    pub fn write_bgr(&mut self, img: &BgrImage) -> Result<(), RuntimeError> {
        if (img.width, img.height) != (self.width, self.height) {
            return Err(RuntimeError::Frames(format!(
                "{}: frame {} is {}x{}, the video is {}x{}",
                self.path.display(),
                self.written,
                img.width,
                img.height,
                self.width,
                self.height
            )));
        }
        if self.order == PixelOrder::Bgr {
            self.write_frame(&img.data)
        } else {
            let rgb: Vec<u8> = img
                .data
                .chunks_exact(3)
                .flat_map(|p| [p[2], p[1], p[0]])
                .collect();
            self.write_frame(&rgb)
        }
    }

    /// Close the pipe and wait for ffmpeg; returns the number of frames written.
    pub fn finish(mut self) -> Result<usize, RuntimeError> {
        self.stdin = None;
        let (status, err) = reap(&mut self.child, &mut self.stderr, &self.path)?;
        if !status.success() {
            return Err(RuntimeError::Frames(format!(
                "{}: ffmpeg exited with {status} after {} frames{}",
                self.path.display(),
                self.written,
                stderr_suffix(&err)
            )));
        }
        Ok(self.written)
    }
}

impl std::fmt::Debug for VideoWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoWriter")
            .field("path", &self.path)
            .field("size", &(self.width, self.height))
            .field("written", &self.written)
            .finish_non_exhaustive()
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        // Not finished (an error on the way): close the pipe and reap ffmpeg.
        if self.stdin.take().is_some() || self.stderr.is_some() {
            let _ = self.child.wait();
        }
    }
}

/// Write `frames` (all of the first frame's size) into the video `path` at `fps`; returns the
/// number of frames written. An empty sequence is an error.
pub fn write_video(
    frames: impl IntoIterator<Item = BgrImage>,
    fps: f64,
    path: &Path,
    enc: &Encoding,
) -> Result<usize, RuntimeError> {
    let mut it = frames.into_iter();
    let first = it
        .next()
        .ok_or_else(|| RuntimeError::Frames(format!("{}: no frames to write", path.display())))?;
    let mut w = VideoWriter::create(path, first.width, first.height, fps, PixelOrder::Bgr, enc)?;
    w.write_bgr(&first)?;
    for f in it {
        w.write_bgr(&f)?;
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates() {
        assert_eq!(parse_rate("30/1"), Some(30.0));
        assert!((parse_rate("30000/1001").expect("test step") - 29.97).abs() < 1e-2);
        assert_eq!(parse_rate("25"), Some(25.0));
        assert_eq!(parse_rate("0/0"), None);
        assert_eq!(parse_rate("x"), None);
    }

    #[test]
    fn video_paths() {
        assert!(is_video_path(Path::new("a/b.MP4")));
        assert!(is_video_path(Path::new("c.mkv")));
        assert!(!is_video_path(Path::new("c.jpg")));
    }

    /// Write a few frames, probe and read them back (needs ffmpeg: fails saying so if missing).
    #[test]
    fn round_trip_lossless() {
        let dir = std::env::temp_dir().join(format!("dyronet-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("test step");
        let path = dir.join("rt.mkv");
        let (w, h) = (34, 20);
        let frames: Vec<BgrImage> = (0..5u8)
            .map(|t| {
                let data = (0..w * h * 3)
                    .map(|i| ((i as u32 * 7 + t as u32 * 31) % 251) as u8)
                    .collect();
                BgrImage::new(h, w, data).expect("test step")
            })
            .collect();
        let enc = Encoding {
            crf: 0,
            pix_fmt: "yuv444p".into(),
        };
        let n = write_video(frames.clone(), 10.0, &path, &enc).expect("ffmpeg needed");
        assert_eq!(n, 5);
        let info = probe(&path).expect("test step");
        assert_eq!((info.width, info.height, info.frames), (w, h, 5));
        assert!((info.fps - 10.0).abs() < 1e-9, "{info:?}");
        let back: Vec<BgrImage> = VideoReader::open(&path)
            .expect("test step")
            .collect::<Result<_, _>>()
            .expect("test step");
        assert_eq!(back.len(), 5);
        // Lossless x264 in yuv444p still rounds through the BGR→YUV conversion.
        for (a, b) in frames.iter().zip(&back) {
            let max = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| x.abs_diff(*y))
                .max()
                .expect("test step");
            assert!(max <= 8, "max pixel difference {max}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn missing_file_is_named() {
        let e = probe(Path::new("/nonexistent/x.mp4"))
            .expect_err("no such file")
            .to_string();
        assert!(e.contains("/nonexistent/x.mp4"), "{e}");
    }
}
