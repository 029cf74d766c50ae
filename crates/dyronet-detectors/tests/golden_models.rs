//! Checkpoint parity with the upstream PyTorch models through the same code as `dyronet verify`:
//! every model fixture under the fixtures root whose family this crate builds is verified from its
//! `.pth` and its `.safetensors`.

use dyronet_data::fixtures;
use dyronet_detectors::verify::{manifest_of, verify, weights_files, FAMILIES};

#[test]
fn model_fixtures_match_upstream() {
    let root = fixtures::root();
    let rd = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures root {}: {e}", root.display()));
    let mut dirs: Vec<_> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    let mut fails = Vec::new();
    let mut seen = Vec::new();
    for dir in dirs {
        let Ok((_, m)) = manifest_of(&dir) else {
            continue;
        };
        let Some(family) = m["family"].as_str().filter(|f| FAMILIES.contains(f)) else {
            continue;
        };
        seen.push(family.to_string());
        let weights = weights_files(&dir, &m);
        assert!(
            !weights.is_empty(),
            "{}: the manifest names no existing weights file",
            dir.display()
        );
        for w in weights {
            let r = verify(&dir, &m, &w).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
            assert!(
                r.checks.len() > 10,
                "{}: only {} checks",
                dir.display(),
                r.checks.len()
            );
            eprintln!(
                "{}:{w}: {} checks, ok = {}",
                dir.display(),
                r.checks.len(),
                r.ok()
            );
            fails.extend(
                r.failures()
                    .into_iter()
                    .map(|f| format!("{}: {f}", dir.display())),
            );
        }
    }
    for fam in FAMILIES {
        assert!(
            seen.iter().any(|s| s == fam),
            "no {fam} fixture under {}",
            root.display()
        );
    }
    assert!(fails.is_empty(), "failures:\n{}", fails.join("\n"));
}
