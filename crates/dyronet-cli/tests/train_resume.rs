//! `dyronet train detector`: a run killed with SIGKILL in the middle and continued with `--resume`
//! reproduces the uninterrupted run exactly (every logged loss, every evaluation, the final
//! weights), on a tiny synthetic world and a nano model.

mod common;
use common::{command as dyronet, run_ok as ok};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dyronet-resume-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

/// The deterministic part of metrics.jsonl: every line without its timing fields.
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).expect("metrics.jsonl");
    text.lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).expect("json line");
            let o = v.as_object_mut().expect("object");
            o.remove("elapsed_s");
            o.remove("images_per_s");
            v
        })
        .collect()
}

#[test]
fn kill_9_then_resume_reproduces_the_uninterrupted_run() {
    let world = tmp("world");
    ok(dyronet()
        .args([
            "data",
            "synth",
            "--sequences",
            "3",
            "--frames",
            "14",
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
[optim]
batch_size = 2
lr_per_image = 0.005
epochs = 2
warmup_epochs = 0.5
[run]
seed = 3
checkpoint_every = 2
threads = 1
"#,
            world.display()
        ),
    )
    .expect("write recipe");

    let a = tmp("run-a");
    ok(dyronet()
        .args(["train", "detector", "--config"])
        .arg(&recipe)
        .arg("--out")
        .arg(&a));
    let want = metrics(&a);
    let n_train = want.iter().filter(|v| v["kind"] == "train").count();
    assert!(n_train >= 10, "only {n_train} iterations");
    assert!(want.iter().any(|v| v["kind"] == "eval"));

    // Run B: SIGKILL once a few iterations (and so a snapshot) are done, then resume.
    let b = tmp("run-b");
    let mut child = dyronet()
        .args(["train", "detector", "--config"])
        .arg(&recipe)
        .arg("--out")
        .arg(&b)
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    let kill_after = n_train / 2;
    loop {
        let lines = std::fs::read_to_string(b.join("metrics.jsonl"))
            .map(|t| t.lines().filter(|l| l.contains("\"train\"")).count())
            .unwrap_or(0);
        if lines > kill_after {
            break;
        }
        if let Some(status) = child.try_wait().expect("wait") {
            panic!("run B ended ({status}) before it could be killed");
        }
        assert!(t0.elapsed() < Duration::from_secs(600), "run B too slow");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    let partial = metrics(&b).len();
    assert!(partial < want.len(), "the run finished before the kill");
    // Resumed with an explicit --device cpu (run A and B's first part ran under the default
    // auto): the snapshot's CPU tensors load into the chosen device and the run is the same.
    ok(dyronet()
        .args(["train", "detector", "--device", "cpu", "--resume"])
        .arg(&b));
    let got = metrics(&b);
    assert_eq!(got.len(), want.len(), "metrics lines");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "metrics line {i} differs after resume");
    }
    let wa = std::fs::read(a.join("model.safetensors")).expect("model a");
    let wb = std::fs::read(b.join("model.safetensors")).expect("model b");
    assert!(wa == wb, "final weights differ");
    for d in [&world, &a, &b] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&recipe);
}
