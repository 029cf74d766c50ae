//! The sAP toolkit's `<seq>.pkl` layout against the streaming fixture written by upstream's
//! pickler (numpy 1.24): reading gives exactly the content of the fixture's `results.json`, and
//! writing that content back gives the fixture's bytes.

use std::path::PathBuf;

use dyronet_ckpt::sap::{read_dir, read_sequence, write_dir, write_sequence_bytes, ArrayTypes};
use dyronet_data::fixtures;
use dyronet_data::streaming::read_results;
use dyronet_data::CocoGt;

fn case() -> PathBuf {
    fixtures::root().join("streaming_sap/case_3seq_30fps")
}

fn sequences() -> Vec<String> {
    let gt = CocoGt::read(&case().join("annotations.json")).expect("annotations");
    gt.sequences.expect("sequences")
}

#[test]
fn pickles_hold_the_results_json_content() {
    let json = read_results(&case().join("results.json")).expect("results.json");
    let seqs = sequences();
    assert_eq!(json.len(), seqs.len());
    for seq in &seqs {
        let (so, notes) =
            read_sequence(&case().join("results").join(format!("{seq}.pkl"))).expect("pkl");
        assert!(notes.is_empty(), "{notes:?}");
        let j = &json[seq];
        assert_eq!(so.timestamps, j.timestamps, "{seq}");
        assert_eq!(so.input_fidx, j.input_fidx, "{seq}");
        assert_eq!(so.results, j.results, "{seq}");
        // results.json leaves out the runtimes the pickles carry.
        assert_eq!(
            so.runtime.as_ref().map(Vec::len),
            Some(so.timestamps.len()),
            "{seq}"
        );
        so.validate(usize::MAX, seq).expect("valid");
    }
}

#[test]
fn writing_reproduces_the_upstream_bytes() {
    let (all, notes) = read_dir(&case().join("results"), &sequences()).expect("read dir");
    assert!(notes.is_empty(), "{notes:?}");
    let types = ArrayTypes::of(&all);
    assert_eq!(
        types,
        ArrayTypes {
            float32: true,
            int32: true
        }
    );
    for (seq, so) in &all {
        let file = case().join("results").join(format!("{seq}.pkl"));
        let upstream = std::fs::read(&file).expect("read");
        let ours = write_sequence_bytes(so, types);
        if ours != upstream {
            let at = ours
                .iter()
                .zip(&upstream)
                .position(|(a, b)| a != b)
                .unwrap_or(ours.len().min(upstream.len()));
            panic!(
                "{}: written bytes differ from upstream's at offset {at} (ours {} bytes, upstream {})",
                file.display(),
                ours.len(),
                upstream.len()
            );
        }
    }
    // Through the directory writer too, with a sequence that has no outputs.
    let dir = std::env::temp_dir().join(format!("dyronet-sap-fixture-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut seqs = sequences();
    seqs.push("extra_seq".into());
    let report = write_dir(&dir, &all, &seqs).expect("write dir");
    assert_eq!(report.files.len(), seqs.len());
    assert_eq!(report.empty, vec!["extra_seq".to_string()]);
    for seq in sequences() {
        assert_eq!(
            std::fs::read(dir.join(format!("{seq}.pkl"))).expect("ours"),
            std::fs::read(case().join("results").join(format!("{seq}.pkl"))).expect("upstream"),
            "{seq}"
        );
    }
    let (back, _) = read_dir(&dir, &seqs).expect("read back");
    assert_eq!(back.len(), seqs.len());
    assert!(back["extra_seq"].results.is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_directory_without_sequence_files_is_a_clear_error() {
    let e = read_dir(&case(), &sequences()).expect_err("no pkl here");
    assert!(e.to_string().contains("no <seq>.pkl"), "{e}");
    let e = read_dir(&case().join("results"), &[]).expect_err("no sequences");
    assert!(e.to_string().contains("sequences"), "{e}");
}
