//! Helpers the CLI test binaries share: run the binary, read its output and JSON files.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

/// Run `dyronet ARGS` (help wrapped at 100 columns, as the snapshots are).
pub fn dyronet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dyronet"))
        .args(args)
        .env("COLUMNS", "100")
        .output()
        .expect("run dyronet")
}

/// `dyronet` as a command to add arguments and environment to.
pub fn command() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dyronet"))
}

/// Run `cmd` and require success (stderr in the message otherwise).
pub fn run_ok(cmd: &mut Command) {
    let out = cmd.output().expect("run dyronet");
    assert!(
        out.status.success(),
        "{:?} failed:\n{}",
        cmd,
        String::from_utf8_lossy(&out.stderr)
    );
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Run `dyronet ARGS` and require success (stderr in the message otherwise).
pub fn ok(args: &[&str]) -> Output {
    let o = dyronet(args);
    assert!(o.status.success(), "dyronet {args:?}:\n{}", stderr(&o));
    o
}

pub fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

/// The outputs of a `stream run --out` sequence entry as matching sets, per output, each value
/// with tolerance `atol + rtol·|v|`.
pub fn stream_outputs(
    seq: &serde_json::Value,
    atol: f64,
    rtol: f64,
) -> Vec<Vec<dyronet_geom::matching::Detection>> {
    seq["results"]
        .as_array()
        .expect("results")
        .iter()
        .map(|r| {
            let boxes = r["bboxes_ltrb"].as_array().expect("boxes");
            let labels = r["labels"].as_array().expect("labels");
            let scores = r["scores"].as_array().expect("scores");
            boxes
                .iter()
                .zip(labels)
                .zip(scores)
                .map(|((b, l), s)| {
                    let b: Vec<f64> = b
                        .as_array()
                        .expect("box")
                        .iter()
                        .map(|v| v.as_f64().expect("f"))
                        .collect();
                    dyronet_geom::matching::Detection::new(
                        l.as_i64().expect("label"),
                        [b[0], b[1], b[2], b[3]],
                        s.as_f64().expect("score"),
                        atol,
                        rtol,
                    )
                })
                .collect()
        })
        .collect()
}
