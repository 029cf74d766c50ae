//! `--device`, `dyronet env`, `--version` and the binary's RUNPATH, through the binary.
//!
//! On a machine without a usable GPU (CI, the development machine) `--device cuda` must fail
//! with a message naming what is missing; where `dyronet env` reports CUDA available, the same
//! commands must succeed instead.

mod common;

use std::path::{Path, PathBuf};

use common::{command, dyronet, ok, s, stderr, stdout};
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn bank() -> String {
    repo().join("examples/bank/bank.toml").display().to_string()
}

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dyronet-device-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).expect("tmp dir");
    p
}

fn env_json() -> Value {
    let o = ok(&["env", "--json"]);
    serde_json::from_str(&stdout(&o)).expect("env --json is JSON")
}

/// No panic, no backtrace: a user-facing error line.
fn assert_clean_error(o: &std::process::Output, what: &str) {
    let e = stderr(o);
    assert!(!o.status.success(), "{what}: succeeded without CUDA:\n{e}");
    assert_eq!(o.status.code(), Some(1), "{what}: exit code\n{e}");
    assert!(
        !e.contains("panicked") && !e.contains("backtrace"),
        "{what}: {e}"
    );
    assert!(e.contains("error: "), "{what}: {e}");
}

/// The message must name what is missing: the libtorch_cuda.so that cannot load (with the
/// loader's reason and the setup options), a CPU-only libtorch, or the absent GPU.
fn assert_names_what_is_missing(e: &str, what: &str) {
    let load = e.contains("libtorch_cuda.so cannot be loaded")
        || (e.contains("libtorch_cuda.so") && e.contains("cannot be loaded: "));
    let cpu_only = e.contains("no libtorch_cuda.so beside libtorch_cpu.so");
    let no_gpu = e.contains("no GPU is available");
    let range = e.contains("CUDA device(s)");
    assert!(load || cpu_only || no_gpu || range, "{what}: {e}");
    if load || cpu_only {
        assert!(
            e.contains("scripts/setup-libtorch.sh --cuda"),
            "{what}: {e}"
        );
        assert!(e.contains("--use-existing PATH_TO_TORCH"), "{what}: {e}");
    }
}

#[test]
fn cuda_without_a_usable_gpu_is_a_clear_error_on_every_network_command() {
    let env = env_json();
    let available = env["cuda_available"].as_bool().expect("cuda_available");
    let count = env["cuda_device_count"].as_u64().expect("count");
    let dir = tmp("cuda");
    let fixtures = std::env::var("DYRONET_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|_| repo().join("../shared/fixtures"));
    let nano = fixtures.join("streamyolo_nano");
    let weights = repo().join("examples/bank/branch0.safetensors");
    let recipe = repo().join("examples/bank/nano.detector.recipe.toml");
    let dy_recipe = repo().join("examples/bank/dyronet.recipe.toml");
    let b = bank();
    let out = |n: &str| dir.join(n).display().to_string();
    let (o_det, o_prof, o_stream, o_run, o_eval, o_demo, o_dy) = (
        out("dets.json"),
        out("profile.json"),
        out("r.json"),
        out("run"),
        out("root"),
        out("demo"),
        out("dyrun"),
    );
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).expect("frames dir");
    let cases: Vec<(&str, Vec<&str>)> = vec![
        ("router inspect", vec!["router", "inspect", &b]),
        (
            "detect",
            vec![
                "detect",
                "--weights",
                s(&weights),
                "--frames",
                s(&frames),
                "--out",
                &o_det,
            ],
        ),
        ("verify", vec!["verify", s(&nano)]),
        (
            "bench latency",
            vec!["bench", "latency", "--bank", &b, "--out", &o_prof],
        ),
        (
            "stream run",
            vec![
                "stream",
                "run",
                "--bank",
                &b,
                "--root",
                &o_eval,
                "--strategy",
                "router",
                "--clock",
                "realtime",
                "--out",
                &o_stream,
            ],
        ),
        (
            "train detector",
            vec!["train", "detector", "--config", s(&recipe), "--out", &o_run],
        ),
        (
            "eval dyronet",
            vec!["eval", "dyronet", "--bank", &b, "--root", &o_eval, "--all"],
        ),
        (
            "train dyronet",
            vec![
                "train",
                "dyronet",
                "--config",
                s(&dy_recipe),
                "--out",
                &o_dy,
            ],
        ),
        ("demo", vec!["demo", "--quick", "--out", &o_demo]),
    ];
    for spec in ["cuda", "cuda:1"] {
        for (what, args) in &cases {
            let mut args = args.clone();
            args.extend(["--device", spec]);
            let o = command()
                .args(&args)
                .current_dir(repo())
                .output()
                .expect("run dyronet");
            let e = stderr(&o);
            let what = format!("{what} --device {spec}");
            if !available || (spec == "cuda:1" && count < 2) {
                assert_clean_error(&o, &what);
                assert_names_what_is_missing(&e, &what);
                assert!(e.contains(&format!("--device {spec}")), "{what}: {e}");
                if available {
                    assert!(
                        e.contains("cuda:1 asked for, but this machine has"),
                        "{what}: {e}"
                    );
                }
            } else {
                // With a GPU the device resolves: whatever fails later is not the device.
                assert!(e.contains(&format!("device: {spec}")), "{what}: {e}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn auto_and_cpu_run_on_the_cpu_here() {
    let env = env_json();
    let o = ok(&["router", "inspect", &bank()]);
    let e = stderr(&o);
    if env["cuda_available"] == false {
        assert!(e.contains("device: cpu (auto: CUDA not available: "), "{e}");
        assert!(
            stdout(&o).contains("devices: router cpu, branches cpu, cpu"),
            "{}",
            stdout(&o)
        );
    } else {
        assert!(e.contains("device: cuda:0 (auto: first of"), "{e}");
    }
    let o = ok(&["router", "inspect", &bank(), "--device", "cpu"]);
    assert!(
        stderr(&o).lines().any(|l| l == "device: cpu"),
        "{}",
        stderr(&o)
    );
    assert!(stdout(&o).contains("devices: router cpu, branches cpu, cpu"));
    let o = dyronet(&["router", "inspect", &bank(), "--device", "tpu"]);
    assert_eq!(o.status.code(), Some(2), "a parse error: {}", stderr(&o));
    assert!(
        stderr(&o).contains("expected auto, cpu, cuda or cuda:N"),
        "{}",
        stderr(&o)
    );
}

/// A copy of the bundled bank with `extra` in branch 0's table (weights paths made absolute).
fn bank_with(dir: &Path, extra: &str) -> String {
    let text = std::fs::read_to_string(bank()).expect("bank");
    let abs = repo().join("examples/bank").canonicalize().expect("abs");
    let text = text
        .replace(
            "weights = \"branch0.safetensors\"",
            &format!(
                "weights = \"{}/branch0.safetensors\"\n{extra}",
                abs.display()
            ),
        )
        .replace(
            "\"branch1.safetensors\"",
            &format!("\"{}/branch1.safetensors\"", abs.display()),
        )
        .replace(
            "\"router.safetensors\"",
            &format!("\"{}/router.safetensors\"", abs.display()),
        );
    let p = dir.join("bank.toml");
    std::fs::write(&p, text).expect("write bank");
    p.display().to_string()
}

#[test]
fn bank_branch_devices_apply_under_auto_and_yield_to_an_explicit_device() {
    let dir = tmp("bank");
    let b = bank_with(&dir, "device = \"cpu\"");
    let o = ok(&["router", "inspect", &b]);
    assert!(
        stderr(&o).contains("device: branch 0 on cpu (bank file)"),
        "{}",
        stderr(&o)
    );
    let o = ok(&["router", "inspect", &b, "--device", "cpu"]);
    assert!(
        stderr(&o).contains("--device cpu overrides the device(s)")
            && stderr(&o).contains("branch 0: cpu"),
        "{}",
        stderr(&o)
    );
    // A branch that names a GPU this machine lacks: an error under auto naming the branch,
    // fine with an explicit --device cpu.
    if env_json()["cuda_device_count"].as_u64().unwrap_or(0) < 8 {
        let b = bank_with(&dir, "device = \"cuda:7\"");
        let o = dyronet(&["router", "inspect", &b]);
        assert_clean_error(&o, "bank branch cuda:7");
        let e = stderr(&o);
        assert!(e.contains("branch 0: device = \"cuda:7\""), "{e}");
        assert_names_what_is_missing(&e, "bank branch cuda:7");
        let o = ok(&["router", "inspect", &b, "--device", "cpu"]);
        assert!(stderr(&o).contains("branch 0: cuda:7"), "{}", stderr(&o));
    }
    // Not a device: the bank file's error names the branch and the field.
    let b = bank_with(&dir, "device = \"gpu0\"");
    let o = dyronet(&["router", "inspect", &b]);
    assert_clean_error(&o, "bank branch gpu0");
    let e = stderr(&o);
    assert!(
        e.contains("bank.toml") && e.contains("branch 0: field `device`"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn env_reports_the_libtorch_in_use_in_text_and_json() {
    let j = env_json();
    let v = j["libtorch_version"].as_str().expect("version");
    assert!(v.starts_with("2.11.0"), "{v}");
    assert_eq!(j["dyronet_version"], env!("CARGO_PKG_VERSION"));
    let lib = PathBuf::from(j["libtorch_lib_dir"].as_str().expect("lib dir"));
    assert!(lib.join("libtorch_cpu.so").is_file(), "{}", lib.display());
    // The wheel carries libtorch_cuda.so: CUDA is compiled in.
    assert_eq!(
        j["cuda_compiled_in"],
        lib.join("libtorch_cuda.so").is_file()
    );
    assert!(j["intra_op_threads"].as_i64().expect("threads") >= 1);
    let text = stdout(&ok(&["env"]));
    assert!(
        text.contains(&format!("libtorch:            {v}")),
        "{text}"
    );
    let compiled = if j["cuda_compiled_in"] == true {
        "yes"
    } else {
        "no"
    };
    assert!(
        text.contains(&format!("CUDA compiled in:    {compiled}")),
        "{text}"
    );
    if j["cuda_available"] == false {
        let why = j["cuda_error"]
            .as_str()
            .expect("a reason when CUDA is not available");
        assert!(!why.is_empty());
        assert!(
            text.contains(&format!("CUDA available:      no ({why})")),
            "{text}"
        );
        assert_eq!(j["cuda_device_count"], 0);
        assert!(j["auto_device"]
            .as_str()
            .expect("auto")
            .starts_with("cpu (auto: CUDA not available: "));
    } else {
        assert!(text.contains("CUDA available:      yes"), "{text}");
        assert!(j["gpus"].as_array().is_some_and(|g| !g.is_empty()));
    }
}

#[test]
fn version_names_the_libtorch_without_loading_cuda() {
    let o = ok(&["--version"]);
    let t = stdout(&o);
    let mut lines = t.lines();
    assert_eq!(
        lines.next(),
        Some(format!("dyronet {}", env!("CARGO_PKG_VERSION")).as_str())
    );
    let l = lines.next().expect("libtorch line");
    assert!(l.starts_with("libtorch 2.11.0"), "{l}");
    assert!(!t.contains("CUDA") && stderr(&o).is_empty(), "{t}");
}

#[test]
fn the_binary_finds_libtorch_through_its_runpath() {
    // Without LD_LIBRARY_PATH the loader has only the binary's RUNPATH to find libtorch_cpu.so.
    let o = command()
        .args(["env", "--json"])
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("run dyronet");
    assert!(
        o.status.success(),
        "without LD_LIBRARY_PATH: {}",
        stderr(&o)
    );
    let j: Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert!(j["libtorch_version"]
        .as_str()
        .expect("v")
        .starts_with("2.11.0"));
}
