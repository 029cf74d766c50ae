//! The live output source computes what the simulated clock charges (issue: "the simulated clock
//! charging what it scores"): after skipped frames or branch switches a StreamYOLO branch's output
//! is the streaming forward over exactly the frames that branch processed (history `processed`,
//! SPEC §6.3 (1).5), or — history `true-previous` — the offline output with every recomputed
//! buffer charged to the clock.

use std::cell::RefCell;
use std::rc::Rc;

use dyronet_data::synth::{self, ScheduleMode, SynthConfig};
use dyronet_data::{fixtures, CocoGt};
use dyronet_detectors::postprocess::{postprocess, Det};
use dyronet_detectors::zoo::Model;
use dyronet_router::Bank;
use dyronet_runtime::frames::{Loader, SplitFrames};
use dyronet_runtime::live::{History, LiveBranch, LiveOutput, LiveSource};
use dyronet_stream::{
    simulate_with, FixedPolicy, FnPolicy, FrameContext, NoFeatures, Policy, RuntimeModel,
    SimOptions, Simulation,
};
use tch::{Device, Tensor};

struct World {
    gt: CocoGt,
    frames: SplitFrames,
    bank: Bank,
}

/// Two val sequences × 14 frames at 64×96 and a bank of two StreamYOLO-nano branches with the
/// fixture weights ("a", "b": the same network, so a switch changes only the history).
fn world(name: &str) -> World {
    let dir = std::env::temp_dir().join(format!("dyronet-live-{}-{name}", std::process::id()));
    let root = dir.join("world");
    let cfg = SynthConfig {
        sequences: 2,
        frames: 14,
        width: 96,
        height: 64,
        seed: 11,
        split_ratio: 0.0,
        jpeg_quality: 90,
        // The world these tests were written on.
        schedule: ScheduleMode::Classic,
    };
    synth::generate(&cfg, &root, true, &|_| {}).expect("synthetic world");
    let ann = synth::annotation_path(&root, "val");
    let gt = CocoGt::read(&ann).expect("gt");
    let frames = SplitFrames::of(&gt, &ann, &root).expect("frames");
    let w = fixtures::root().join("streamyolo_nano/streamyolo_nano.safetensors");
    assert!(w.is_file(), "fixture {} is missing", w.display());
    let bank_file = dir.join("bank.toml");
    std::fs::write(
        &bank_file,
        format!(
            "[[branch]]\nname = \"a\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n\n[[branch]]\nname = \"b\"\nfamily = \"streamyolo\"\nscale = \"0.33x0.25\"\nweights = {w:?}\n"
        ),
    )
    .expect("bank");
    let bank = Bank::load(&bank_file, Device::Cpu).expect("bank loads");
    World { gt, frames, bank }
}

const SIZE: (usize, usize) = (64, 96);

fn source(w: &World, history: History) -> LiveSource<'_> {
    let loader = Rc::new(RefCell::new(Loader::new(w.frames.clone())));
    LiveSource::new(
        loader,
        LiveBranch::of_bank(&w.bank, SIZE),
        0.01,
        0.65,
        history,
    )
}

fn run(
    w: &World,
    history: History,
    policy: &mut dyn Policy,
    runtime_s: f64,
    support_s: Option<f64>,
) -> (Simulation, Vec<LiveOutput>, usize) {
    let mut src = source(w, history).with_support(vec![support_s.map(RuntimeModel::constant); 2]);
    src.keep_log = true;
    let names: Vec<String> = vec!["a".into(), "b".into()];
    let sim = simulate_with(
        &w.gt,
        &names,
        &[
            RuntimeModel::constant(runtime_s),
            RuntimeModel::constant(runtime_s),
        ],
        policy,
        &NoFeatures,
        &mut src,
        &SimOptions::default(),
    )
    .expect("simulation");
    (sim, std::mem::take(&mut src.log), src.recomputed)
}

/// Frame `k` of sequence `sid` as the loader prepares it, and its ratio.
fn frame(w: &World, sid: usize, k: usize) -> (Tensor, f64) {
    let mut ld = Loader::new(w.frames.clone());
    ld.get(sid, k, SIZE.0, SIZE.1).expect("frame")
}

fn dets_of(decoded: &Tensor, r: f64) -> Vec<Det> {
    let pred = Vec::<f32>::try_from(decoded.flatten(0, -1)).expect("host");
    let mut d = postprocess(&pred, 8, 0.01, 0.65, false);
    for x in &mut d {
        x.bbox.x1 /= r;
        x.bbox.y1 /= r;
        x.bbox.x2 /= r;
        x.bbox.y2 /= r;
    }
    d
}

fn same(a: &[Det], b: &[Det]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.class == y.class
                && x.score().to_bits() == y.score().to_bits()
                && [x.bbox.x1, x.bbox.y1, x.bbox.x2, x.bbox.y2]
                    == [y.bbox.x1, y.bbox.y1, y.bbox.x2, y.bbox.y2]
        })
}

fn streamyolo(w: &World) -> &dyronet_detectors::streamyolo::StreamYolo {
    match &w.bank.branches[0].detector.model {
        Model::StreamYolo(m) => m,
        _ => panic!("the fixture bank is StreamYOLO"),
    }
}

/// The SPEC §6.3 (1).5 rule written out independently: per processed frame (in order), each
/// branch's buffer is the PAFPN output of the last frame it processed, used only when that frame
/// is the previous processed frame of the sequence; otherwise the current frame is the support.
fn expected_processed(w: &World, log: &[LiveOutput]) -> Vec<Vec<Det>> {
    let m = streamyolo(w);
    let mut out = Vec::new();
    let mut seq = usize::MAX;
    let mut last: Option<usize> = None;
    let mut buffers: Vec<Option<(usize, [Tensor; 3])>> = vec![None, None];
    for o in log {
        if o.sequence != seq {
            seq = o.sequence;
            last = None;
            buffers = vec![None, None];
        }
        let (x, r) = frame(w, o.sequence, o.frame);
        let support = match &buffers[o.branch] {
            Some((f, t)) if Some(*f) == last => Some(std::array::from_fn(|l| t[l].shallow_clone())),
            _ => None,
        };
        let s = tch::no_grad(|| m.forward_streaming(&x, support.as_ref(), false));
        out.push(dets_of(&s.decoded.get(0), r));
        buffers[o.branch] = Some((o.frame, s.pan_t));
        last = Some(o.frame);
    }
    out
}

/// The offline two-frame output (support = the true frame t−1; frame 0 is its own).
fn offline(w: &World, sid: usize, k: usize) -> Vec<Det> {
    let det = &w.bank.branches[0].detector;
    let (x, r) = frame(w, sid, k);
    let (p, _) = frame(w, sid, k.saturating_sub(1));
    dets_of(&det.detect(&x, &[p]).get(0), r)
}

fn has_gap(log: &[LiveOutput]) -> bool {
    log.windows(2)
        .any(|p| p[0].sequence == p[1].sequence && p[1].frame > p[0].frame + 1)
}

#[test]
fn live_output_after_skips_is_the_streaming_forward_over_the_processed_frames() {
    tch::set_num_threads(1);
    let w = world("skips");
    // 50 ms per frame at 30 fps: frames are skipped; one branch throughout.
    let (sim, log, recomputed) = run(&w, History::Processed, &mut FixedPolicy(0), 0.05, None);
    assert!(has_gap(&log), "the schedule skipped frames");
    assert_eq!(recomputed, 0);
    assert!(sim
        .traces
        .iter()
        .flat_map(|t| &t.steps)
        .all(|s| s.extra_s.is_none()));
    let want = expected_processed(&w, &log);
    let mut differs_from_offline = 0;
    for (o, e) in log.iter().zip(&want) {
        assert!(
            same(&o.dets, e),
            "sequence {} frame {}: live output != streaming forward over the processed frames",
            o.sequence,
            o.frame
        );
        differs_from_offline += usize::from(!same(&o.dets, &offline(&w, o.sequence, o.frame)));
    }
    // The rule matters: after a skip the buffer holds an older frame than the offline t−1.
    assert!(
        differs_from_offline > 0,
        "no output differs from the offline one"
    );

    // Branch switches (by frame parity): a branch whose buffer is not the previous processed
    // frame's uses the current frame.
    let mut alternate = FnPolicy::new("parity", |c: &FrameContext<'_>| c.frame % 2);
    let (_, log, _) = run(&w, History::Processed, &mut alternate, 0.05, None);
    assert!(log.iter().any(|o| o.branch == 0) && log.iter().any(|o| o.branch == 1));
    let want = expected_processed(&w, &log);
    for (o, e) in log.iter().zip(&want) {
        assert!(
            same(&o.dets, e),
            "sequence {} frame {} (branch {}): live output != the rule's",
            o.sequence,
            o.frame,
            o.branch
        );
    }
}

#[test]
fn true_previous_history_is_offline_exact_and_the_clock_pays_each_recompute() {
    tch::set_num_threads(1);
    let w = world("recompute");
    let (sim, log, recomputed) = run(
        &w,
        History::TruePrevious,
        &mut FixedPolicy(0),
        0.05,
        Some(0.01),
    );
    assert!(has_gap(&log), "the schedule skipped frames");
    for o in &log {
        assert!(
            same(&o.dets, &offline(&w, o.sequence, o.frame)),
            "sequence {} frame {}: not the offline output",
            o.sequence,
            o.frame
        );
    }
    // Every processed frame whose predecessor was not processed pays the 10 ms support pass.
    let mut charged = 0;
    for t in &sim.traces {
        let mut prev: Option<usize> = None;
        for s in t.steps.iter().filter(|s| s.runtime_s.is_some()) {
            let stale = s.frame > 0 && prev != Some(s.frame - 1);
            assert_eq!(s.extra_s, stale.then_some(0.01), "{s:?}");
            assert_eq!(s.runtime_s, Some(0.05 + if stale { 0.01 } else { 0.0 }));
            charged += usize::from(stale);
            prev = Some(s.frame);
        }
    }
    assert!(charged > 0);
    // The over-running last frame of a sequence is charged but never computed.
    let emitted_charged: usize = log.iter().map(|o| o.recomputed).sum();
    assert_eq!(recomputed, emitted_charged);
    assert!(recomputed <= charged && recomputed + sim.traces.len() >= charged);
    // Without support timings the recompute cannot be charged: an error, not a free pass.
    let mut src = source(&w, History::TruePrevious);
    let names: Vec<String> = vec!["a".into(), "b".into()];
    let e = simulate_with(
        &w.gt,
        &names,
        &[RuntimeModel::constant(0.05), RuntimeModel::constant(0.05)],
        &mut FixedPolicy(0),
        &NoFeatures,
        &mut src,
        &SimOptions::default(),
    )
    .expect_err("no support timing");
    assert!(e.to_string().contains("support"), "{e}");
}

#[test]
fn memoised_outputs_equal_computed_ones() {
    tch::set_num_threads(1);
    let w = world("memo");
    let mut src = source(&w, History::Processed).memoize();
    src.keep_log = true;
    let names: Vec<String> = vec!["a".into(), "b".into()];
    let rt = [RuntimeModel::constant(0.05), RuntimeModel::constant(0.05)];
    // Fixed, then alternating, then fixed again: the last two reuse outputs of the first two.
    let mut policies: Vec<Box<dyn Policy>> = vec![
        Box::new(FixedPolicy(0)),
        Box::new(FnPolicy::new("parity", |c: &FrameContext<'_>| c.frame % 2)),
        Box::new(FixedPolicy(0)),
        Box::new(FnPolicy::new("parity", |c: &FrameContext<'_>| c.frame % 2)),
    ];
    let mut logs = Vec::new();
    for p in &mut policies {
        simulate_with(
            &w.gt,
            &names,
            &rt,
            p.as_mut(),
            &NoFeatures,
            &mut src,
            &SimOptions::default(),
        )
        .expect("simulation");
        logs.push(std::mem::take(&mut src.log));
    }
    let computed = src.memoized();
    assert!(
        computed < logs.iter().map(Vec::len).sum::<usize>(),
        "outputs were reused"
    );
    for log in &logs {
        for (o, e) in log.iter().zip(expected_processed(&w, log)) {
            assert!(
                same(&o.dets, &e),
                "sequence {} frame {}",
                o.sequence,
                o.frame
            );
        }
    }
}

#[test]
fn an_output_that_disagrees_with_what_the_clock_was_charged_is_an_error() {
    tch::set_num_threads(1);
    let w = world("disagree");
    let mut src =
        source(&w, History::TruePrevious).with_support(vec![Some(RuntimeModel::constant(0.01)); 2]);
    // The clock is told frame 2 was processed by branch 0 before frame 3 (buffer fresh: no
    // charge), but the source then computes frame 3 right after frame 0: a stale buffer.
    use dyronet_stream::OutputSource;
    assert_eq!(
        src.extra_runtime_s(0, 0, 3, Some((2, 0))).expect("plan"),
        None
    );
    src.output(0, 0, 0, 0).expect("frame 0");
    let e = src.output(0, 0, 3, 3).expect_err("disagreement");
    assert!(e.to_string().contains("charged 0 support"), "{e}");
}
