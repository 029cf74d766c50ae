//! Training logs beside `metrics.jsonl`: TensorBoard event files and an Ultralytics-style
//! `results.csv`.
//!
//! # Why the event writer is written here
//! The crates.io writers were judged (2026-12) and none is maintained: `tensorboard-rs` (last
//! release 0.5.9, March 2022) pulls `protobuf` 2.x (affected by RUSTSEC-2024-0437) and a second,
//! old `image` 0.23; `tboard` 0.1.1 (2023, no release since) generates its protobuf code with
//! `prost-build` at build time, which needs a `protoc` binary that this project's machines do not
//! have. What TensorBoard reads is small and frozen (TensorFlow's `record_writer.cc` framing and
//! three protobuf messages), so the ~100 lines below write it; the checksum comes from the
//! maintained `crc32c` crate.
//!
//! # Format
//! A TFRecord file: each record is `u64 length (LE)`, `u32 masked CRC32C of those 8 bytes`, the
//! data, `u32 masked CRC32C of the data`; mask = `((crc >> 15) | (crc << 17)) + 0xa282ead8`.
//! Each record is a `tensorflow.Event` (`wall_time` = 1 double, `step` = 2 int64, `file_version`
//! = 3 string, `summary` = 5, `session_log` = 7); the first record has `file_version =
//! "brain.Event:2"`. Scalars are `Summary { value: [{ tag = 1, simple_value = 2 (float) }] }`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// CRC32C masked as TFRecord stores it.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
    varint(out, (u64::from(field) << 3) | u64::from(wire));
}

fn bytes_field(out: &mut Vec<u8>, field: u32, data: &[u8]) {
    key(out, field, 2);
    varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

/// What an `Event` carries besides its time and step.
enum Payload<'a> {
    FileVersion(&'a str),
    Scalars(&'a [(String, f64)]),
    /// `SessionLog { status: START }`: TensorBoard drops the events at and after this step that
    /// earlier files hold (a resumed run rewrites them).
    SessionStart,
}

fn encode_event(wall_time: f64, step: i64, payload: &Payload) -> Vec<u8> {
    let mut e = Vec::new();
    key(&mut e, 1, 1);
    e.extend_from_slice(&wall_time.to_le_bytes());
    if step != 0 {
        key(&mut e, 2, 0);
        varint(&mut e, step as u64);
    }
    match payload {
        Payload::FileVersion(v) => bytes_field(&mut e, 3, v.as_bytes()),
        Payload::Scalars(values) => {
            let mut summary = Vec::new();
            for (tag, v) in values.iter() {
                let mut value = Vec::new();
                bytes_field(&mut value, 1, tag.as_bytes());
                key(&mut value, 2, 5);
                value.extend_from_slice(&(*v as f32).to_le_bytes());
                bytes_field(&mut summary, 1, &value);
            }
            bytes_field(&mut e, 5, &summary);
        }
        Payload::SessionStart => bytes_field(&mut e, 7, &[0x08, 0x01]),
    }
    e
}

/// One TFRecord: length, its masked CRC, the data, its masked CRC.
fn frame_record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut r = Vec::with_capacity(data.len() + 16);
    r.extend_from_slice(&len);
    r.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    r.extend_from_slice(data);
    r.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    r
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn host_name() -> String {
    let h = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .unwrap_or_default();
    // Keep the file name one plain path component.
    let h: String = h
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .collect();
    if h.is_empty() {
        "localhost".into()
    } else {
        h
    }
}

/// A TensorBoard event file `DIR/events.out.tfevents.<unix s>.<host>.<pid>.<n>` of scalars.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
    flushed: Instant,
}

/// [`EventWriter::scalars`] flushes when its last flush is older than this, so that a live
/// TensorBoard follows the run.
const FLUSH_EVERY: Duration = Duration::from_secs(5);

impl EventWriter {
    /// A new event file in `dir` (created), with its `brain.Event:2` header record. With
    /// `restart_at = Some(step)` (a resumed run), a `SessionLog START` at `step` follows, so that
    /// TensorBoard drops what older files in `dir` logged from that step on.
    pub fn create(dir: &Path, restart_at: Option<i64>) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let t = now_s();
        let base = format!(
            "events.out.tfevents.{}.{}.{}",
            t as u64,
            host_name(),
            std::process::id()
        );
        let mut n = 0u32;
        let (path, file) = loop {
            let p = dir.join(format!("{base}.{n}"));
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&p)
            {
                Ok(f) => break (p, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(e),
            }
        };
        let mut w = Self {
            path,
            out: BufWriter::new(file),
            flushed: Instant::now(),
        };
        w.write(t, 0, &Payload::FileVersion("brain.Event:2"))?;
        if let Some(step) = restart_at {
            w.write(t, step, &Payload::SessionStart)?;
        }
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, wall_time: f64, step: i64, p: &Payload) -> std::io::Result<()> {
        self.out
            .write_all(&frame_record(&encode_event(wall_time, step, p)))
    }

    /// One event at `step` holding every `(tag, value)` scalar (stored as f32, as TensorBoard
    /// keeps them). Flushed at least every few seconds.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> std::io::Result<()> {
        self.write(now_s(), step as i64, &Payload::Scalars(values))?;
        if self.flushed.elapsed() >= FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.flushed = Instant::now();
        self.out.flush()
    }
}

/// A CSV field: numbers as Rust prints them (shortest round-trip), missing as empty.
fn csv_num(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x}"))
}

/// The names of the 12 COCO summary statistics, in `stats` order.
pub const COCO_STATS: [&str; 12] = [
    "AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl",
];

/// The loss components of a detector `train` line of `metrics.jsonl`, by column name.
pub const DETECTOR_LOSSES: [(&str, &str); 6] = [
    ("loss_total", "total"),
    ("loss_iou", "iou"),
    ("loss_obj", "obj"),
    ("loss_cls", "cls"),
    ("loss_l1", "l1"),
    ("fg_per_gt", "fg_per_gt"),
];

/// `results.csv` of a detector run from its `metrics.jsonl` text: one row per evaluation
/// (`iter`, `epoch`, then the mean of each loss component, the last `lr` and the mean
/// `images_per_s` over the training iterations since the previous row — empty when there were
/// none, as for an evaluation before training — then the 12 COCO statistics).
pub fn detector_results_csv(metrics: &str) -> String {
    let mut header: Vec<String> = vec!["iter".into(), "epoch".into()];
    header.extend(DETECTOR_LOSSES.iter().map(|(c, _)| c.to_string()));
    header.push("lr".into());
    header.push("images_per_s".into());
    header.extend(COCO_STATS.iter().map(|s| s.to_string()));
    let mut out = header.join(",");
    out.push('\n');
    let mut sums = [0.0f64; DETECTOR_LOSSES.len() + 1];
    let mut n = 0usize;
    let mut lr = None;
    for line in metrics.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        match v["kind"].as_str() {
            Some("train") => {
                for (s, (_, k)) in sums.iter_mut().zip(DETECTOR_LOSSES.iter()) {
                    *s += v["loss"][k].as_f64().unwrap_or(f64::NAN);
                }
                sums[DETECTOR_LOSSES.len()] += v["images_per_s"].as_f64().unwrap_or(f64::NAN);
                lr = v["lr"].as_f64();
                n += 1;
            }
            Some("eval") => {
                let mean = |s: f64| (n > 0).then(|| s / n as f64);
                let mut row = vec![csv_num(v["iter"].as_f64()), csv_num(v["epoch"].as_f64())];
                row.extend(
                    sums.iter()
                        .take(DETECTOR_LOSSES.len())
                        .map(|&s| csv_num(mean(s))),
                );
                row.push(csv_num(if n > 0 { lr } else { None }));
                row.push(csv_num(mean(sums[DETECTOR_LOSSES.len()])));
                row.extend((0..12).map(|i| csv_num(v["stats"][i].as_f64())));
                out.push_str(&row.join(","));
                out.push('\n');
                sums = [0.0; DETECTOR_LOSSES.len() + 1];
                n = 0;
                lr = None;
            }
            _ => {}
        }
    }
    out
}

/// The phases of a DyRoNet run, in `results.csv` column order.
pub const DYRONET_PHASES: [&str; 3] = ["router", "branch", "moe"];

/// `results.csv` of a `dyronet train dyronet` run from its `metrics.jsonl` text: one row per
/// epoch (`epoch`, `phase`, `iter` = training iterations done at the end of the epoch, counted
/// over the run; `loss_<phase>` = the mean loss of the epoch in its phase's column, the others
/// empty; `share_<branch>` = the share of samples routed to each branch).
pub fn dyronet_results_csv(metrics: &str, branches: &[String]) -> String {
    let mut header: Vec<String> = vec!["epoch".into(), "phase".into(), "iter".into()];
    header.extend(DYRONET_PHASES.iter().map(|p| format!("loss_{p}")));
    header.extend(branches.iter().map(|b| format!("share_{b}")));
    let mut out = header.join(",");
    out.push('\n');
    let (mut iters, mut sum, mut n) = (0u64, 0.0f64, 0usize);
    for line in metrics.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        match v["kind"].as_str() {
            Some("train") => {
                iters += 1;
                sum += v["loss"].as_f64().unwrap_or(f64::NAN);
                n += 1;
            }
            Some("selection") => {
                let phase = v["phase"].as_str().unwrap_or("");
                let mut row = vec![
                    csv_num(v["epoch"].as_f64()),
                    phase.to_string(),
                    iters.to_string(),
                ];
                row.extend(
                    DYRONET_PHASES
                        .iter()
                        .map(|p| csv_num((*p == phase && n > 0).then(|| sum / n as f64))),
                );
                row.extend(
                    (0..branches.len()).map(|i| csv_num(v["selection"]["share"][i].as_f64())),
                );
                out.push_str(&row.join(","));
                out.push('\n');
                (sum, n) = (0.0, 0);
            }
            _ => {}
        }
    }
    out
}

/// The number of `train` lines of a `metrics.jsonl` text (the step a resumed run goes on from).
pub fn count_train_lines(metrics: &str) -> u64 {
    metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "train")
        .count() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::manual_rotate)] // the mask as TensorFlow's crc32c.h spells it
    fn crc32c_check_value_and_mask() {
        // RFC 3720's check value for "123456789".
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        let c = 0xe306_9283u32;
        assert_eq!(
            masked_crc32c(b"123456789"),
            ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn file_version_event_bytes() {
        // wall_time 1.5, step 0 (omitted), file_version "brain.Event:2".
        let e = encode_event(1.5, 0, &Payload::FileVersion("brain.Event:2"));
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.push(0x1a);
        want.push(13);
        want.extend_from_slice(b"brain.Event:2");
        assert_eq!(e, want);
    }

    #[test]
    fn session_start_is_field_7() {
        // Event.session_log = 7 (6 is the deprecated log_message), SessionLog.status START = 1.
        let e = encode_event(0.0, 16, &Payload::SessionStart);
        assert_eq!(&e[9..], &[0x10, 16, 0x3a, 2, 0x08, 0x01]);
    }

    #[test]
    fn csv_rows_are_interval_means() {
        let m = r#"{"kind":"eval","iter":0,"epoch":0,"elapsed_s":0.1,"ap":0.0,"ap50":0.0,"ap75":0.0,"stats":[0,0,0,0,0,0,0,0,0,0,0,0]}
{"kind":"train","iter":1,"epoch":0,"lr":0.1,"loss":{"total":2.0,"iou":1.0,"obj":0.5,"cls":0.5,"l1":0.0,"num_fg":3,"fg_per_gt":1.0},"images_per_s":4.0,"elapsed_s":1.0}
{"kind":"train","iter":2,"epoch":0,"lr":0.2,"loss":{"total":4.0,"iou":2.0,"obj":1.5,"cls":0.5,"l1":0.0,"num_fg":3,"fg_per_gt":2.0},"images_per_s":6.0,"elapsed_s":2.0}
{"kind":"eval","iter":2,"epoch":0,"elapsed_s":2.5,"ap":0.25,"ap50":0.5,"ap75":0.125,"stats":[0.25,0.5,0.125,-1,0,0,0,0,0,0,0,0]}
"#;
        let csv = detector_results_csv(m);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].starts_with("iter,epoch,loss_total,loss_iou,"));
        assert_eq!(lines[1], "0,0,,,,,,,,,0,0,0,0,0,0,0,0,0,0,0,0");
        assert_eq!(
            lines[2],
            "2,0,3,1.5,1,0.5,0,1.5,0.2,5,0.25,0.5,0.125,-1,0,0,0,0,0,0,0,0"
        );
    }
}
