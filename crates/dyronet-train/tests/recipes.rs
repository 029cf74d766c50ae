//! Every shipped recipe under `configs/train/` parses and validates.

use dyronet_train::config::TrainConfig;

#[test]
fn shipped_recipes_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).expect("configs/train") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "toml") {
            let c = TrainConfig::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert!(
                c.data.root.is_absolute() || c.data.root.starts_with(&dir),
                "{}",
                p.display()
            );
            n += 1;
        }
    }
    assert!(n >= 4, "only {n} recipes");
}

/// A recipe named by a relative path (cargo runs tests in the package directory) resolves to
/// absolute paths, so the run directory's copy works from anywhere (`--resume` elsewhere).
#[test]
fn relative_recipe_paths_become_absolute() {
    let rel = std::path::Path::new("../../configs/train/streamyolo_nano_synth.toml");
    assert!(rel.is_file(), "tests run in the package directory");
    let c = TrainConfig::read(rel).unwrap_or_else(|e| panic!("{e}"));
    assert!(c.data.root.is_absolute(), "{}", c.data.root.display());
}

#[test]
fn bad_recipes_are_refused_with_the_field_named() {
    let dir = std::env::temp_dir().join(format!("dyronet-recipe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let cases = [
        ("[model]\nfamily = \"streamyolo\"\nscale = \"nano\"\n[data]\nroot = \"x\"\ninput = [320, 500]\n", "multiples of 32"),
        ("[model]\nfamily = \"streamyolo\"\nscale = \"nano\"\nbn = \"sometimes\"\n[data]\nroot = \"x\"\ninput = [320, 512]\n", "model.bn"),
        ("[model]\nfamily = \"streamyolo\"\nscale = \"nano\"\n[data]\nroot = \"x\"\ninput = [320, 512]\n[optim]\nbatch_size = 0\n", "batch_size"),
        ("[model]\nfamily = \"streamyolo\"\nscale = \"nano\"\ncolour = 1\n[data]\nroot = \"x\"\ninput = [320, 512]\n", "colour"),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let p = dir.join(format!("{i}.toml"));
        std::fs::write(&p, text).expect("write");
        let e = TrainConfig::read(&p).expect_err("must be refused");
        assert!(e.contains(want), "case {i}: {e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
