//! scripts/setup-libtorch.sh: `--cuda-requirements` names exactly the CUDA packages the installed
//! torch wheel pins in its METADATA (read here on its own) without the Python-only ones, and
//! `--use-existing` writes env.sh for an existing installation without installing anything.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The torch package directory of the libtorch in use (`LIBTORCH`, from env.sh).
fn libtorch() -> PathBuf {
    let t = std::env::var("LIBTORCH").expect("LIBTORCH is unset: source .venv-torch/env.sh first");
    PathBuf::from(t)
}

/// The venv holding `torch` (`<venv>/lib/pythonX.Y/site-packages/torch`).
fn venv_of(torch: &Path) -> PathBuf {
    torch
        .ancestors()
        .nth(4)
        .expect("LIBTORCH is not inside a venv's site-packages")
        .to_path_buf()
}

fn setup(args: &[&str], venv: &Path) -> std::process::Output {
    Command::new("bash")
        .arg(repo().join("scripts/setup-libtorch.sh"))
        .args(args)
        .env("DYRONET_TORCH_VENV", venv)
        .env_remove("DYRONET_EXISTING_TORCH")
        .output()
        .expect("run bash")
}

#[test]
fn cuda_requirements_are_the_wheels_own_pins_without_python_only_packages() {
    let torch = libtorch();
    let site = torch.parent().expect("site-packages");
    let dist = std::fs::read_dir(site)
        .expect("site-packages")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("torch-") && n.ends_with(".dist-info"))
        })
        .expect("torch-*.dist-info beside the torch package");
    let meta = std::fs::read_to_string(dist.join("METADATA")).expect("METADATA");
    // Independent reading: every Linux Requires-Dist without an extra, whose name is
    // cuda-toolkit or nvidia-*.
    let mut want: Vec<String> = meta
        .lines()
        .filter_map(|l| l.strip_prefix("Requires-Dist: "))
        .filter(|r| !r.contains("extra =="))
        .filter_map(|r| {
            let (spec, marker) = r.split_once(';').unwrap_or((r, ""));
            let linux = marker.trim().is_empty() || marker.contains("platform_system == \"Linux\"");
            let spec = spec.trim();
            let named = spec.starts_with("cuda-toolkit") || spec.starts_with("nvidia-");
            (linux && named).then(|| spec.to_string())
        })
        .collect();
    want.sort();
    assert!(
        want.iter().any(|r| r.starts_with("nvidia-cudnn")) && want.len() >= 4,
        "the wheel's METADATA should pin cuDNN and the other CUDA libraries: {want:?}"
    );
    let o = setup(&["--cuda-requirements"], &venv_of(&torch));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut got: Vec<String> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(str::to_string)
        .collect();
    got.sort();
    assert_eq!(got, want);
    assert!(meta.contains("triton") && meta.contains("cuda-bindings"));
    assert!(!got
        .iter()
        .any(|r| r.starts_with("triton") || r.starts_with("cuda-bindings")));
}

#[test]
fn use_existing_writes_env_sh_for_that_installation_and_refuses_a_wrong_directory() {
    let torch = libtorch();
    let dir = std::env::temp_dir().join(format!("dyronet-setup-existing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = setup(&["--use-existing", torch.to_str().expect("utf-8")], &dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let env = std::fs::read_to_string(dir.join("env.sh")).expect("env.sh");
    let canon = torch.canonicalize().expect("canonical");
    assert!(
        env.contains(&format!("export LIBTORCH=\"{}\"", canon.display())),
        "{env}"
    );
    assert!(env.contains(&format!("{}/lib", canon.display())), "{env}");
    // Nothing was installed: no venv, only env.sh.
    assert!(!dir.join("bin").exists());
    let bad = setup(&["--use-existing", dir.to_str().expect("utf-8")], &dir);
    assert!(!bad.status.success());
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(e.contains("libtorch_cpu.so missing"), "{e}");
    let both = setup(
        &["--use-existing", torch.to_str().expect("utf-8"), "--cuda"],
        &dir,
    );
    assert!(!both.status.success());
    let _ = std::fs::remove_dir_all(&dir);
}
