//! `dyronet train detector` writes TensorBoard event files, `results.csv` and `results.png`
//! that say what `metrics.jsonl` says. The event file is read back by a reader written here,
//! independently of the writer: TFRecord framing with both CRC32Cs checked (a bitwise CRC, not
//! the `crc32c` crate the writer uses), then the `Event` / `Summary` protobuf decoded by hand.

mod common;
use common::{command as dyronet, run_ok as ok};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dyronet-logs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82f63b78), one bit at a time.
fn crc32c_bitwise(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 == 1 {
                (c >> 1) ^ 0x82f6_3b78
            } else {
                c >> 1
            };
        }
    }
    !c
}

// Spelled as TensorFlow's `crc32c::Mask`, not as the writer does.
#[allow(clippy::manual_rotate)]
fn masked(data: &[u8]) -> u32 {
    let c = crc32c_bitwise(data);
    ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8)
}

/// The records of a TFRecord file, with both checksums of each checked.
fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
    let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        assert!(i + 12 <= bytes.len(), "truncated record header at {i}");
        let len_bytes = &bytes[i..i + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        assert_eq!(u32_at(i + 8), masked(len_bytes), "length CRC at {i}");
        let d = i + 12;
        assert!(d + len + 4 <= bytes.len(), "truncated record at {i}");
        let data = &bytes[d..d + len];
        assert_eq!(u32_at(d + len), masked(data), "data CRC at {i}");
        out.push(data.to_vec());
        i = d + len + 4;
    }
    out
}

/// One protobuf field: number and value.
#[derive(Debug)]
enum Field {
    Varint(u64),
    Fixed64([u8; 8]),
    Bytes(Vec<u8>),
    Fixed32([u8; 4]),
}

fn fields(mut b: &[u8]) -> Vec<(u64, Field)> {
    fn varint(b: &mut &[u8]) -> u64 {
        let mut v = 0u64;
        let mut shift = 0;
        loop {
            let byte = b[0];
            *b = &b[1..];
            v |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                return v;
            }
            shift += 7;
        }
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let k = varint(&mut b);
        let f = match k & 7 {
            0 => Field::Varint(varint(&mut b)),
            1 => {
                let v = b[..8].try_into().expect("8");
                b = &b[8..];
                Field::Fixed64(v)
            }
            2 => {
                let n = varint(&mut b) as usize;
                let v = b[..n].to_vec();
                b = &b[n..];
                Field::Bytes(v)
            }
            5 => {
                let v = b[..4].try_into().expect("4");
                b = &b[4..];
                Field::Fixed32(v)
            }
            w => panic!("wire type {w}"),
        };
        out.push((k >> 3, f));
    }
    out
}

#[derive(Debug, Default)]
struct Event {
    wall_time: f64,
    step: i64,
    file_version: Option<String>,
    scalars: Vec<(String, f32)>,
}

fn decode_event(b: &[u8]) -> Event {
    let mut e = Event::default();
    for (n, f) in fields(b) {
        match (n, f) {
            (1, Field::Fixed64(v)) => e.wall_time = f64::from_le_bytes(v),
            (2, Field::Varint(v)) => e.step = v as i64,
            (3, Field::Bytes(v)) => e.file_version = Some(String::from_utf8(v).expect("utf8")),
            (5, Field::Bytes(summary)) => {
                for (vn, vf) in fields(&summary) {
                    let (1, Field::Bytes(value)) = (vn, vf) else {
                        panic!("Summary field {vn}");
                    };
                    let (mut tag, mut x) = (None, None);
                    for (k, f) in fields(&value) {
                        match (k, f) {
                            (1, Field::Bytes(t)) => tag = Some(String::from_utf8(t).expect("tag")),
                            (2, Field::Fixed32(v)) => x = Some(f32::from_le_bytes(v)),
                            (k, f) => panic!("Summary.Value field {k}: {f:?}"),
                        }
                    }
                    e.scalars
                        .push((tag.expect("a tag"), x.expect("a simple_value")));
                }
            }
            (n, f) => panic!("Event field {n}: {f:?}"),
        }
    }
    e
}

const LOSSES: [(&str, &str); 6] = [
    ("loss_total", "total"),
    ("loss_iou", "iou"),
    ("loss_obj", "obj"),
    ("loss_cls", "cls"),
    ("loss_l1", "l1"),
    ("fg_per_gt", "fg_per_gt"),
];
const STATS: [&str; 12] = [
    "AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl",
];

#[test]
fn tensorboard_results_csv_and_png_match_metrics_jsonl() {
    let world = tmp("world");
    ok(dyronet()
        .args([
            "data",
            "synth",
            "--sequences",
            "2",
            "--frames",
            "12",
            "--size",
            "64x96",
        ])
        .arg("--out")
        .arg(&world));
    let recipe = tmp("recipe.toml");
    std::fs::write(
        &recipe,
        format!(
            r#"[model]
family = "streamyolo"
scale = "nano"
[data]
root = "{}"
input = [64, 96]
val_frames = 4
[optim]
batch_size = 2
lr_per_image = 0.005
epochs = 1
warmup_epochs = 0.5
max_iters = 6
[run]
seed = 5
eval_every = 3
eval_at_start = true
threads = 1
"#,
            world.display()
        ),
    )
    .expect("write recipe");
    let run = tmp("run");
    ok(dyronet()
        .args(["train", "detector", "--config"])
        .arg(&recipe)
        .arg("--out")
        .arg(&run));

    let metrics: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics.jsonl")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    let train: Vec<&serde_json::Value> = metrics.iter().filter(|v| v["kind"] == "train").collect();
    let evals: Vec<&serde_json::Value> = metrics.iter().filter(|v| v["kind"] == "eval").collect();
    assert_eq!(train.len(), 6);
    assert!(evals.len() >= 3, "{} evaluations", evals.len());

    // --- TensorBoard ---
    let tb: Vec<PathBuf> = std::fs::read_dir(run.join("tensorboard"))
        .expect("tensorboard dir")
        .map(|e| e.expect("entry").path())
        .collect();
    assert_eq!(tb.len(), 1, "{tb:?}");
    let name = tb[0]
        .file_name()
        .expect("name")
        .to_string_lossy()
        .to_string();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    let recs = records(&std::fs::read(&tb[0]).expect("event file"));
    let events: Vec<Event> = recs.iter().map(|r| decode_event(r)).collect();
    assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
    assert!(
        events[0].wall_time > 1.0e9,
        "wall_time {}",
        events[0].wall_time
    );
    // Expected scalars: (step, tag) → value, from metrics.jsonl.
    let mut want: BTreeMap<(i64, String), f32> = BTreeMap::new();
    for t in &train {
        let step = t["iter"].as_i64().expect("iter");
        for (col, key) in LOSSES {
            let v = t["loss"][key].as_f64().expect("loss value");
            want.insert((step, format!("train/{col}")), v as f32);
        }
        for key in ["lr", "images_per_s"] {
            want.insert(
                (step, format!("train/{key}")),
                t[key].as_f64().expect(key) as f32,
            );
        }
    }
    for e in &evals {
        let step = e["iter"].as_i64().expect("iter");
        for (i, s) in STATS.iter().enumerate() {
            want.insert(
                (step, format!("eval/{s}")),
                e["stats"][i].as_f64().expect("stat") as f32,
            );
        }
    }
    let mut got: BTreeMap<(i64, String), f32> = BTreeMap::new();
    for e in &events[1..] {
        assert!(e.file_version.is_none());
        assert!(!e.scalars.is_empty());
        for (tag, v) in &e.scalars {
            let prev = got.insert((e.step, tag.clone()), *v);
            assert!(prev.is_none(), "{tag} twice at step {}", e.step);
        }
    }
    assert_eq!(got.len(), want.len(), "number of scalars");
    for (k, w) in &want {
        let g = got.get(k).unwrap_or_else(|| panic!("no scalar {k:?}"));
        assert_eq!(g.to_bits(), w.to_bits(), "{k:?}: {g} vs {w}");
    }
    assert!(got.contains_key(&(6, "eval/AP".to_string())));

    // --- results.csv ---
    let csv = std::fs::read_to_string(run.join("results.csv")).expect("results.csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let mut cols = vec!["iter", "epoch"];
    cols.extend(LOSSES.iter().map(|(c, _)| *c));
    cols.extend(["lr", "images_per_s"]);
    cols.extend(STATS);
    assert_eq!(header, cols);
    let rows: Vec<Vec<Option<f64>>> = lines
        .map(|l| {
            l.split(',')
                .map(|f| (!f.is_empty()).then(|| f.parse().expect("number")))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), evals.len());
    let mut prev_iter = -1i64;
    for (row, e) in rows.iter().zip(&evals) {
        assert_eq!(row.len(), cols.len());
        let it = e["iter"].as_i64().expect("iter");
        assert_eq!(row[0], Some(it as f64));
        assert_eq!(row[1], e["epoch"].as_f64());
        let since: Vec<&&serde_json::Value> = train
            .iter()
            .filter(|t| {
                let i = t["iter"].as_i64().expect("iter");
                i > prev_iter && i <= it
            })
            .collect();
        for (c, (_, key)) in LOSSES.iter().enumerate() {
            let want = (!since.is_empty()).then(|| {
                since
                    .iter()
                    .map(|t| t["loss"][key].as_f64().expect("v"))
                    .sum::<f64>()
                    / since.len() as f64
            });
            match (row[2 + c], want) {
                (None, None) => {}
                (Some(g), Some(w)) => assert!((g - w).abs() <= 1e-12 * w.abs().max(1.0)),
                (g, w) => panic!("{key} at iter {it}: {g:?} vs {w:?}"),
            }
        }
        assert_eq!(row[8], since.last().and_then(|t| t["lr"].as_f64()));
        for (i, _) in STATS.iter().enumerate() {
            assert_eq!(row[10 + i], e["stats"][i].as_f64());
        }
        prev_iter = it;
    }

    // --- results.png ---
    let png = std::fs::read(run.join("results.png")).expect("results.png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let img = image::load_from_memory(&png).expect("a valid PNG");
    assert!(img.width() >= 600 && img.height() >= 600);

    for d in [&world, &run] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&recipe);
}
