//! `dyronet analyze state-table`: a per-motion-state branch table (the `state-table:FILE.json`
//! strategy) derived from a decision table, e.g. the streaming oracle's on a training world.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use dyronet_data::CocoGt;
use dyronet_stream::{image_states, LatencyProfile, StateTable};
use serde_json::{json, Value};

use crate::report::write_json;

pub const HELP: &str = "\
Per state of the image field --field (the synthetic world's per-image \"motion_state\": stop,
straight, turning), the branch that the decision table chose on most of that state's images; a
tie goes to the faster branch (the lower mean runtime in --profile, then the earlier name). Every
decided image must be in --annotations and carry the field: a decision table and annotations of
different worlds are refused.

The decision table is the `table:FILE.json` format ({\"<image_id>\": \"BRANCH\", ...}; a \"default\"
entry is not a decision and is left out), as `stream run --strategy streaming-oracle --save-table`
writes it. Derive the table on a training world only: the streaming oracle looks at the ground
truth, and a table derived on the world it is scored on is no longer a policy.

Writes OUT (the `state-table:FILE.json` format: {\"field\", \"branches\": {STATE: BRANCH},
\"default\" (with --default), \"counts\": {STATE: {BRANCH: N}}, \"derived_from\"}) and prints the
counts and the chosen branch per state. Replay it with `--strategy state-table:OUT` (`stream run`,
`stream simulate`) or `dyronet demo --extra-strategy LABEL=state-table:OUT`.

Example:
  dyronet stream run --bank bank.toml --root train_world --split train --strategy streaming-oracle \\
      --profile edge.json --save-table oracle_train.json --out oracle_results.json
  dyronet analyze state-table --decisions oracle_train.json \\
      --annotations train_world/Argoverse-HD/annotations/train.json --profile edge.json \\
      --out state_table.json";

#[derive(Debug, Args)]
pub struct StateTableArgs {
    /// The decisions: {"<image_id>": "BRANCH", ...} (`--save-table` of the streaming oracle).
    #[arg(long, value_name = "DECISIONS.json")]
    pub decisions: PathBuf,
    /// The annotations of the world the decisions were made on (its per-image --field).
    #[arg(long, value_name = "ANNOTATIONS.json")]
    pub annotations: PathBuf,
    /// The latency profile the decisions were made under: ties go to the branch with the lower
    /// mean runtime. Its branches must include every decided branch.
    #[arg(long, value_name = "PROFILE.json")]
    pub profile: PathBuf,
    /// The image field that names the state.
    #[arg(long, default_value = dyronet_stream::MOTION_STATE_FIELD, value_name = "FIELD")]
    pub field: String,
    /// The branch of images without a listed state (none: such an image is an error when the
    /// table is replayed).
    #[arg(long, value_name = "BRANCH")]
    pub default: Option<String>,
    /// Where to write the table.
    #[arg(long, value_name = "OUT.json")]
    pub out: PathBuf,
}

/// The decisions of a `table:FILE.json` file, image id → branch name (the "default" entry left out).
pub fn read_decisions(path: &std::path::Path) -> anyhow::Result<BTreeMap<i64, String>> {
    let v: Value = dyronet_data::json::read(path)?;
    let m = v.as_object().with_context(|| {
        format!(
            "{}: expected an object {{\"<image_id>\": \"BRANCH\"}}",
            path.display()
        )
    })?;
    let mut out = BTreeMap::new();
    for (k, b) in m {
        if k == "default" {
            continue;
        }
        let id: i64 = k
            .parse()
            .with_context(|| format!("{}: key \"{k}\" is not an image id", path.display()))?;
        let b = b.as_str().with_context(|| {
            format!(
                "{}: \"{k}\": the value must be a branch name",
                path.display()
            )
        })?;
        out.insert(id, b.to_string());
    }
    Ok(out)
}

pub fn run(a: &StateTableArgs) -> anyhow::Result<()> {
    let decisions = read_decisions(&a.decisions)?;
    let gt = CocoGt::read(&a.annotations)?;
    let states = image_states(&gt, &a.field);
    let profile = LatencyProfile::read(&a.profile)?;
    // Fastest first: mean runtime under the profile, then name.
    let mut speed: Vec<(f64, String)> = profile
        .branches
        .keys()
        .map(|n| Ok((profile.branch_model(n, None, 0)?.mean_s(), n.clone())))
        .collect::<anyhow::Result<_>>()?;
    speed.sort_by(|x, y| x.0.total_cmp(&y.0).then_with(|| x.1.cmp(&y.1)));
    let faster_first: Vec<String> = speed.iter().map(|(_, n)| n.clone()).collect();
    let mut t =
        StateTable::derive(&a.field, &decisions, &states, &faster_first).with_context(|| {
            format!(
                "{} against {}",
                a.decisions.display(),
                a.annotations.display()
            )
        })?;
    if let Some(d) = &a.default {
        anyhow::ensure!(
            faster_first.contains(d),
            "--default {d}: no such branch in {} ({})",
            a.profile.display(),
            faster_first.join(", ")
        );
        t.default = Some(d.clone());
    }
    t.derived_from = Some(json!({
        "decisions": a.decisions.display().to_string(),
        "annotations": a.annotations.display().to_string(),
        "profile": a.profile.display().to_string(),
        "rule": "per state the majority branch of the decisions; ties to the faster branch (lower mean runtime in the profile)",
        "faster_first": faster_first,
    }));
    println!(
        "{} decisions on {} images; per {} (branches fastest first: {}):",
        decisions.len(),
        gt.images.len(),
        a.field,
        faster_first.join(", ")
    );
    for (s, c) in &t.counts {
        let n: usize = c.values().sum();
        let per: Vec<String> = faster_first
            .iter()
            .map(|b| {
                let k = c.get(b).copied().unwrap_or(0);
                format!("{b} {k} ({:.0} %)", 100.0 * k as f64 / n.max(1) as f64)
            })
            .collect();
        println!(
            "  {s:<10} {n:>5} frames: {} -> {}",
            per.join(", "),
            t.branches[s]
        );
    }
    if let Some(d) = &t.default {
        println!("  default    -> {d}");
    }
    write_json(&a.out, &t.to_json())?;
    println!("replay with --strategy state-table:{}", a.out.display());
    Ok(())
}
