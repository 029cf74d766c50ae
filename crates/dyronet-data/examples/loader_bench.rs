//! Throughput of the frame loader: decode one image file N times and resize it, through
//! [`FrameLoader`] (parallel, ordered, bounded) or serially.
//!
//! ```text
//! cargo run --release -p dyronet-data --example loader_bench -- \
//!     --image IMG.jpg --repeat 200 --workers 2 [--capacity 8] [--size 600x960] \
//!     [--mode plain|letterbox|resize-only] [--backend jpeg-decoder|zune|turbojpeg]
//! ```
//!
//! `plain` / `letterbox` go through the loader and produce CHW float32 tensors. `resize-only`
//! runs serially on the calling thread and stops at the HWC uint8 resize, which is exactly what
//! `cv2.imread` + `cv2.resize` compute (and lets `--backend` pick the JPEG decoder). Prints one
//! JSON line with frames per second.

use dyronet_data::loader::{FrameLoader, LoadJob, LoaderConfig, ResizeMode};
use dyronet_data::preprocess::{decode_bytes_with, resize_linear, JpegBackend};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

struct Args {
    image: PathBuf,
    repeat: usize,
    workers: usize,
    capacity: usize,
    size: (usize, usize),
    mode: String,
    backend: JpegBackend,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        image: PathBuf::new(),
        repeat: 200,
        workers: 1,
        capacity: 8,
        size: (600, 960),
        mode: "plain".into(),
        backend: JpegBackend::JpegDecoder,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        let num = |s: String| s.parse::<usize>().map_err(|e| format!("{s}: {e}"));
        match flag.as_str() {
            "--image" => a.image = PathBuf::from(val()?),
            "--repeat" => a.repeat = num(val()?)?,
            "--workers" => a.workers = num(val()?)?,
            "--capacity" => a.capacity = num(val()?)?,
            "--size" => {
                let v = val()?;
                let (h, w) = v.split_once('x').ok_or_else(|| format!("bad size {v}"))?;
                a.size = (num(h.into())?, num(w.into())?);
            }
            "--mode" => a.mode = val()?,
            "--backend" => {
                a.backend = match val()?.as_str() {
                    "jpeg-decoder" => JpegBackend::JpegDecoder,
                    "zune" => JpegBackend::Zune,
                    // Needs `--features turbojpeg`; otherwise every decode reports that.
                    "turbojpeg" => JpegBackend::TurboJpeg,
                    b => return Err(format!("unknown backend {b}")),
                }
            }
            f => return Err(format!("unknown flag {f}")),
        }
    }
    if a.image.as_os_str().is_empty() {
        return Err("--image is required".into());
    }
    Ok(a)
}

fn main() -> ExitCode {
    let a = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("loader_bench: {e}");
            return ExitCode::from(2);
        }
    };
    let (h, w) = a.size;
    let t0 = Instant::now();
    let mut checksum = 0f64;
    let label;
    if a.mode == "breakdown" {
        // Per-stage times of the serial path: the fastest of the repeats (the least disturbed by
        // other load on the machine).
        let origin = a.image.display().to_string();
        let (mut td, mut tr, mut tc) = (f64::MAX, f64::MAX, f64::MAX);
        for _ in 0..a.repeat {
            let t = Instant::now();
            let img = match std::fs::read(&a.image)
                .map_err(|e| e.to_string())
                .and_then(|b| decode_bytes_with(&b, &origin, a.backend).map_err(|e| e.to_string()))
            {
                Ok(img) => img,
                Err(e) => {
                    eprintln!("loader_bench: {e}");
                    return ExitCode::FAILURE;
                }
            };
            td = td.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let r = resize_linear(&img, h, w);
            tr = tr.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let chw = r.to_chw_f32();
            tc = tc.min(t.elapsed().as_secs_f64());
            checksum += f64::from(chw[0]);
        }
        let n = 1e-3;
        eprintln!(
            "breakdown ({:?}), fastest of the repeats: decode {:.2} ms, resize {:.2} ms, to CHW f32 {:.2} ms",
            a.backend,
            td / n,
            tr / n,
            tc / n
        );
        label = format!("rust serial decode+resize+CHW ({:?})", a.backend);
    } else if a.mode == "resize-only" {
        label = format!("rust serial decode+resize ({:?})", a.backend);
        let origin = a.image.display().to_string();
        for _ in 0..a.repeat {
            let img = std::fs::read(&a.image)
                .map_err(|e| e.to_string())
                .and_then(|b| decode_bytes_with(&b, &origin, a.backend).map_err(|e| e.to_string()));
            match img {
                Ok(img) => checksum += f64::from(resize_linear(&img, h, w).data[0]),
                Err(e) => {
                    eprintln!("loader_bench: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
    } else {
        let mode = match a.mode.as_str() {
            "plain" => ResizeMode::Plain,
            "letterbox" => ResizeMode::Letterbox,
            m => {
                eprintln!("loader_bench: unknown mode {m}");
                return ExitCode::from(2);
            }
        };
        label = format!(
            "rust FrameLoader {} ({} workers, {:?})",
            a.mode, a.workers, a.backend
        );
        let jobs = (0..a.repeat)
            .map(|_| LoadJob {
                path: a.image.clone(),
                height: h,
                width: w,
                mode,
            })
            .collect();
        let loader = FrameLoader::with_backend(
            jobs,
            LoaderConfig {
                workers: a.workers,
                capacity: a.capacity,
            },
            a.backend,
        );
        for r in loader {
            match r {
                Ok(f) => checksum += f64::from(f.data[0]),
                Err(e) => {
                    eprintln!("loader_bench: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{{\"name\": \"{label}\", \"frames\": {}, \"seconds\": {secs:.4}, \"fps\": {:.2}, \"checksum\": {checksum}}}",
        a.repeat,
        a.repeat as f64 / secs
    );
    ExitCode::SUCCESS
}
