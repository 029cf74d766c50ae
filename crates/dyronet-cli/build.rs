//! Give the `dyronet` binary a RUNPATH naming the libtorch it was linked against (and the NVIDIA
//! library directories of the same Python environment, as `scripts/setup-libtorch.sh` finds them),
//! so it starts without `LD_LIBRARY_PATH` while those libraries stay in place. RUNPATH (not the
//! older RPATH) is searched after `LD_LIBRARY_PATH`, so a machine that sets the path (a GPU
//! server with its own PyTorch) still wins.

use std::path::{Path, PathBuf};

fn has_shared_libs(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|rd| {
        rd.flatten()
            .any(|e| e.file_name().to_string_lossy().contains(".so"))
    })
}

/// `<site-packages>/nvidia/*/lib` (and deeper `lib` folders) holding shared libraries.
fn nvidia_lib_dirs(site: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![site.join("nvidia")];
    while let Some(d) = todo.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        let mut subdirs: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        subdirs.sort();
        for p in subdirs {
            if p.file_name().is_some_and(|n| n == "lib") && has_shared_libs(&p) {
                out.push(p);
            } else if out.len() < 64 {
                todo.push(p);
            }
        }
    }
    out.sort();
    out
}

fn main() {
    for v in [
        "LIBTORCH",
        "LIBTORCH_LIB",
        "LD_LIBRARY_PATH",
        "DYRONET_NO_RPATH",
    ] {
        println!("cargo:rerun-if-env-changed={v}");
    }
    if std::env::var_os("DYRONET_NO_RPATH").is_some() {
        return;
    }
    let Some(torch) = std::env::var_os("LIBTORCH_LIB").or_else(|| std::env::var_os("LIBTORCH"))
    else {
        return;
    };
    let torch = PathBuf::from(torch);
    let lib = torch.join("lib");
    if !lib.join("libtorch_cpu.so").is_file() {
        return;
    }
    let mut dirs = vec![lib];
    // A PyTorch wheel: torch/ sits in site-packages beside nvidia/.
    if let Some(site) = torch.parent() {
        dirs.extend(nvidia_lib_dirs(site));
        // LD_LIBRARY_PATH entries inside the same environment (what env.sh exports).
        if let Some(p) = std::env::var_os("LD_LIBRARY_PATH") {
            for d in std::env::split_paths(&p) {
                if d.starts_with(site) && d.is_dir() && !dirs.contains(&d) {
                    dirs.push(d);
                }
            }
        }
    }
    let joined: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    // The RUNPATH flavour explicitly (some linkers default to RPATH).
    println!("cargo:rustc-link-arg-bins=-Wl,--enable-new-dtags");
    println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{}", joined.join(":"));
}
