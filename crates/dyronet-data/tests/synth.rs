//! The synthetic driving world: determinism, layout, labels, and the motion signal the router
//! depends on.

use dyronet_data::synth::{self, jpeg, render, world, SynthConfig};

/// Timing of the stages (run with `--ignored --nocapture` in release).
#[test]
#[ignore]
fn timing_breakdown() {
    use std::time::Instant;
    for (weather, time) in [
        (world::Weather::Sunny, world::TimeOfDay::Day),
        (world::Weather::Rainy, world::TimeOfDay::Night),
    ] {
        let seq = world::Sequence::generate(7, 120, weather, time);
        let (mut tr, mut tj, mut bytes) = (f64::MAX, f64::MAX, 0);
        for f in 0..60 {
            let t = Instant::now();
            let c = render::render_frame(&seq, f, 960, 600).0;
            tr = tr.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let mut out = Vec::new();
            jpeg::encode_rgb(&c.rgb, 960, 600, 88, &mut out);
            tj = tj.min(t.elapsed().as_secs_f64());
            bytes += out.len();
        }
        println!(
            "{weather:?} {time:?}: render {:.2} ms, jpeg {:.2} ms (fastest of 60), {} KiB/frame",
            tr * 1e3,
            tj * 1e3,
            bytes / 60 / 1024
        );
    }
    let _ = SynthConfig::default();
    let _ = synth::CATEGORIES;
}

#[test]
#[ignore]
fn jpeg_flat_timing() {
    let rgb = vec![100u8; 960 * 600 * 3];
    let mut best = f64::MAX;
    for _ in 0..30 {
        let t = std::time::Instant::now();
        let mut out = Vec::new();
        jpeg::encode_rgb(&rgb, 960, 600, 88, &mut out);
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("flat jpeg {:.2} ms", best * 1e3);
}
