//! Parallel prefetching loader with a bounded queue and deterministic order.
//!
//! [`OrderedPool`] is the generic part: `workers` threads apply a function to a list of jobs and
//! the results come out **in job order** through an iterator. At most `capacity` jobs are ever
//! claimed ahead of the consumer (being processed or finished and waiting), so memory is bounded
//! by `capacity` results whatever the speed difference between workers and consumer. A worker
//! may start job `i` only when `i < next_to_yield + capacity`; the job the consumer waits for is
//! always inside that window, so the pool cannot deadlock. The output does not depend on the
//! number of workers or on scheduling.
//!
//! [`FrameLoader`] uses it for images: each [`LoadJob`] (path, target size, [`ResizeMode`]) is
//! decoded ([`crate::preprocess::decode_bytes_with`]) and turned into a CHW float32 tensor.

use crate::preprocess::{decode_bytes_with, letterbox, plain_resize_chw, JpegBackend};
use crate::DataError;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

/// How a frame is brought to the network input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResizeMode {
    /// YOLOX `preproc`: aspect-preserving resize, top-left paste on a 114 canvas
    /// ([`crate::preprocess::letterbox`]).
    Letterbox,
    /// StreamYOLO real-time script: plain resize to the size, no padding
    /// ([`crate::preprocess::plain_resize_chw`]).
    Plain,
}

/// One image to load: the file and the network input size (height, width).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadJob {
    pub path: PathBuf,
    pub height: usize,
    pub width: usize,
    pub mode: ResizeMode,
}

/// A loaded frame: `data` is CHW float32, BGR, values 0..255, `3 * height * width` values.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedFrame {
    /// Position of the job in the job list.
    pub index: usize,
    pub path: PathBuf,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
    /// Size of the decoded image before resizing (height, width).
    pub original_hw: (usize, usize),
    /// Letterbox ratio `r` (boxes map back by dividing by it); for [`ResizeMode::Plain`] the
    /// smaller of the two per-axis scales, see `scale_hw`.
    pub ratio: f64,
    /// Scale factors (output / input) per axis, (height, width).
    pub scale_hw: (f64, f64),
}

/// A job that failed: its index, its path and why.
#[derive(Debug, thiserror::Error)]
#[error("load job {index} ({}): {source}", path.display())]
pub struct LoadError {
    pub index: usize,
    pub path: PathBuf,
    #[source]
    pub source: DataError,
}

/// Loads one job on the calling thread (what a worker does), with the default JPEG decoder.
pub fn load_one(index: usize, job: &LoadJob) -> Result<LoadedFrame, LoadError> {
    load_one_with(index, job, JpegBackend::default())
}

/// [`load_one`] with an explicit JPEG decoder.
pub fn load_one_with(
    index: usize,
    job: &LoadJob,
    backend: JpegBackend,
) -> Result<LoadedFrame, LoadError> {
    let fail = |source| LoadError {
        index,
        path: job.path.clone(),
        source,
    };
    let bytes = std::fs::read(&job.path).map_err(|source| {
        fail(DataError::Io {
            path: job.path.clone(),
            source,
        })
    })?;
    let img = decode_bytes_with(&bytes, &job.path.display().to_string(), backend).map_err(fail)?;
    let (h0, w0) = (img.height, img.width);
    let (data, ratio, scale_hw) = match job.mode {
        ResizeMode::Letterbox => {
            let (d, r) = letterbox(&img, job.height, job.width);
            (d, r, (r, r))
        }
        ResizeMode::Plain => {
            let d = plain_resize_chw(&img, job.height, job.width);
            let sh = job.height as f64 / h0.max(1) as f64;
            let sw = job.width as f64 / w0.max(1) as f64;
            (d, sh.min(sw), (sh, sw))
        }
    };
    Ok(LoadedFrame {
        index,
        path: job.path.clone(),
        height: job.height,
        width: job.width,
        data,
        original_hw: (h0, w0),
        ratio,
        scale_hw,
    })
}

/// Pool settings. `workers` and `capacity` are raised to at least 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoaderConfig {
    /// Worker threads.
    pub workers: usize,
    /// Most jobs claimed ahead of the consumer (in progress + finished, not yet yielded).
    pub capacity: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            workers: 2,
            capacity: 4,
        }
    }
}

/// The result of one job, or the payload of a panic inside the job function.
type Slot<T> = std::thread::Result<T>;

#[derive(Debug)]
struct State<T> {
    /// Next job index a worker may claim.
    next_claim: usize,
    /// Next job index the consumer yields.
    next_yield: usize,
    /// Finished results not yet yielded, by index.
    done: BTreeMap<usize, Slot<T>>,
    /// Largest number of jobs claimed ahead of the consumer seen so far.
    high_water: usize,
    cancelled: bool,
}

#[derive(Debug)]
struct Shared<T> {
    state: Mutex<State<T>>,
    /// Signalled when a result is stored (consumer waits) or the window moves (workers wait).
    changed: Condvar,
    len: usize,
    capacity: usize,
}

impl<T> Shared<T> {
    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // No code panics while holding the lock (job panics are caught outside it), and every
        // update is a single assignment or insert, so a poisoned lock is still consistent.
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
    fn wait<'a>(&self, g: MutexGuard<'a, State<T>>) -> MutexGuard<'a, State<T>> {
        self.changed
            .wait(g)
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// Applies `f(index, &job)` to every job on `workers` threads and yields the results in job
/// order (see the module docs for the bound). Dropping the pool stops the workers after their
/// current job and joins them. A panic inside `f` is re-raised in the consumer when that job's
/// turn comes.
#[derive(Debug)]
pub struct OrderedPool<T: Send + 'static> {
    shared: Arc<Shared<T>>,
    handles: Vec<JoinHandle<()>>,
}

impl<T: Send + 'static> OrderedPool<T> {
    pub fn new<J, F>(jobs: Vec<J>, config: LoaderConfig, f: F) -> Self
    where
        J: Send + Sync + 'static,
        F: Fn(usize, &J) -> T + Send + Sync + 'static,
    {
        let capacity = config.capacity.max(1);
        let workers = config.workers.max(1).min(jobs.len().max(1));
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                next_claim: 0,
                next_yield: 0,
                done: BTreeMap::new(),
                high_water: 0,
                cancelled: false,
            }),
            changed: Condvar::new(),
            len: jobs.len(),
            capacity,
        });
        let jobs = Arc::new(jobs);
        let f = Arc::new(f);
        let handles = (0..workers)
            .map(|_| {
                let (shared, jobs, f) = (Arc::clone(&shared), Arc::clone(&jobs), Arc::clone(&f));
                std::thread::spawn(move || worker(&shared, &jobs, &*f))
            })
            .collect();
        Self { shared, handles }
    }

    /// Number of jobs.
    pub fn len(&self) -> usize {
        self.shared.len
    }

    pub fn is_empty(&self) -> bool {
        self.shared.len == 0
    }

    /// The configured capacity (at least 1).
    pub fn capacity(&self) -> usize {
        self.shared.capacity
    }

    /// The largest number of jobs that were claimed ahead of the consumer at any time so far
    /// (never more than [`Self::capacity`]).
    pub fn high_water(&self) -> usize {
        self.shared.lock().high_water
    }
}

fn worker<J, T, F>(shared: &Shared<T>, jobs: &[J], f: &F)
where
    F: Fn(usize, &J) -> T,
{
    loop {
        let index = {
            let mut g = shared.lock();
            loop {
                if g.cancelled || g.next_claim >= shared.len {
                    return;
                }
                if g.next_claim < g.next_yield + shared.capacity {
                    break;
                }
                g = shared.wait(g);
            }
            let i = g.next_claim;
            g.next_claim += 1;
            let ahead = g.next_claim - g.next_yield;
            g.high_water = g.high_water.max(ahead);
            i
        };
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(index, &jobs[index])));
        let mut g = shared.lock();
        g.done.insert(index, result);
        drop(g);
        shared.changed.notify_all();
    }
}

impl<T: Send + 'static> Iterator for OrderedPool<T> {
    type Item = T;

    fn next(&mut self) -> Option<T> {
        let mut g = self.shared.lock();
        if g.next_yield >= self.shared.len {
            return None;
        }
        let want = g.next_yield;
        let slot = loop {
            if let Some(s) = g.done.remove(&want) {
                break s;
            }
            g = self.shared.wait(g);
        };
        g.next_yield += 1;
        drop(g);
        self.shared.changed.notify_all();
        match slot {
            Ok(v) => Some(v),
            Err(payload) => std::panic::resume_unwind(payload),
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.shared.len - self.shared.lock().next_yield;
        (left, Some(left))
    }
}

impl<T: Send + 'static> Drop for OrderedPool<T> {
    fn drop(&mut self) {
        self.shared.lock().cancelled = true;
        self.shared.changed.notify_all();
        for h in self.handles.drain(..) {
            // A worker never panics (job panics are caught); nothing to report otherwise.
            let _ = h.join();
        }
    }
}

/// The image loader: an [`OrderedPool`] over [`load_one`]. Yields one
/// `Result<LoadedFrame, LoadError>` per job, in job order; a failed job does not stop the others.
#[derive(Debug)]
pub struct FrameLoader {
    pool: OrderedPool<Result<LoadedFrame, LoadError>>,
}

impl FrameLoader {
    /// A loader with the default JPEG decoder (the closer one to OpenCV).
    pub fn new(jobs: Vec<LoadJob>, config: LoaderConfig) -> Self {
        Self::with_backend(jobs, config, JpegBackend::default())
    }

    /// A loader with an explicit JPEG decoder ([`JpegBackend::Zune`] is about twice as fast).
    pub fn with_backend(jobs: Vec<LoadJob>, config: LoaderConfig, backend: JpegBackend) -> Self {
        Self {
            pool: OrderedPool::new(jobs, config, move |i, job: &LoadJob| {
                load_one_with(i, job, backend)
            }),
        }
    }

    /// See [`OrderedPool::high_water`].
    pub fn high_water(&self) -> usize {
        self.pool.high_water()
    }
}

impl Iterator for FrameLoader {
    type Item = Result<LoadedFrame, LoadError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.pool.next()
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.pool.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::Duration;

    /// A deterministic pseudo-random delay per index, so that jobs finish out of order.
    fn jitter(i: usize) -> Duration {
        Duration::from_micros(((i * 2_654_435_761) % 997) as u64 * 3)
    }

    #[test]
    fn order_preserved_with_many_workers() {
        for (workers, capacity) in [(1, 1), (8, 3), (16, 64), (5, 1)] {
            let jobs: Vec<usize> = (0..300).collect();
            let pool = OrderedPool::new(jobs, LoaderConfig { workers, capacity }, |i, &j| {
                std::thread::sleep(jitter(i));
                j * 10 + 1
            });
            let out: Vec<usize> = pool.collect();
            let want: Vec<usize> = (0..300).map(|j| j * 10 + 1).collect();
            assert_eq!(out, want, "workers {workers}, capacity {capacity}");
        }
    }

    #[test]
    fn queue_bound_respected_with_a_slow_consumer() {
        let produced = Arc::new(AtomicUsize::new(0));
        let prod = produced.clone();
        let capacity = 3;
        let mut pool = OrderedPool::new(
            (0..40).collect::<Vec<usize>>(),
            LoaderConfig {
                workers: 8,
                capacity,
            },
            move |_, &j| {
                prod.fetch_add(1, Ordering::SeqCst);
                j
            },
        );
        for k in 0..40 {
            std::thread::sleep(Duration::from_millis(2));
            // Before consuming job k, at most `capacity` jobs (k .. k + capacity) can have run.
            assert!(
                produced.load(Ordering::SeqCst) <= k + capacity,
                "ran ahead at {k}"
            );
            assert_eq!(pool.next(), Some(k));
        }
        assert_eq!(pool.next(), None);
        assert!(pool.high_water() <= capacity);
        // With 8 workers and a slow consumer the window fills up.
        assert_eq!(pool.high_water(), capacity);
    }

    #[test]
    fn dropping_early_stops_the_workers() {
        let ran = Arc::new(AtomicUsize::new(0));
        let r = ran.clone();
        let mut pool = OrderedPool::new(
            (0..1000).collect::<Vec<usize>>(),
            LoaderConfig {
                workers: 4,
                capacity: 2,
            },
            move |_, &j| {
                r.fetch_add(1, Ordering::SeqCst);
                j
            },
        );
        assert_eq!(pool.next(), Some(0));
        drop(pool);
        assert!(ran.load(Ordering::SeqCst) <= 3);
    }

    #[test]
    fn empty_job_list() {
        let mut pool = OrderedPool::new(Vec::<u8>::new(), LoaderConfig::default(), |_, &j| j);
        assert!(pool.is_empty());
        assert_eq!(pool.next(), None);
    }

    #[test]
    #[should_panic(expected = "job 2 exploded")]
    fn a_panic_in_a_job_reaches_the_consumer() {
        let pool = OrderedPool::new(
            (0..5).collect::<Vec<usize>>(),
            LoaderConfig::default(),
            |i, &j| {
                assert!(i != 2, "job {i} exploded");
                j
            },
        );
        for _ in pool {}
    }

    fn write_png(path: &std::path::Path, h: u32, w: u32, seed: u8) {
        let data: Vec<u8> = (0..h * w * 3)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect();
        image::RgbImage::from_raw(w, h, data)
            .expect("size")
            .save(path)
            .expect("write png");
    }

    #[test]
    fn frame_loader_orders_reports_missing_files_and_matches_serial() {
        let dir = std::env::temp_dir().join(format!("dyronet-loader-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp dir");
        let mut jobs = Vec::new();
        for i in 0..12u8 {
            let p = dir.join(format!("f{i}.png"));
            if i != 7 {
                write_png(&p, 20 + u32::from(i), 30, i);
            }
            let mode = if i % 2 == 0 {
                ResizeMode::Letterbox
            } else {
                ResizeMode::Plain
            };
            jobs.push(LoadJob {
                path: p,
                height: 16,
                width: 24,
                mode,
            });
        }
        let serial: Vec<_> = jobs
            .iter()
            .enumerate()
            .map(|(i, j)| load_one(i, j))
            .collect();
        let loader = FrameLoader::new(
            jobs.clone(),
            LoaderConfig {
                workers: 4,
                capacity: 2,
            },
        );
        let out: Vec<_> = loader.collect();
        assert_eq!(out.len(), 12);
        for (i, (a, b)) in out.iter().zip(&serial).enumerate() {
            match (a, b) {
                (Ok(a), Ok(b)) => {
                    assert_eq!(a.index, i);
                    assert_eq!(a, b);
                    assert_eq!(a.data.len(), 3 * 16 * 24);
                }
                (Err(e), Err(_)) => {
                    assert_eq!(i, 7);
                    assert_eq!(e.index, 7);
                    assert_eq!(e.path, jobs[7].path);
                    let msg = e.to_string();
                    assert!(
                        msg.contains("load job 7") && msg.contains("f7.png"),
                        "{msg}"
                    );
                }
                _ => panic!("job {i}: parallel and serial disagree"),
            }
        }
        assert!(out[7].is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
