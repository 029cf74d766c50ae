//! Parity with the upstream DyRoNet `SpeedDetector` and its E² supervision (`router` fixtures):
//! every case of every router fixture directory (found by its manifest, `"fixture": "router"`),
//! K = 2 and 3, both resize variants: resized input, features, logits, softmax, argmax and the
//! batch-level choices; the E² sets: time weighting, targets, one-hot and both KL variants.

use std::path::{Path, PathBuf};

use dyronet_ckpt::Checkpoint;
use dyronet_data::fixtures;
use dyronet_data::samples::SplitMix64;
use dyronet_detectors::verify::fixtures_of_kind;
use dyronet_geom::matching::argmax_agreement;
use dyronet_nn::load::to_tensor;
use dyronet_router::e2::{self, KlVariant};
use dyronet_router::router::{upstream_router_input, UpstreamInput};
use dyronet_router::{BatchRule, RouterConfig, RouterInput, SpeedRouter};
use serde_json::Value;
use tch::{nn, Device, Kind, Tensor};

/// One intra-op thread: the tests run in parallel on a small shared machine, where libtorch's
/// default thread pool oversubscribes the cores (10× slower).
fn one_thread() {
    tch::set_num_threads(1);
}

fn router_fixtures() -> Vec<(PathBuf, Value)> {
    fixtures_of_kind(&fixtures::root(), "router").unwrap_or_else(|e| panic!("{e}"))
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

fn float(ck: &Checkpoint, key: &str) -> Tensor {
    get(ck, key).to_kind(Kind::Float)
}

/// max |a − b| ≤ tol · max(1, max |b|).
fn assert_close(what: &str, a: &Tensor, b: &Tensor, tol: f64) {
    assert_eq!(a.size(), b.size(), "{what}: shape");
    let scale = b.abs().max().double_value(&[]).max(1.0);
    let d = (a - b).abs().max().double_value(&[]);
    assert!(d <= tol * scale, "{what}: max abs diff {d} (scale {scale})");
}

fn f64s(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).contiguous().view(-1)).expect("f64")
}

fn ints(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(t.to_kind(Kind::Int64).view(-1)).expect("ints")
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array, got {v}"))
        .iter()
        .map(|x| x.as_u64().expect("index") as usize)
        .collect()
}

/// A router with the fixture weights of `file`.
fn router(dir: &Path, file: &str, k: i64, antialias: bool) -> SpeedRouter {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let r = SpeedRouter::new(
        &vs.root(),
        RouterConfig {
            k,
            input: RouterInput::Diff,
            antialias,
        },
    );
    dyronet_nn::load_checkpoint(&mut vs, &read(dir, file), true)
        .unwrap_or_else(|e| panic!("{file}: {e}"));
    // The router holds handles of the loaded tensors; the store may go.
    r
}

/// The upstream input of a case, packed as `manifest.cases.<case>.call` describes.
fn case_input(case: &str, t: &Tensor, t1: &Tensor) -> Tensor {
    let base = case.strip_prefix("fullres_").unwrap_or(case);
    let cat =
        |v: &[&Tensor]| Tensor::cat(&v.iter().map(|x| x.shallow_clone()).collect::<Vec<_>>(), 1);
    let r = match base {
        "tensor6" => upstream_router_input(UpstreamInput::Tensor(&cat(&[t, t1]))),
        "tensor3" => upstream_router_input(UpstreamInput::Tensor(t)),
        "tuple_train" => {
            upstream_router_input(UpstreamInput::Tuple(&cat(&[t, t1]), &cat(&[t1, t, t])))
        }
        "tuple_eval" => upstream_router_input(UpstreamInput::Tuple(t, &cat(&[t1, t, t]))),
        other => {
            panic!("router fixture case {case:?} ({other}): input packing unknown to this test")
        }
    };
    r.unwrap_or_else(|e| panic!("{case}: {e}"))
}

#[test]
fn router_matches_upstream_on_every_case() {
    one_thread();
    for (dir, m) in router_fixtures() {
        let tens = read(&dir, m["tensors_file"].as_str().expect("tensors_file"));
        let weights = m["weights"]["files"].as_object().expect("weights.files");
        assert!(!weights.is_empty(), "{}: no weights", dir.display());
        let (t, t1) = (float(&tens, "frames.t"), float(&tens, "frames.t-1"));
        let (ft, ft1) = (
            float(&tens, "fullres.frame_t"),
            float(&tens, "fullres.frame_t-1"),
        );
        // The stored difference is exact.
        assert!((&t - &t1).equal(&float(&tens, "diff.t_minus_t-1")));
        let cases = m["results"].as_object().expect("results");
        assert!(cases.len() >= 6, "{}: {} cases", dir.display(), cases.len());
        let mut checked = 0;
        for (case, per) in cases {
            let (cur, prev) = if case.starts_with("fullres_") {
                (&ft, &ft1)
            } else {
                (&t, &t1)
            };
            let input = case_input(case, cur, prev);
            for (variant, expect) in per.as_object().expect("case results") {
                // `antialias_false.k2`
                let (aa, kname) = variant.split_once('.').expect("variant name");
                let antialias = match aa {
                    "antialias_false" => false,
                    "antialias_true" => true,
                    _ => panic!("variant {variant}"),
                };
                let k: i64 = kname.trim_start_matches('k').parse().expect("K");
                let file = weights[kname].as_str().expect("weights file");
                let r = router(&dir, file, k, antialias);
                let o = tch::no_grad(|| r.forward(&input));
                let what = format!("{}: {case}.{variant}", dir.display());
                // The tensors the fixture stores for this case (features of the tuple_train
                // case are bit-identical to tensor6's and stored once).
                let feat_case = if case == "tuple_train" {
                    "tensor6"
                } else {
                    case
                };
                let p = format!("{feat_case}.{aa}");
                if tens.get(&format!("{p}.resized")).is_some() {
                    assert_close(
                        &format!("{what} resized"),
                        &o.resized,
                        &float(&tens, &format!("{p}.resized")),
                        1e-6,
                    );
                }
                // One features tensor per case: the K = 2 router's extractor (the K = 3 router
                // has other conv weights; its features are covered by its logits).
                if k == 2 && tens.get(&format!("{p}.features")).is_some() {
                    assert_close(
                        &format!("{what} features"),
                        &o.features,
                        &float(&tens, &format!("{p}.features")),
                        1e-5,
                    );
                } else if k == 2 && case == "tensor3" {
                    // ΔI = 0: every feature of channel c is the conv bias b_c.
                    let bias = float(&read(&dir, file), "speed_detector.extractor.0.bias");
                    let want = bias
                        .view([1, 8, 1])
                        .expand([2, 8, 576], false)
                        .reshape([2, 4608]);
                    assert_close(&format!("{what} features"), &o.features, &want, 1e-6);
                }
                let q = format!("{case}.{variant}");
                assert_close(
                    &format!("{what} logits"),
                    &o.logits,
                    &float(&tens, &format!("{q}.logits")),
                    1e-5,
                );
                // Softmax moves no probability by more than the largest logit difference, so
                // the logits' bound carries over (1e-6 was tighter than that; this CPU's float32
                // rounding reached 1.2e-6).
                assert_close(
                    &format!("{what} softmax"),
                    &o.probs,
                    &float(&tens, &format!("{q}.softmax")),
                    1e-5,
                );
                let am: Vec<usize> = ints(&get(&tens, &format!("{q}.argmax")))
                    .into_iter()
                    .map(|x| x as usize)
                    .collect();
                assert_eq!(am, usizes(&expect["argmax"]), "{what}: fixture argmax");
                // The argmax of logits within 1e-5 is the fixture's unless two logits are
                // near-tied; then the batch rules below may pick either and are not compared.
                let want_logits = float(&tens, &format!("{q}.logits"));
                let ltol = 1e-5 * want_logits.abs().max().double_value(&[]).max(1.0);
                let tied =
                    argmax_agreement(&f64s(&o.logits), &f64s(&want_logits), k as usize, ltol)
                        .unwrap_or_else(|e| panic!("{what} argmax: {e}"));
                if tied == 0 {
                    assert_eq!(o.argmax(), am, "{what} argmax");
                } else {
                    eprintln!("{what}: {tied} near-tied rows, batch rules not compared");
                }
                let mut rng = SplitMix64::new(0);
                for (rule, key) in [
                    (BatchRule::Max, "batch_branch_max"),
                    (BatchRule::Min, "batch_branch_min"),
                    (BatchRule::Most, "batch_branch_most"),
                ] {
                    let want = expect[key]
                        .as_u64()
                        .unwrap_or_else(|| panic!("{what}: {key}"))
                        as usize;
                    let got = rule.apply(&o.argmax(), k as usize, &mut rng);
                    assert!(
                        tied > 0 || got.iter().all(|&g| g == want),
                        "{what} {key}: {got:?} vs {want}"
                    );
                }
                // The project's own path (true ΔI from frames t and t−1) equals upstream's
                // 6-channel path.
                if case.ends_with("tensor6") {
                    let own = tch::no_grad(|| r.forward(&r.input(cur, prev)));
                    assert!(
                        own.logits.equal(&o.logits),
                        "{what}: paper input vs tensor6"
                    );
                    // The dispatcher's form (resize each frame, difference at 100×100) equals
                    // upstream's up to rounding and routes identically.
                    let fast = tch::no_grad(|| r.forward_frames(&r.resize(cur), &r.resize(prev)));
                    assert_close(
                        &format!("{what} logits (resize first)"),
                        &fast.logits,
                        &float(&tens, &format!("{q}.logits")),
                        1e-4,
                    );
                    let ftol = 1e-4 * want_logits.abs().max().double_value(&[]).max(1.0);
                    if let Err(e) =
                        argmax_agreement(&f64s(&fast.logits), &f64s(&want_logits), k as usize, ftol)
                    {
                        panic!("{what} argmax (resize first): {e}");
                    }
                }
                checked += 1;
            }
        }
        assert!(
            checked >= 24,
            "{}: only {checked} case variants",
            dir.display()
        );
    }
}

fn matrix(t: &Tensor) -> Vec<Vec<f32>> {
    let s = t.size();
    let v = Vec::<f32>::try_from(t.to_kind(Kind::Float).view(-1)).expect("floats");
    v.chunks(s[1] as usize).map(<[f32]>::to_vec).collect()
}

#[test]
fn e2_targets_and_both_kl_variants_match_upstream() {
    one_thread();
    for (dir, m) in router_fixtures() {
        let tens = read(&dir, m["tensors_file"].as_str().expect("tensors_file"));
        let sets = m["e2"]["sets"].as_object().expect("e2.sets");
        assert!(!sets.is_empty(), "{}: no E² sets", dir.display());
        for (name, s) in sets {
            let what = format!("{}: e2.{name}", dir.display());
            let key = |x: &str| format!("e2.{name}.{x}");
            let loss = matrix(&float(&tens, &key("loss_matrix")));
            let time = matrix(&float(&tens, &key("time_matrix")));
            // Upstream uses the plain softmax over seconds: τ = 1 s.
            let t = e2::targets(&loss, &time, 1.0).unwrap_or_else(|e| panic!("{what}: {e}"));
            let want_w = float(&tens, &key("weighted"));
            let got_w = Tensor::from_slice(&t.weighted.concat()).view(want_w.size().as_slice());
            assert_close(&format!("{what} weighted"), &got_w, &want_w, 1e-6);
            let idx: Vec<usize> = ints(&get(&tens, &key("target_index")))
                .into_iter()
                .map(|x| x as usize)
                .collect();
            assert_eq!(t.index, idx, "{what} target_index");
            assert_eq!(
                t.index,
                usizes(&s["target_index"]),
                "{what} manifest target_index"
            );
            assert!(
                t.one_hot().equal(&float(&tens, &key("one_hot"))),
                "{what} one_hot"
            );
            // The fixture stores probabilities; log p are logits with softmax(log p) = p.
            let logits = float(&tens, &key("probs")).log();
            for (kl, k) in [
                (KlVariant::Paper, "kl_intended"),
                (KlVariant::UpstreamProbabilities, "kl_upstream"),
            ] {
                let got = e2::loss(&logits, &t.index, kl)
                    .unwrap_or_else(|e| panic!("{what}: {e}"))
                    .double_value(&[]);
                let want = float(&tens, &key(k)).double_value(&[]);
                assert!(
                    (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                    "{what} {k}: {got} vs {want}"
                );
                let mv = s[k]
                    .as_f64()
                    .unwrap_or_else(|| panic!("{what}: manifest {k}"));
                assert!(
                    (got - mv).abs() <= 1e-6 * mv.abs().max(1.0),
                    "{what} manifest {k}"
                );
            }
        }
    }
}

#[test]
fn e2_loss_is_differentiable_in_the_logits() {
    one_thread();
    let logits = Tensor::from_slice(&[0.2f32, -0.1, 0.5, 1.0, 0.0, -1.0])
        .view([2, 3])
        .set_requires_grad(true);
    let l = e2::loss(&logits, &[2, 0], KlVariant::Paper).expect("loss");
    l.backward();
    // d/dz of −log softmax(z)_c = softmax(z) − onehot(c), averaged over B = 2.
    let p = logits.detach().softmax(1, Kind::Float);
    let y = Tensor::from_slice(&[0i64, 0, 1, 1, 0, 0])
        .view([2, 3])
        .to_kind(Kind::Float);
    assert_close("grad", &logits.grad(), &((p - y) / 2.0), 1e-6);
}
