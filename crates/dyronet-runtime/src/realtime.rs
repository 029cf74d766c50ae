//! The real-time loop over a split (SPEC §6.3 (1), `sAP:det/rt_det.py`): each sequence
//! preloaded, then played at the stream's frame rate on the wall clock while the live source
//! processes the latest available frame.

use dyronet_data::{CocoGt, SequenceOutputs, StreamResults};
use dyronet_stream::{
    run_realtime, Clock, FrameContext, OutputSource, Policy, RealtimeOptions, StreamError,
    WallClock,
};

use crate::live::LiveSource;
use crate::RuntimeError;

/// Progress of [`realtime`]: frames of the split the stream has reached, and a line at the end
/// of each sequence.
#[derive(Debug, Clone)]
pub enum RealtimeEvent {
    Frame {
        reached: usize,
    },
    SequenceDone {
        sequence: String,
        outputs: usize,
        frames: usize,
    },
}

/// Play every sequence of `gt` in real time (frames preloaded at each of `sizes` first): the
/// policy chooses per frame, the source runs the branch, the wall clock times it.
pub fn realtime(
    gt: &CocoGt,
    source: &mut LiveSource<'_>,
    policy: &mut dyn Policy,
    opts: &RealtimeOptions,
    sizes: &[(usize, usize)],
    on_event: &mut dyn FnMut(RealtimeEvent),
) -> Result<StreamResults, RuntimeError> {
    let seqs = gt.sequences.clone().unwrap_or_default();
    let names: Vec<String> = source.branches.iter().map(|b| b.name.clone()).collect();
    let mut results = StreamResults::new();
    let per_seq = source.loader.borrow().frames.image_ids();
    let mut before = 0usize;
    for (sid, ids) in per_seq.iter().enumerate() {
        let n = ids.len();
        source.loader.borrow_mut().preload(sid, sizes)?;
        let seq = seqs.get(sid).cloned().unwrap_or_default();
        policy.start_sequence(sid, &seq, n);
        let mut clock = WallClock::new();
        let mut previous = None;
        let out = run_realtime(&mut clock, n, opts, |c, k| {
            let ctx = FrameContext {
                sequence_index: sid,
                sequence: &seq,
                frame: k,
                n_frames: n,
                image_id: ids[k],
                time_s: c.now(),
                previous,
                features: None,
                branches: &names,
            };
            let b = policy.choose(&ctx)?;
            let o = OutputSource::output(source, b, sid, k, ids[k])?;
            previous = Some((k, b));
            on_event(RealtimeEvent::Frame {
                reached: before + k + 1,
            });
            Ok::<_, StreamError>(o)
        })?;
        before += n;
        on_event(RealtimeEvent::SequenceDone {
            sequence: seq.clone(),
            outputs: out.len(),
            frames: n,
        });
        results.insert(
            seq,
            SequenceOutputs {
                timestamps: out.iter().map(|o| o.timestamp_s).collect(),
                input_fidx: out.iter().map(|o| o.input_fidx as i64).collect(),
                runtime: Some(out.iter().map(|o| o.runtime_s).collect()),
                results: out.into_iter().map(|o| o.output).collect(),
            },
        );
        let mut ld = source.loader.borrow_mut();
        ld.clear();
        ld.capacity = 24;
    }
    Ok(results)
}
