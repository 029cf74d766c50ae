//! Small PNG charts drawn with the project's rasteriser and bitmap font.

use std::path::Path;

use anyhow::Context;
use dyronet_data::synth::font::{draw_text, text_width};
use dyronet_data::synth::raster::{Canvas, Rgb};

pub const PALETTE: [Rgb; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];
const BLACK: Rgb = [20, 20, 20];
const GREY: Rgb = [200, 200, 200];
const WHITE: Rgb = [255, 255, 255];

pub fn save_png(cv: &Canvas, path: &Path) -> anyhow::Result<()> {
    let img = image::RgbImage::from_raw(cv.w as u32, cv.h as u32, cv.rgb.clone())
        .context("canvas size")?;
    img.save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn frame(w: usize, h: usize, title: &str) -> Canvas {
    let mut cv = Canvas::new(w, h);
    cv.clear(WHITE);
    draw_text(&mut cv, 10, 8, title, 2, BLACK);
    cv
}

/// Axis box and horizontal grid lines with labels; returns the plot area (x0, y0, x1, y1).
fn axes(
    cv: &mut Canvas,
    vmax: f64,
    ticks: usize,
    fmt: &dyn Fn(f64) -> String,
) -> (f32, f32, f32, f32) {
    let (x0, y0, x1, y1) = (70.0, 40.0, cv.w as f32 - 20.0, cv.h as f32 - 60.0);
    for t in 0..=ticks {
        let v = vmax * t as f64 / ticks as f64;
        let y = y1 - (y1 - y0) * t as f32 / ticks as f32;
        cv.fill_rect(x0, y, x1, y + 1.0, GREY, 0);
        let s = fmt(v);
        let tw = text_width(&s, 1);
        draw_text(
            cv,
            (x0 as usize).saturating_sub(tw + 6),
            (y as usize).saturating_sub(3),
            &s,
            1,
            BLACK,
        );
    }
    cv.fill_rect(x0, y0, x0 + 1.0, y1, BLACK, 0);
    cv.fill_rect(x0, y1, x1, y1 + 1.0, BLACK, 0);
    (x0, y0, x1, y1)
}

/// A bar per label (value printed on top).
pub fn bar_chart(
    title: &str,
    labels: &[String],
    values: &[f64],
    path: &Path,
) -> anyhow::Result<()> {
    let mut cv = frame(120 + 130 * labels.len().max(1), 420, title);
    let vmax = values.iter().copied().fold(0.0f64, f64::max).max(1e-9) * 1.15;
    let (x0, y0, x1, y1) = axes(&mut cv, vmax, 5, &|v| format!("{v:.4}"));
    let slot = (x1 - x0) / labels.len().max(1) as f32;
    for (i, (l, &v)) in labels.iter().zip(values).enumerate() {
        let bx = x0 + slot * i as f32 + slot * 0.2;
        let top = y1 - (y1 - y0) * (v / vmax) as f32;
        cv.fill_rect(bx, top, bx + slot * 0.6, y1, PALETTE[i % PALETTE.len()], 0);
        let s = format!("{v:.4}");
        draw_text(
            &mut cv,
            bx as usize,
            (top as usize).saturating_sub(12),
            &s,
            1,
            BLACK,
        );
        draw_text(
            &mut cv,
            (x0 + slot * i as f32) as usize + 2,
            y1 as usize + 8,
            l,
            1,
            BLACK,
        );
    }
    save_png(&cv, path)
}

/// Overlaid histograms of samples (milliseconds), one colour per series, with a legend.
pub fn histograms(title: &str, series: &[(String, Vec<f64>)], path: &Path) -> anyhow::Result<()> {
    let mut cv = frame(760, 420, title);
    let all: Vec<f64> = series.iter().flat_map(|s| s.1.iter().copied()).collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = all.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let bins = 30usize;
    let bw = (hi - lo) / bins as f64;
    let counts: Vec<Vec<usize>> = series
        .iter()
        .map(|(_, s)| {
            let mut c = vec![0usize; bins];
            for &v in s {
                let b = (((v - lo) / bw).floor() as usize).min(bins - 1);
                c[b] += 1;
            }
            c
        })
        .collect();
    let cmax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64;
    let (x0, y0, x1, y1) = axes(&mut cv, cmax, 4, &|v| format!("{v:.0}"));
    let slot = (x1 - x0) / bins as f32;
    let k = series.len().max(1) as f32;
    for (si, c) in counts.iter().enumerate() {
        for (b, &n) in c.iter().enumerate() {
            let bx = x0 + slot * b as f32 + slot * si as f32 / k;
            let top = y1 - (y1 - y0) * (n as f64 / cmax) as f32;
            cv.fill_rect(bx, top, bx + slot / k, y1, PALETTE[si % PALETTE.len()], 0);
        }
    }
    for t in 0..=5 {
        let v = lo + (hi - lo) * t as f64 / 5.0;
        let x = x0 + (x1 - x0) * t as f32 / 5.0;
        draw_text(
            &mut cv,
            x as usize,
            y1 as usize + 6,
            &format!("{v:.1}"),
            1,
            BLACK,
        );
    }
    draw_text(
        &mut cv,
        (x1 as usize).saturating_sub(60),
        y1 as usize + 22,
        "ms",
        1,
        BLACK,
    );
    for (si, (name, s)) in series.iter().enumerate() {
        let y = 44 + 14 * si;
        let c = PALETTE[si % PALETTE.len()];
        cv.fill_rect(x1 - 250.0, y as f32, x1 - 240.0, y as f32 + 8.0, c, 0);
        let mut sorted = s.clone();
        sorted.sort_by(f64::total_cmp);
        let med = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
        draw_text(
            &mut cv,
            x1 as usize - 234,
            y,
            &format!("{name} (median {med:.1} ms)"),
            1,
            BLACK,
        );
    }
    save_png(&cv, path)
}

/// One row of [`timeline`]: a sequence, its per-frame motion state, and the processed frames
/// with the branch chosen for each.
pub struct TimelineRow {
    pub label: String,
    pub motion: Vec<String>,
    /// Ego speed per frame (m/s; NaN where unknown), drawn as a curve under the motion band.
    pub speed: Vec<f64>,
    pub chosen: Vec<(usize, usize)>,
}

/// Per sequence: a band coloured by motion state (stop / straight / turning), under it the ego
/// speed curve (one scale for every row, its maximum printed), and above it a tick per processed
/// frame at the height of its branch.
pub fn timeline(
    title: &str,
    branches: &[String],
    rows: &[TimelineRow],
    path: &Path,
) -> anyhow::Result<()> {
    let row_h = 56 + 14 * branches.len();
    let vmax = rows
        .iter()
        .flat_map(|r| r.speed.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let w = 900usize;
    let mut cv = frame(w, 70 + row_h * rows.len().max(1) + 30, title);
    let motion_colour = |m: &str| -> Rgb {
        match m {
            "stop" => [150, 150, 150],
            "straight" => [120, 190, 120],
            "turning" => [230, 160, 60],
            _ => [220, 220, 220],
        }
    };
    let (x0, x1) = (150.0f32, w as f32 - 20.0);
    for (ri, r) in rows.iter().enumerate() {
        let top = 44.0 + (row_h * ri) as f32;
        draw_text(&mut cv, 8, top as usize + 4, &r.label, 1, BLACK);
        let n = r.motion.len().max(1) as f32;
        let fx = |f: usize| x0 + (x1 - x0) * f as f32 / n;
        for (bi, b) in branches.iter().enumerate() {
            let y = top + 14.0 * bi as f32;
            draw_text(
                &mut cv,
                8,
                y as usize + 16,
                b,
                1,
                PALETTE[bi % PALETTE.len()],
            );
            cv.fill_rect(x0, y + 19.0, x1, y + 20.0, GREY, 0);
        }
        for &(f, b) in &r.chosen {
            let y = top + 14.0 * b as f32 + 14.0;
            cv.fill_rect(
                fx(f),
                y,
                fx(f) + 2.0,
                y + 11.0,
                PALETTE[b % PALETTE.len()],
                0,
            );
        }
        let band = top + 14.0 * branches.len() as f32 + 14.0;
        for (f, m) in r.motion.iter().enumerate() {
            cv.fill_rect(fx(f), band, fx(f + 1), band + 10.0, motion_colour(m), 0);
        }
        if vmax > 0.0 {
            let (sy0, sy1) = (band + 14.0, band + 36.0);
            draw_text(&mut cv, 8, sy0 as usize + 8, "EGO SPEED", 1, BLACK);
            cv.fill_rect(x0, sy1, x1, sy1 + 1.0, GREY, 0);
            let y = |v: f64| sy1 - (sy1 - sy0) * (v / vmax) as f32;
            for (f, win) in r.speed.windows(2).enumerate() {
                if win[0].is_finite() && win[1].is_finite() {
                    let (xa, xb) = (
                        fx(f) + 0.5 * (fx(f + 1) - fx(f)),
                        fx(f + 1) + 0.5 * (fx(f + 2) - fx(f + 1)),
                    );
                    cv.blend_line(xa, y(win[0]), xb, y(win[1]), BLACK, 1.0);
                }
            }
        }
    }
    let ly = cv.h - 22;
    let mut lx = 150;
    draw_text(&mut cv, 8, ly, "motion state:", 1, BLACK);
    for m in ["stop", "straight", "turning"] {
        cv.fill_rect(
            lx as f32,
            ly as f32,
            lx as f32 + 10.0,
            ly as f32 + 8.0,
            motion_colour(m),
            0,
        );
        draw_text(&mut cv, lx + 14, ly, m, 1, BLACK);
        lx += 110;
    }
    draw_text(&mut cv, lx + 20, ly, "x: frame index", 1, BLACK);
    if vmax > 0.0 {
        draw_text(
            &mut cv,
            lx + 150,
            ly,
            &format!("speed curve top = {vmax:.1} M/S"),
            1,
            BLACK,
        );
    }
    save_png(&cv, path)
}
