//! JPEG decode parity and speed of every [`JpegBackend`] on a set of files, for
//! `bench/jpeg_decode.sh` (which compares against `cv2.imread`).
//!
//! ```text
//! cargo run --release -p dyronet-data --features turbojpeg --example jpeg_bench -- \
//!     --out DIR [--repeat N] [--synth WORLD_DIR] FILE_OR_DIR ...
//! ```
//!
//! `--synth DIR` first writes a small synthetic world (`dyronet data synth`'s generator: 2
//! sequences x 6 frames, 960x600, quality 88) into DIR and adds its JPEGs. For every JPEG and
//! backend: the decoded BGR bytes go to `DIR/<index>.<backend>.bgr` (raw HWC), and one JSON line
//! gives the file, the size and median / minimum decode ms over N runs (single thread).

use dyronet_data::preprocess::{decode_bytes_with, JpegBackend};
use dyronet_data::synth::{generate, ScheduleMode, SynthConfig};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

fn jpegs(p: &Path, out: &mut Vec<PathBuf>) {
    if p.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        entries.sort();
        for e in entries {
            jpegs(&e, out);
        }
    } else if p
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"))
    {
        out.push(p.to_path_buf());
    }
}

fn run() -> Result<(), String> {
    let mut out_dir = PathBuf::from("bench/out/jpeg_decode");
    let mut repeat = 10usize;
    let mut inputs: Vec<PathBuf> = Vec::new();
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--out" => out_dir = PathBuf::from(it.next().ok_or("--out DIR")?),
            "--repeat" => repeat = it.next().and_then(|v| v.parse().ok()).ok_or("--repeat N")?,
            "--synth" => {
                let root = PathBuf::from(it.next().ok_or("--synth DIR")?);
                let cfg = SynthConfig {
                    sequences: 2,
                    frames: 6,
                    // The world of the recorded measurements (bench/results/jpeg_decode.md).
                    schedule: ScheduleMode::Classic,
                    ..SynthConfig::default()
                };
                generate(&cfg, &root, true, &|_| {}).map_err(|e| e.to_string())?;
                inputs.push(root);
            }
            _ => inputs.push(PathBuf::from(a)),
        }
    }
    std::fs::create_dir_all(&out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
    let mut files = Vec::new();
    for p in &inputs {
        jpegs(p, &mut files);
    }
    let mut backends = vec![
        ("jpeg-decoder", JpegBackend::JpegDecoder),
        ("zune", JpegBackend::Zune),
    ];
    if JpegBackend::TURBOJPEG_AVAILABLE {
        backends.push(("turbojpeg", JpegBackend::TurboJpeg));
    }
    for (i, f) in files.iter().enumerate() {
        let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
        for (name, b) in &backends {
            let origin = f.display().to_string();
            let img = match decode_bytes_with(&bytes, &origin, *b) {
                Ok(img) => img,
                Err(e) => {
                    println!(
                        "{}",
                        serde_json::json!({"index": i, "file": origin, "backend": name, "error": e.to_string()})
                    );
                    continue;
                }
            };
            let raw = out_dir.join(format!("{i}.{name}.bgr"));
            std::fs::write(&raw, &img.data).map_err(|e| format!("{}: {e}", raw.display()))?;
            let mut ms = Vec::with_capacity(repeat);
            for _ in 0..repeat {
                let t = Instant::now();
                let img = decode_bytes_with(&bytes, &origin, *b).map_err(|e| e.to_string())?;
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                std::hint::black_box(img);
            }
            ms.sort_by(f64::total_cmp);
            println!(
                "{}",
                serde_json::json!({
                    "index": i, "file": origin, "backend": name, "height": img.height,
                    "width": img.width, "raw": raw.display().to_string(),
                    "median_ms": ms[ms.len() / 2], "min_ms": ms[0],
                })
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("jpeg_bench: {e}");
            ExitCode::FAILURE
        }
    }
}
