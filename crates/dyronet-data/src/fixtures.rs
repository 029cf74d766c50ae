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

/// The frame rate of a nuScenes fixture's exported frames (`expected/*_frames.json` entries with
/// `scene_name` and `sample_data_timestamp` in µs): one over the mean interval within scenes,
/// rounded to the whole rate it must be within 3 % of (nuScenes-H 12 Hz, keyframes 2 Hz). Tests
/// compare the converter's `fps` with it, computed here from the fixture, not by the converter.
pub fn export_frame_rate<'a>(
    frames: impl IntoIterator<Item = &'a serde_json::Value>,
) -> Result<f64, String> {
    let mut by_scene: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    for f in frames {
        let scene = f["scene_name"]
            .as_str()
            .ok_or("a frame without scene_name")?;
        let t = f["sample_data_timestamp"]
            .as_f64()
            .ok_or("a frame without sample_data_timestamp")?;
        by_scene.entry(scene).or_default().push(t);
    }
    let gaps: Vec<f64> = by_scene
        .values_mut()
        .flat_map(|t| {
            t.sort_by(f64::total_cmp);
            t.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>()
        })
        .collect();
    if gaps.is_empty() {
        return Err("no scene has two frames".into());
    }
    let hz = 1e6 * gaps.len() as f64 / gaps.iter().sum::<f64>();
    let whole = hz.round();
    if whole > 0.0 && (hz - whole).abs() <= 0.03 * whole {
        Ok(whole)
    } else {
        Err(format!("the frames are {hz} Hz, not a whole rate"))
    }
}
