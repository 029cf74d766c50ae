//! Progress on stderr: plain lines when stderr is not a terminal (as here, captured), nothing with
//! the global `--quiet`, and stdout unchanged either way.

use std::path::Path;
use std::process::{Command, Output};

fn dyronet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dyronet"))
        .args(args)
        .output()
        .expect("run dyronet")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// `dyronet PREFIX synth --out OUT ... EXTRA` (PREFIX is `data` with or without `--quiet`).
fn synth(prefix: &[&str], out: &Path, extra: &[&str]) -> Output {
    let mut args = prefix.to_vec();
    args.extend([
        "synth",
        "--out",
        out.to_str().expect("utf8"),
        "--sequences",
        "2",
        "--frames",
        "6",
        "--size",
        "48x64",
        "--json",
    ]);
    args.extend_from_slice(extra);
    let o = dyronet(&args);
    assert!(o.status.success(), "{}", text(&o.stderr));
    o
}

/// stdout without the timing fields (they differ between two runs).
fn stable_stdout(o: &Output) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is JSON");
    for k in ["seconds", "frames_per_second"] {
        v.as_object_mut().expect("object").remove(k);
    }
    v
}

#[test]
fn plain_progress_lines_when_not_a_terminal_and_none_with_quiet() {
    let dir = std::env::temp_dir().join(format!("dyronet-progress-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);

    let loud = synth(&["data"], &dir.join("a"), &[]);
    let err = text(&loud.stderr);
    // No terminal: no bar drawing (carriage returns, escape sequences), plain lines instead.
    assert!(!err.contains('\r') && !err.contains('\x1b'), "{err:?}");
    // Work that ends within 2 s prints no progress; longer work a line per quarter and a last
    // line (the rule itself is unit-tested in src/progress.rs).
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("synth: ")).collect();
    assert!(lines.len() <= 4, "{err}");
    if let Some((last, rest)) = lines.split_last() {
        assert!(
            last.starts_with("synth: 12/12 frames (100 %) in ") && last.ends_with(" frames/s"),
            "{err}"
        );
        for l in rest {
            assert!(l.contains("frames/s, ETA "), "{err}");
        }
    }

    // --quiet anywhere (a global flag): no progress; the same stdout.
    for (i, q) in [["--quiet", "data"], ["data", "-q"]].iter().enumerate() {
        let o = synth(q, &dir.join(format!("q{i}")), &[]);
        assert!(!text(&o.stderr).contains("synth: "), "{}", text(&o.stderr));
        assert_eq!(stable_stdout(&o), stable_stdout(&loud));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn data_check_prints_plain_progress_and_stdout_is_unchanged_by_quiet() {
    let dir = std::env::temp_dir().join(format!("dyronet-progress-check-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    synth(&["data"], &dir, &["--quiet"]);
    let root = dir.to_str().expect("utf8");
    let loud = dyronet(&[
        "data", "check", "--root", root, "--split", "val", "--decode",
    ]);
    assert!(loud.status.success(), "{}", text(&loud.stderr));
    let err = text(&loud.stderr);
    assert!(!err.contains('\r') && !err.contains('\x1b'), "{err:?}");
    for l in err.lines().filter(|l| l.starts_with("decode: ")) {
        assert!(l.contains(" images ("), "{err}");
    }
    let quiet = dyronet(&[
        "data", "check", "--root", root, "--split", "val", "--decode", "-q",
    ]);
    assert!(quiet.status.success(), "{}", text(&quiet.stderr));
    assert!(
        !text(&quiet.stderr).contains("decode: "),
        "{}",
        text(&quiet.stderr)
    );
    assert_eq!(quiet.stdout, loud.stdout);
    let _ = std::fs::remove_dir_all(&dir);
}
