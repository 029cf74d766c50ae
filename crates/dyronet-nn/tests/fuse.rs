//! The inference form of the building blocks ([`dyronet_nn::precision::Fuse`]) on small hand-made
//! modules with random weights and non-trivial BatchNorm statistics, from a generator local to
//! each test (libtorch's global RNG is shared by the parallel test threads).
//!
//! * BaseConv: BN folded into the conv = conv → BN → SiLU in eval mode; the VarStore untouched;
//!   training a folded block panics;
//! * a LoRA-wrapped conv with a non-zero adapter: folded = unmerged forward (LoRA merged);
//! * RepConv through `Fuse` = the two-branch block;
//! * bf16: the folded block in bfloat16 stays within bf16 rounding of float32 (where the CPU has
//!   bf16 instructions; otherwise skipped with the reason printed).

use dyronet_nn::blocks::BaseConv;
use dyronet_nn::lora::{build_with_lora, LoraSpec};
use dyronet_nn::precision::{cpu_bf16, Fuse, FuseSpec};
use dyronet_nn::rep::RepConv;
use dyronet_nn::seeded::Seeded;
use tch::nn;
use tch::{Device, Kind, Tensor};

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a.to_kind(Kind::Float) - b.to_kind(Kind::Float))
        .abs()
        .max()
        .double_value(&[])
}

/// Random conv weights (PyTorch's init range) and BN statistics far from the identity: means
/// that shift, variances in [0.05, 4], γ of both signs, β ~ N(0, 1).
fn randomise(rng: &mut Seeded, conv: &Tensor, bn: &nn::BatchNorm) {
    tch::no_grad(|| {
        let s = conv.size();
        let bound = 1.0 / ((s[1] * s[2] * s[3]) as f64).sqrt();
        let c = s[0];
        conv.shallow_clone()
            .copy_(&rng.tensor(&s, Kind::Float, |r| (2.0 * r.uniform() - 1.0) * bound));
        bn.running_mean
            .shallow_clone()
            .copy_(&rng.tensor(&[c], Kind::Float, |r| 2.0 * r.normal()));
        bn.running_var
            .shallow_clone()
            .copy_(&rng.tensor(&[c], Kind::Float, |r| r.range(0.05, 4.0)));
        let (Some(g), Some(b)) = (&bn.ws, &bn.bs) else {
            panic!("BN without affine parameters");
        };
        g.shallow_clone().copy_(&rng.tensor(&[c], Kind::Float, |r| {
            let m = r.range(0.3, 1.8);
            if r.uniform() < 0.3 {
                -m
            } else {
                m
            }
        }));
        b.shallow_clone().copy_(&rng.randn(&[c], Kind::Float));
    });
}

fn base_conv(rng: &mut Seeded, vs: &nn::VarStore, k: i64, stride: i64) -> BaseConv {
    let c = BaseConv::new(&(vs.root() / "blk"), 6, 10, k, stride);
    randomise(rng, &c.conv.ws, c.bn());
    c
}

#[test]
fn folded_conv_bn_equals_conv_then_bn() {
    let mut rng = Seeded::new(41);
    for (k, stride) in [(1, 1), (3, 1), (3, 2)] {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut c = base_conv(&mut rng, &vs, k, stride);
        let x = rng.randn(&[2, 6, 9, 13], Kind::Float) * 3.0;
        let before: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, t.copy()))
            .collect();
        let want = tch::no_grad(|| c.forward_t(&x, false));
        // The reference written out: conv, then (y − mean)/√(var + 1e-3)·γ + β, then SiLU.
        let bn = c.bn();
        let y = x.conv2d(&c.conv.ws, None::<&Tensor>, [stride], [(k - 1) / 2], [1], 1);
        let v = |t: &Tensor| t.view([1, -1, 1, 1]);
        let g = bn.ws.as_ref().expect("γ");
        let b = bn.bs.as_ref().expect("β");
        let by_hand =
            ((y - v(&bn.running_mean)) / (v(&bn.running_var) + 1e-3).sqrt() * v(g) + v(b)).silu();
        assert!(max_abs(&want, &by_hand) < 1e-5, "unfused vs by hand");
        assert!(!c.is_fused());
        c.fuse(FuseSpec::kind(Kind::Float));
        assert!(c.is_fused());
        let got = tch::no_grad(|| c.forward_t(&x, false));
        let e = max_abs(&got, &want);
        assert!(e < 1e-5, "k {k} stride {stride}: folded vs unfolded {e}");
        // A different forward path, not the same one: folding rounds differently.
        assert!(!got.equal(&want));
        // The variables (checkpoint, training) are untouched.
        for (n, t) in before {
            let now = vs.variables()[&n].shallow_clone();
            assert_eq!(now.kind(), Kind::Float, "{n}");
            assert!(now.equal(&t), "{n} changed by fusing");
        }
    }
}

#[test]
#[should_panic(expected = "inference only")]
fn a_folded_block_refuses_training() {
    let mut rng = Seeded::new(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut c = base_conv(&mut rng, &vs, 3, 1);
    c.fuse(FuseSpec::kind(Kind::Float));
    let _ = c.forward_t(&rng.randn(&[1, 6, 5, 5], Kind::Float), true);
}

#[test]
fn folding_merges_a_lora_adapter() {
    let mut rng = Seeded::new(77);
    let vs = nn::VarStore::new(Device::Cpu);
    let spec = LoraSpec {
        rank: 2,
        alpha: 4.0,
        ..LoraSpec::default()
    };
    let (mut c, set) = build_with_lora(&spec, || BaseConv::new(&(vs.root() / "blk"), 6, 10, 3, 1));
    assert_eq!(set.len(), 1);
    assert!(c.conv.is_lora());
    randomise(&mut rng, &c.conv.ws, c.bn());
    // A non-zero B: the adapter really changes the output.
    tch::no_grad(|| {
        let b = &set.layers[0].b;
        b.shallow_clone().copy_(&rng.randn(&b.size(), Kind::Float));
    });
    let x = rng.randn(&[2, 6, 8, 8], Kind::Float);
    let want = tch::no_grad(|| c.forward_t(&x, false));
    let base_only = tch::no_grad(|| {
        let bn = c.bn();
        let y = x.conv2d(&c.conv.ws, None::<&Tensor>, [1], [1], [1], 1);
        y.batch_norm(
            bn.ws.as_ref(),
            bn.bs.as_ref(),
            Some(&bn.running_mean),
            Some(&bn.running_var),
            false,
            0.0,
            1e-3,
            false,
        )
        .silu()
    });
    assert!(
        max_abs(&want, &base_only) > 1e-2,
        "the adapter does nothing"
    );
    c.fuse(FuseSpec::kind(Kind::Float));
    let got = tch::no_grad(|| c.forward_t(&x, false));
    assert!(max_abs(&got, &want) < 1e-5);
    assert!(!set.is_merged(), "fusing must not merge in place");
}

fn rep_conv(rng: &mut Seeded, vs: &nn::VarStore) -> RepConv {
    let rep = RepConv::new(&(vs.root() / "rep"), 5, 7, 1);
    for cb in [&rep.rbr_dense, &rep.rbr_1x1] {
        randomise(rng, &cb.conv.ws, &cb.bn);
    }
    rep
}

#[test]
fn repconv_through_fuse_equals_two_branches() {
    let mut rng = Seeded::new(5);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut rep = rep_conv(&mut rng, &vs);
    let x = rng.randn(&[2, 5, 7, 10], Kind::Float);
    let two = tch::no_grad(|| rep.forward_t(&x, false));
    Fuse::fuse(&mut rep, FuseSpec::kind(Kind::Float));
    assert!(rep.is_fused());
    assert_eq!(rep.kind(), Kind::Float);
    let one = tch::no_grad(|| rep.forward_t(&x, false));
    let e = max_abs(&one, &two);
    assert!(e < 1e-5, "fused vs two-branch {e}");
    assert!(!one.equal(&two));
}

#[test]
fn bf16_folded_blocks_stay_within_bf16_rounding() {
    let support = cpu_bf16();
    if !support.is_native() {
        eprintln!(
            "skipped: bf16 blocks are tested only on CPUs with bf16 instructions ({})",
            support.describe()
        );
        return;
    }
    let mut rng = Seeded::new(11);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut c = base_conv(&mut rng, &vs, 3, 1);
    let mut rep = rep_conv(&mut rng, &nn::VarStore::new(Device::Cpu));
    let x = rng.randn(&[2, 6, 9, 13], Kind::Float);
    let xr = rng.randn(&[2, 5, 7, 10], Kind::Float);
    let want = tch::no_grad(|| c.forward_t(&x, false));
    let want_r = tch::no_grad(|| rep.forward_t(&xr, false));
    c.fuse(FuseSpec::kind(Kind::BFloat16));
    Fuse::fuse(&mut rep, FuseSpec::kind(Kind::BFloat16));
    assert_eq!(c.kind(), Kind::BFloat16);
    let got = tch::no_grad(|| c.forward_t(&x.to_kind(Kind::BFloat16), false));
    let got_r = tch::no_grad(|| rep.forward_t(&xr.to_kind(Kind::BFloat16), false));
    assert_eq!(got.kind(), Kind::BFloat16);
    for (name, g, w) in [("BaseConv", &got, &want), ("RepConv", &got_r, &want_r)] {
        // One layer: input, weights and output each rounded to 8 significant bits (2^-8
        // relative), so a few 1e-2 of the output's scale at most — far from f32-exact too.
        let scale = w.abs().max().double_value(&[]);
        let e = max_abs(g, w);
        assert!(e < 3e-2 * scale, "{name} bf16: {e} vs scale {scale}");
        assert!(
            e > 1e-6 * scale,
            "{name} bf16 identical to f32: not run in bf16"
        );
    }
}
