//! The Rust models reproduce the upstream state_dict key/shape lists exactly
//! (`state_dict_keys/<family>_<scale>.keys.json`, discovered by file). DAMO-StreamNet lists hold
//! the distillation teacher too (`backbone_t.*`, `head_t.*`, never part of the student model): the
//! student part is compared exactly, and the teacher part against our StreamYOLO built at the
//! teacher's scale, renamed as `damo::split_teacher` renames it.

use std::collections::BTreeMap;

use dyronet_data::fixtures;
use dyronet_detectors::damo::{is_teacher_key, DamoConfig, DamoStreamNet};
use dyronet_detectors::longshort::{LongShortConfig, LongShortNet};
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::yolox::Yolox;
use dyronet_detectors::Scale;
use serde_json::Value;
use tch::{nn, Device};

fn model_keys(
    family: &str,
    scale_name: &str,
    s: Scale,
    nc: i64,
) -> Option<BTreeMap<String, Vec<i64>>> {
    let vs = nn::VarStore::new(Device::Cpu);
    match family {
        "yolox" => drop(Yolox::new(&vs.root(), s, nc)),
        "streamyolo" => drop(StreamYolo::new(&vs.root(), s, nc)),
        "longshortnet" => drop(LongShortNet::new(
            &vs.root(),
            s,
            nc,
            LongShortConfig::preset(scale_name)?,
        )),
        "damo" => {
            let (preset_scale, cfg) = DamoConfig::preset(scale_name)?;
            assert_eq!(
                preset_scale, s,
                "damo {scale_name}: preset scale vs key list"
            );
            drop(DamoStreamNet::new(&vs.root(), s, nc, cfg))
        }
        "damo_teacher" => drop(StreamYolo::new(&vs.root(), s, nc)),
        _ => return None,
    }
    Some(
        vs.variables()
            .into_iter()
            .map(|(k, t)| (k, t.size()))
            .collect(),
    )
}

#[test]
fn key_layouts_match_upstream() {
    let files = fixtures::json_files("state_dict_keys").unwrap_or_else(|e| panic!("{e}"));
    let mut checked = 0;
    for f in &files {
        let d: Value =
            serde_json::from_str(&std::fs::read_to_string(f).expect("read")).expect("json");
        let family = d["family"].as_str().expect("family");
        let scale_name = d["scale"].as_str().expect("scale");
        let s = Scale::new(
            d["depth"].as_f64().expect("depth"),
            d["width"].as_f64().expect("width"),
        );
        let Some(ours) = model_keys(
            family,
            scale_name,
            s,
            d["num_classes"].as_i64().expect("classes"),
        ) else {
            eprintln!("skipping {} (family {family} not built yet)", f.display());
            continue;
        };
        let all: BTreeMap<String, Vec<i64>> = d["keys"]
            .as_array()
            .expect("keys")
            .iter()
            .filter(|k| {
                !k["key"]
                    .as_str()
                    .expect("key")
                    .ends_with("num_batches_tracked")
            })
            .map(|k| {
                (
                    k["key"].as_str().expect("key").to_string(),
                    k["shape"]
                        .as_array()
                        .expect("shape")
                        .iter()
                        .map(|x| x.as_i64().expect("dim"))
                        .collect(),
                )
            })
            .collect();
        let (want, teacher): (BTreeMap<_, _>, BTreeMap<_, _>) =
            all.into_iter().partition(|(k, _)| !is_teacher_key(k));
        if family == "damo" {
            // The teacher is StreamYOLO-L (8 classes) under backbone_t / head_t.
            assert!(!teacher.is_empty(), "{}: no teacher keys", f.display());
            let renamed: BTreeMap<String, Vec<i64>> = teacher
                .into_iter()
                .map(|(k, v)| {
                    let k = k
                        .strip_prefix("backbone_t.")
                        .map(|r| format!("backbone.{r}"))
                        .or_else(|| k.strip_prefix("head_t.").map(|r| format!("head.{r}")))
                        .unwrap_or(k);
                    (k, v)
                })
                .collect();
            let ours_t = model_keys("damo_teacher", "l", Scale::L, 8).expect("teacher");
            assert_eq!(ours_t, renamed, "{}: teacher keys", f.display());
        } else {
            assert!(
                teacher.is_empty(),
                "{}: teacher keys in a {family} list",
                f.display()
            );
        }
        let missing: Vec<&String> = want.keys().filter(|k| !ours.contains_key(*k)).collect();
        let extra: Vec<&String> = ours.keys().filter(|k| !want.contains_key(*k)).collect();
        let shape: Vec<String> = want
            .iter()
            .filter_map(|(k, w)| {
                ours.get(k)
                    .filter(|o| *o != w)
                    .map(|o| format!("{k}: ours {o:?} vs {w:?}"))
            })
            .collect();
        assert!(
            missing.is_empty() && extra.is_empty() && shape.is_empty(),
            "{}: missing {missing:?}\nextra {extra:?}\nshape {shape:?}",
            f.display()
        );
        let params: i64 = ours.values().map(|s| s.iter().product::<i64>()).sum();
        eprintln!(
            "{}: {} keys match ({params} float elements)",
            f.display(),
            ours.len()
        );
        checked += 1;
    }
    assert!(checked >= 12, "only {checked} key lists checked");
}
