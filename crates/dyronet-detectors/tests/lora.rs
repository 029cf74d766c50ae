//! LoRA parity with loralib 0.1.2 (`lora` fixtures: single layers, the wrapped StreamYOLO-nano key
//! layout at every stored rank, the end-to-end DyRoNet LoRA checkpoint) and the invariants of the
//! adapter arithmetic. Fixture directories are discovered by their manifests
//! (`"fixture": "lora"`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dyronet_ckpt::Checkpoint;
use dyronet_data::fixtures;
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::verify::{detection_of, detections_of_rows, fixtures_of_kind, manifest_of};
use dyronet_detectors::yolox::decoded_tolerance;
use dyronet_detectors::Scale;
use dyronet_geom::matching::{compare, Detection, Rules};
use dyronet_nn::conv::{Conv2d, ConvSpec};
use dyronet_nn::load::to_tensor;
use dyronet_nn::load_checkpoint;
use dyronet_nn::lora::{build_with_lora, LoraBias, LoraSet, LoraSpec};
use dyronet_nn::seeded::Seeded;
use serde_json::Value;
use tch::{nn, Device, Kind, Tensor};

fn lora_fixtures() -> Vec<(PathBuf, Value)> {
    fixtures_of_kind(&fixtures::root(), "lora").unwrap_or_else(|e| panic!("{e}"))
}

fn read(dir: &Path, file: &str) -> Checkpoint {
    dyronet_ckpt::read(&dir.join(file)).unwrap_or_else(|e| panic!("{e}"))
}

fn get(ck: &Checkpoint, key: &str) -> Tensor {
    to_tensor(
        ck.get(key)
            .unwrap_or_else(|| panic!("fixture tensor {key} missing")),
    )
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

fn as_i64(v: &Value, k: &str) -> i64 {
    v[k].as_i64()
        .unwrap_or_else(|| panic!("manifest case field {k}"))
}

/// The manifest of the model fixture that holds `ckpt_rel` (a path relative to `dir`), and that
/// fixture's directory.
fn base_fixture(dir: &Path, ckpt_rel: &str) -> (PathBuf, Value) {
    let base_dir = dir
        .join(ckpt_rel)
        .parent()
        .expect("checkpoint directory")
        .to_path_buf();
    let (_, bm) = manifest_of(&base_dir).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(bm["family"].as_str(), Some("streamyolo"), "{ckpt_rel}");
    (base_dir, bm)
}

/// The model scale and class count a model fixture's manifest states.
fn scale_and_classes(bm: &Value) -> (Scale, i64) {
    let num = |k: &str| bm[k].as_f64().unwrap_or_else(|| panic!("manifest {k}"));
    let scale = Scale {
        depth: num("depth"),
        width: num("width"),
        depthwise: bm["depthwise"].as_bool().unwrap_or(false),
    };
    (scale, as_i64(bm, "num_classes"))
}

/// Copy named tensors into the variables of `vs` (every listed key must exist).
fn set_vars(vs: &nn::VarStore, values: &[(String, Tensor)]) {
    let vars = vs.variables();
    tch::no_grad(|| {
        for (k, t) in values {
            let mut v = vars
                .get(k)
                .unwrap_or_else(|| panic!("model has no variable {k}"))
                .shallow_clone();
            v.copy_(t);
        }
    });
}

#[test]
fn single_layers_match_loralib() {
    for (dir, m) in lora_fixtures() {
        let layers = read(&dir, m["weights_file"].as_str().expect("weights_file"));
        let tens = read(&dir, m["tensors_file"].as_str().expect("tensors_file"));
        let cases = m["cases"].as_object().expect("cases");
        assert!(cases.len() >= 6, "{}: {} cases", dir.display(), cases.len());
        for (name, c) in cases {
            let spec = ConvSpec {
                c_in: as_i64(c, "in_channels"),
                c_out: as_i64(c, "out_channels"),
                k: as_i64(c, "kernel_size"),
                stride: as_i64(c, "stride"),
                padding: as_i64(c, "padding"),
                dilation: as_i64(c, "dilation"),
                groups: as_i64(c, "groups"),
                bias: c["bias"].as_bool().expect("bias"),
            };
            assert_eq!(as_i64(c, "dilation"), 1);
            let lspec = LoraSpec {
                rank: as_i64(c, "r"),
                alpha: c["lora_alpha"].as_f64().expect("alpha"),
                ..LoraSpec::default()
            };
            let vs = nn::VarStore::new(Device::Cpu);
            let (conv, set) = build_with_lora(&lspec, || Conv2d::new(&(vs.root() / name), spec));
            assert_eq!(set.len(), 1);
            // The wrapped layer has exactly loralib's keys and shapes.
            let ours: BTreeMap<String, Vec<i64>> = vs
                .variables()
                .into_iter()
                .map(|(k, t)| (k, t.size()))
                .collect();
            let want: BTreeMap<String, Vec<i64>> = layers
                .tensors
                .iter()
                .filter(|(k, _)| k.starts_with(&format!("{name}.")))
                .map(|(k, t)| (k.clone(), t.shape.iter().map(|&d| d as i64).collect()))
                .collect();
            assert_eq!(ours, want, "{name}: key layout");
            let values: Vec<(String, Tensor)> =
                want.keys().map(|k| (k.clone(), get(&layers, k))).collect();
            set_vars(&vs, &values);
            let x = get(&tens, &format!("{name}.input"));
            let l = &set.layers[0];
            let d_delta = max_abs(&l.scaled_delta(), &get(&tens, &format!("{name}.delta")));
            let unmerged = tch::no_grad(|| conv.forward(&x));
            let d_unmerged = max_abs(&unmerged, &get(&tens, &format!("{name}.output_unmerged")));
            set.merge();
            let d_weight = max_abs(&conv.ws, &get(&tens, &format!("{name}.merged_weight")));
            let merged = tch::no_grad(|| conv.forward(&x));
            let d_merged = max_abs(&merged, &get(&tens, &format!("{name}.output_merged")));
            set.unmerge();
            let d_restore = max_abs(&conv.ws, &get(&layers, &format!("{name}.conv.weight")));
            eprintln!(
                "{name}: delta {d_delta:e}, unmerged {d_unmerged:e}, merged weight {d_weight:e}, merged {d_merged:e}, unmerge {d_restore:e}"
            );
            assert!(d_delta <= 1e-6, "{name}: delta off by {d_delta}");
            assert!(d_weight <= 1e-6, "{name}: merged weight off by {d_weight}");
            assert!(
                d_unmerged <= 1e-5,
                "{name}: unmerged output off by {d_unmerged}"
            );
            assert!(d_merged <= 1e-5, "{name}: merged output off by {d_merged}");
            assert!(d_restore <= 1e-6, "{name}: unmerge left {d_restore}");
        }
    }
}

fn key_list(v: &Value) -> BTreeMap<String, Vec<i64>> {
    v["keys"]
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| {
            (
                k["key"].as_str().expect("key").to_string(),
                k["shape"]
                    .as_array()
                    .expect("shape")
                    .iter()
                    .map(|d| d.as_i64().expect("dim"))
                    .collect(),
            )
        })
        .collect()
}

/// The StreamYOLO-nano of the base model manifest `bm`, LoRA-wrapped by `spec`.
fn streamyolo_nano(vs: &nn::VarStore, bm: &Value, spec: &LoraSpec) -> (StreamYolo, LoraSet) {
    let (scale, nc) = scale_and_classes(bm);
    build_with_lora(spec, || StreamYolo::new(&vs.root(), scale, nc))
}

#[test]
fn wrapped_streamyolo_nano_key_layout_matches_dyronet() {
    for (dir, m) in lora_fixtures() {
        let file = m["whole_model"]["file"].as_str().expect("whole_model.file");
        let j: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(file)).unwrap_or_else(|e| panic!("{file}: {e}")),
        )
        .expect("json");
        let key_rank = j["shapes_in_key_lists_are_for_rank"]
            .as_i64()
            .expect("rank");
        let ranks: Vec<i64> = j["ranks"]
            .as_array()
            .expect("ranks")
            .iter()
            .map(|r| r.as_i64().expect("rank"))
            .collect();
        assert!(ranks.contains(&key_rank));
        let all = key_list(&j["state_dict"]);
        let base = m["base_checkpoint_for_whole_model"]
            .as_str()
            .expect("base_checkpoint_for_whole_model");
        let (_, bm) = base_fixture(&dir, base);
        for rank in ranks {
            let vs = nn::VarStore::new(Device::Cpu);
            let (_model, set) = streamyolo_nano(&vs, &bm, &LoraSpec::with_rank(rank));
            assert_eq!(
                set.len() as i64,
                j["num_conv2d_wrapped"].as_i64().expect("n")
            );
            let ours: BTreeMap<String, Vec<i64>> = vs
                .variables()
                .into_iter()
                .map(|(k, t)| (k, t.size()))
                .collect();
            // The full list at the rank its shapes are for; the LoRA shapes at every rank.
            let lora_shapes: BTreeMap<String, Vec<i64>> = j["lora_shapes_by_rank"]
                [rank.to_string()]
            .as_object()
            .expect("lora shapes")
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_array()
                        .expect("shape")
                        .iter()
                        .map(|d| d.as_i64().expect("dim"))
                        .collect(),
                )
            })
            .collect();
            let mut want: BTreeMap<String, Vec<i64>> = all
                .iter()
                .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
                .map(|(k, s)| (k.clone(), lora_shapes.get(k).cloned().unwrap_or(s.clone())))
                .collect();
            if rank != key_rank {
                want.retain(|k, _| !k.contains("lora_") || lora_shapes.contains_key(k));
            }
            assert_eq!(ours, want, "rank {rank}: wrapped key layout");
            // The LoRA checkpoint holds exactly DyRoNet's keys (bias = 'all').
            let saved: Vec<String> = set
                .adapter_state(&vs, LoraBias::All)
                .into_iter()
                .map(|(k, _)| k)
                .collect();
            let mut want_saved: Vec<String> = key_list(&j["dyronet_lora_checkpoint_keys"])
                .into_keys()
                .collect();
            want_saved.sort();
            assert_eq!(saved, want_saved, "rank {rank}: LoRA checkpoint keys");
            // Renaming the plain keys reproduces loralib's moves.
            let moved = j["moved_keys"].as_object().expect("moved_keys");
            let plain = Checkpoint {
                format: dyronet_ckpt::Format::Safetensors,
                tensors: moved
                    .keys()
                    .map(|k| {
                        (
                            k.clone(),
                            dyronet_ckpt::RawTensor::from_f32(vec![0.0], vec![1]),
                        )
                    })
                    .collect(),
                meta: Default::default(),
            };
            let renamed = set.wrap_checkpoint_keys(&plain);
            for ((old, _), (new, _)) in plain.tensors.iter().zip(&renamed.tensors) {
                assert_eq!(Some(new.as_str()), moved[old].as_str(), "{old}");
            }
        }
    }
}

/// The DyRoNet procedure on the end-to-end fixture: base checkpoint, wrap (rank 1), LoRA checkpoint
/// non-strict, merge, run; and the hand-merged plain model gives the same numbers.
#[test]
fn end_to_end_lora_checkpoint_reproduces_upstream() {
    for (dir, m) in lora_fixtures() {
        let e = &m["end_to_end"];
        let rank = e["rank"].as_i64().expect("rank");
        let alpha = e["lora_alpha"].as_f64().expect("alpha");
        let base_path = e["base_checkpoint"].as_str().expect("base");
        let base = read(&dir, base_path);
        let lora_ck = read(&dir, e["lora_checkpoint"].as_str().expect("lora ckpt"));
        let expected = read(&dir, e["tensors_file"].as_str().expect("tensors"));
        // The input of the base model's fixture (a sibling of the base checkpoint).
        let (base_dir, bm) = base_fixture(&dir, base_path);
        let (scale, nc) = scale_and_classes(&bm);
        let pp = |k: &str| {
            bm["postprocess"][k]
                .as_f64()
                .unwrap_or_else(|| panic!("manifest postprocess.{k}"))
        };
        let (conf, nms) = (pp("conf_thre"), pp("nms_thre"));
        let inputs = read(
            &base_dir,
            bm["tensors_file"].as_str().expect("tensors_file"),
        );
        let x = get(&inputs, "input").to_kind(Kind::Float);

        let mut vs = nn::VarStore::new(Device::Cpu);
        let spec = LoraSpec {
            rank,
            alpha,
            ..LoraSpec::default()
        };
        let (model, set) = streamyolo_nano(&vs, &bm, &spec);
        let r1 = load_checkpoint(&mut vs, &set.wrap_checkpoint_keys(&base), false).expect("base");
        assert!(r1.unexpected.is_empty() && r1.shape_mismatch.is_empty());
        assert!(
            r1.missing.iter().all(|k| k.contains("lora_")),
            "{:?}",
            r1.missing
        );
        let r2 = load_checkpoint(&mut vs, &lora_ck, false).expect("lora");
        assert!(r2.unexpected.is_empty(), "{:?}", r2.unexpected);
        assert_eq!(
            r2.missing.len() as i64,
            e["missing_keys_on_step3"].as_i64().expect("missing")
        );
        set.merge();
        let decoded = tch::no_grad(|| model.forward_offline(&x, false).decoded);
        let want_dec = get(&expected, "e2e.decoded");
        let d = max_abs(&decoded, &want_dec);
        eprintln!("e2e decoded max abs err {d:e}");
        // The element bound 1e-3 + 1e-4·|raw| on the undecoded values, carried through decode
        // (exp makes a float32 rounding of a size logit a relative error of the box size).
        let (h, w) = (x.size()[2], x.size()[3]);
        let hw: Vec<(i64, i64)> = [8i64, 16, 32]
            .iter()
            .map(|s| ((h + s - 1) / s, (w + s - 1) / s))
            .collect();
        let tol = decoded_tolerance(&want_dec, &hw, &[8, 16, 32], 1e-3, 1e-4);
        let over = (&decoded - &want_dec)
            .abs()
            .gt_tensor(&tol)
            .sum(tch::Kind::Int64);
        assert_eq!(over.int64_value(&[]), 0, "decoded off by up to {d}");
        // A detection box is centre ± size / 2 of some anchor: bounded by the largest centre
        // tolerance plus half the largest size tolerance.
        let tmax = |c: i64| tol.narrow(2, c, 2).max().double_value(&[]);
        let box_tol = tmax(0) + tmax(2) / 2.0;
        for b in 0..2i64 {
            let want = get(&expected, &format!("e2e.detections.b{b}"));
            let rows: Vec<f32> = Vec::<f32>::try_from(decoded.get(b).flatten(0, -1)).expect("f32");
            let dets = postprocess(&rows, nc as usize, conf as f32, nms, false);
            // Matched sets: boxes within the carried bound, objectness, class confidence and
            // score within 1e-3 + 1e-4·|v|; near-ties explained by the sets' own evidence.
            let ours: Vec<Detection> = dets
                .iter()
                .map(|d| {
                    let mut m = detection_of(d, 1e-3, 1e-4);
                    m.tol.bbox = [box_tol; 4];
                    m
                })
                .collect();
            let want_rows: Vec<f32> = Vec::<f32>::try_from(want.flatten(0, -1)).expect("f32");
            let rules = Rules {
                score_threshold: Some(conf),
                nms_iou: Some(nms),
                ..Rules::default()
            };
            let r = compare(&ours, &detections_of_rows(&want_rows, 1e-3, 1e-4), &rules);
            eprintln!("image {b}: {}", r.summary());
            r.assert_ok(&format!("image {b}: detections (box bound {box_tol})"));
        }

        // Hand-merged plain model: same numbers.
        let merged = set.merged_state(&vs);
        let plain_vs = nn::VarStore::new(Device::Cpu);
        let plain = StreamYolo::new(&plain_vs.root(), scale, nc);
        let mut vars = plain_vs.variables();
        for (k, _) in &merged {
            assert!(
                vars.remove(k).is_some(),
                "merged_state has {k}, plain model not"
            );
        }
        assert!(
            vars.is_empty(),
            "plain model keys not in merged_state: {:?}",
            vars.keys()
        );
        set_vars(&plain_vs, &merged);
        let d2 = max_abs(
            &tch::no_grad(|| plain.forward_offline(&x, false).decoded),
            &decoded,
        );
        eprintln!("hand-merged plain model vs merged LoRA model: {d2:e}");
        assert!(d2 <= 1e-5);
    }
}

/// B = 0 ⇒ the wrapped model equals the plain one; unmerged = merged; the parameter count grows by
/// r·k·(in·k + out/g·k) per conv; one optimiser step with only the adapters trainable moves no
/// frozen parameter.
#[test]
fn lora_invariants() {
    // Every random value from a local generator (the global RNG is shared with parallel tests).
    let mut rng = Seeded::new(3);
    let x = rng.tensor(&[1, 6, 64, 96], Kind::Float, |r| r.uniform() * 255.0);
    // Realistic weights (a random-init network's deep activations vanish): the base checkpoint of
    // the end-to-end case.
    let (dir, m) = lora_fixtures().remove(0);
    let base_path = m["end_to_end"]["base_checkpoint"].as_str().expect("base");
    let base = read(&dir, base_path);
    let (_, bm) = base_fixture(&dir, base_path);
    let (scale, nc) = scale_and_classes(&bm);
    let mut plain_vs = nn::VarStore::new(Device::Cpu);
    let plain = StreamYolo::new(&plain_vs.root(), scale, nc);
    load_checkpoint(&mut plain_vs, &base, true).expect("base loads");
    let rank = 4;
    let mut vs = nn::VarStore::new(Device::Cpu);
    let (model, set) = streamyolo_nano(&vs, &bm, &LoraSpec::with_rank(rank));
    load_checkpoint(&mut vs, &set.wrap_checkpoint_keys(&base), false).expect("wrapped loads");
    // lora_A as loralib initialises it (kaiming_uniform(a = √5): uniform ±1/√fan_in), from the
    // local generator; lora_B stays zero.
    tch::no_grad(|| {
        for l in &set.layers {
            let s = l.a.size();
            let bound = 1.0 / (s[1] as f64).sqrt();
            let a = rng.tensor(&s, Kind::Float, |r| (2.0 * r.uniform() - 1.0) * bound);
            l.a.shallow_clone().copy_(&a);
        }
    });
    let y0 = tch::no_grad(|| plain.forward_offline(&x, false).decoded);
    let y1 = tch::no_grad(|| model.forward_offline(&x, false).decoded);
    assert_eq!(
        max_abs(&y0, &y1),
        0.0,
        "B = 0 must leave the model unchanged"
    );

    // Parameter count.
    let count = |vs: &nn::VarStore| -> i64 {
        vs.variables()
            .iter()
            .filter(|(k, _)| !k.contains("running_"))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    };
    let mut expected_growth = 0;
    for l in &set.layers {
        let w = l.weight.size();
        let (out, in_g, k) = (w[0], w[1], w[2]);
        // groups = in / (in/g); all plain convs here
        let g = 1;
        let c_in = in_g * g;
        expected_growth += rank * k * (c_in * k + out / g * k);
        assert_eq!(l.num_params(), rank * k * (c_in * k + out / g * k));
    }
    assert_eq!(count(&vs) - count(&plain_vs), expected_growth);
    assert_eq!(set.num_params(), expected_growth);

    // Give B values, then unmerged = merged.
    tch::no_grad(|| {
        for l in &set.layers {
            let b = rng.tensor(&l.b.size(), Kind::Float, |r| r.normal() * 0.05);
            l.b.shallow_clone().copy_(&b);
        }
    });
    // Compared on the raw class logits (the decoded boxes of a random model saturate).
    let logits =
        |m: &StreamYolo| tch::no_grad(|| m.forward_offline(&x, false).raw[0].cls.shallow_clone());
    let y0 = logits(&plain);
    let unmerged = logits(&model);
    set.merge();
    assert!(set.is_merged());
    let merged = logits(&model);
    let d = max_abs(&unmerged, &merged);
    let change = max_abs(&unmerged, &y0);
    eprintln!("adapters change the output by {change:e}; merged vs unmerged {d:e}");
    assert!(
        d <= 1e-6 * change.max(1.0) * 100.0,
        "merged vs unmerged: {d}"
    );
    assert!(change > 1e-2, "the adapters changed nothing");
    set.unmerge();

    // One SGD step: only adapters (and biases) move.
    let trainable = set.mark_only_lora_trainable(&vs, LoraBias::All);
    assert!(trainable
        .iter()
        .all(|k| k.contains("lora_") || k.contains("bias")));
    assert!(trainable.iter().any(|k| k.ends_with("lora_A")));
    let before: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| (k, t.detach().copy()))
        .collect();
    let params: Vec<Tensor> = vs
        .variables()
        .into_values()
        .filter(Tensor::requires_grad)
        .collect();
    let out = model.forward_offline(&x, true);
    let loss = out.decoded.square().mean(Kind::Float);
    loss.backward();
    tch::no_grad(|| {
        for p in &params {
            let g = p.grad();
            if g.defined() {
                let mut p = p.shallow_clone();
                p -= g * 1e-3;
            }
        }
    });
    let after = vs.variables();
    let mut moved = 0;
    for (k, t0) in before {
        let t1 = &after[&k];
        let changed = max_abs(&t0, t1) > 0.0;
        let frozen = !(k.contains("lora_") || k.contains("bias") || k.contains("running_"));
        if frozen {
            assert!(!changed, "frozen parameter {k} moved");
        }
        moved += i32::from(changed && k.contains("lora_"));
    }
    assert!(moved > 0, "no adapter moved");
}
