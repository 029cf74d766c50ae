//! Locating the golden fixtures: `DYRONET_FIXTURES` if set, else `../shared/fixtures` next to the
//! repository root. Golden tests discover cases by their manifests under this root.

use std::path::{Path, PathBuf};

/// The fixtures root. It is not checked for existence: a test that needs a fixture fails and says
/// which path it looked at.
pub fn root() -> PathBuf {
    if let Some(p) = std::env::var_os("DYRONET_FIXTURES") {
        return PathBuf::from(p);
    }
    // crates/dyronet-data -> repository root -> ../shared/fixtures
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures")
}

/// Every sub-directory of `root()/kind` that contains `manifest` (e.g. `expected.json`), sorted.
/// Errors (with the path) when the kind directory is missing or holds no case.
pub fn cases(kind: &str, manifest: &str) -> Result<Vec<PathBuf>, String> {
    entries(
        kind,
        |p| p.join(manifest).is_file(),
        &format!("no case with {manifest}"),
    )
}

/// Every `*.json` file directly in `root()/kind`, sorted. Errors when there is none.
pub fn json_files(kind: &str) -> Result<Vec<PathBuf>, String> {
    entries(
        kind,
        |p| p.is_file() && p.extension().is_some_and(|x| x == "json"),
        "no *.json file",
    )
}

/// The sorted entries of `root()/kind` that `keep` accepts; an error when none is found.
fn entries(kind: &str, keep: impl Fn(&Path) -> bool, none: &str) -> Result<Vec<PathBuf>, String> {
    let dir = root().join(kind);
    let rd = std::fs::read_dir(&dir).map_err(|e| {
        format!(
            "fixture directory {} is missing ({e}); set DYRONET_FIXTURES",
            dir.display()
        )
    })?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| keep(p))
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(format!("{none} under {}", dir.display()));
    }
    Ok(out)
}
