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

/// Ten distinguishable series colours (matplotlib's tab10); the first six are [`PALETTE`].
const SERIES: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// The colour of series (or group) `i`.
pub fn series_colour(i: usize) -> Rgb {
    SERIES[i % SERIES.len()]
}

/// Optional settings of [`line_chart_with`] and [`scatter_with`]; `Default` gives what
/// [`line_chart`] and [`scatter`] draw.
#[derive(Debug, Clone, Default)]
pub struct ChartOptions {
    /// Canvas size in pixels (default 900 x 480).
    pub size: Option<(usize, usize)>,
    /// Scatter only: the colour group of each point (an index into `legend`). Default: every
    /// point its own colour, and no legend.
    pub groups: Option<Vec<usize>>,
    /// Scatter only: the names of the colour groups, drawn as a legend.
    pub legend: Vec<String>,
    /// Scatter only: do not write each point's label beside it.
    pub no_point_labels: bool,
    /// Fixed y range `(lo, hi)` instead of one fitted to the data.
    pub y_range: Option<(f64, f64)>,
}

/// Tick values for an axis covering `[lo, hi]`: about `target` steps of 1, 2 or 5 times a power of
/// ten. Returns the widened range (a whole number of steps) and the ticks in it.
fn nice_ticks(lo: f64, hi: f64, target: usize) -> ((f64, f64), Vec<f64>) {
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() && lo <= hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    if hi - lo < 1e-12 * lo.abs().max(1.0) {
        let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= pad;
        hi += pad;
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|k| k * mag)
        .find(|&s| s >= raw)
        .unwrap_or(10.0 * mag);
    let a = (lo / step).floor();
    let b = (hi / step).ceil();
    let ticks = (0..=((b - a) as usize))
        .map(|i| (a + i as f64) * step)
        .collect();
    ((a * step, b * step), ticks)
}

/// A tick label with as many decimals as the step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step > 0.0 && step.is_finite() {
        (-step.log10().floor()).clamp(0.0, 6.0) as usize
    } else {
        2
    };
    // "-0.0" reads badly.
    let v = if v.abs() < step * 1e-9 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

/// Pixel mapping of one plot area.
struct Plot {
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
    xr: (f64, f64),
    yr: (f64, f64),
}

impl Plot {
    fn px(&self, x: f64) -> f32 {
        self.x0 + (self.x1 - self.x0) * ((x - self.xr.0) / (self.xr.1 - self.xr.0)) as f32
    }
    fn py(&self, y: f64) -> f32 {
        self.y1 - (self.y1 - self.y0) * ((y - self.yr.0) / (self.yr.1 - self.yr.0)) as f32
    }
}

/// Range of the finite values of `v` (`None` when there are none).
fn finite_range(v: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    v.filter(|x| x.is_finite()).fold(None, |r, x| match r {
        None => Some((x, x)),
        Some((a, b)) => Some((a.min(x), b.max(x))),
    })
}

/// Title, numbered x and y axes with grid lines, and axis labels in the rectangle
/// `(left, top, right, bottom)` of `cv`; returns the plot area's mapping.
#[allow(clippy::too_many_arguments)]
fn xy_axes(
    cv: &mut Canvas,
    rect: (f32, f32, f32, f32),
    title: &str,
    x_label: &str,
    y_label: &str,
    xr: Option<(f64, f64)>,
    yr: Option<(f64, f64)>,
) -> Plot {
    let (l, t, r, b) = rect;
    draw_text(cv, l as usize + 10, t as usize + 6, title, 2, BLACK);
    let (x0, y0, x1, y1) = (l + 80.0, t + 44.0, r - 20.0, b - 46.0);
    let (xr0, xr1) = xr.unwrap_or((0.0, 1.0));
    let (yr0, yr1) = yr.unwrap_or((0.0, 1.0));
    let (xr, xt) = nice_ticks(xr0, xr1, 8);
    let (yr, yt) = nice_ticks(yr0, yr1, 6);
    let p = Plot {
        x0,
        y0,
        x1,
        y1,
        xr,
        yr,
    };
    let ystep = yt.get(1).map_or(1.0, |v| v - yt[0]);
    for &v in &yt {
        let y = p.py(v).round();
        cv.fill_rect(x0, y, x1, y + 1.0, GREY, 0);
        let s = tick_label(v, ystep);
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
    let xstep = xt.get(1).map_or(1.0, |v| v - xt[0]);
    for &v in &xt {
        let x = p.px(v).round();
        cv.fill_rect(x, y0, x + 1.0, y1, [230, 230, 230], 0);
        cv.fill_rect(x, y1, x + 1.0, y1 + 5.0, BLACK, 0);
        let s = tick_label(v, xstep);
        let tw = text_width(&s, 1);
        draw_text(
            cv,
            (x as usize).saturating_sub(tw / 2),
            y1 as usize + 9,
            &s,
            1,
            BLACK,
        );
    }
    cv.fill_rect(x0, y0, x0 + 1.0, y1 + 1.0, BLACK, 0);
    cv.fill_rect(x0, y1, x1, y1 + 1.0, BLACK, 0);
    let xw = text_width(x_label, 1);
    draw_text(
        cv,
        ((x0 + x1) as usize / 2).saturating_sub(xw / 2),
        y1 as usize + 24,
        x_label,
        1,
        BLACK,
    );
    draw_text(cv, l as usize + 10, y0 as usize - 16, y_label, 1, BLACK);
    p
}

/// A legend, one coloured swatch and name per entry, from the top-right corner of the plot area
/// downwards (at most as many entries as fit; the rest are counted).
fn legend(cv: &mut Canvas, p: &Plot, names: &[(String, Rgb)]) {
    if names.is_empty() {
        return;
    }
    let w = names
        .iter()
        .map(|(n, _)| text_width(n, 1))
        .max()
        .unwrap_or(0)
        + 24;
    let fit = (((p.y1 - p.y0) as usize).saturating_sub(8) / 13).max(1);
    let shown = if names.len() > fit {
        fit - 1
    } else {
        names.len()
    };
    let lx = (p.x1 as usize).saturating_sub(w + 4);
    let rows = shown + usize::from(shown < names.len());
    cv.fill_rect(
        lx as f32,
        p.y0 + 2.0,
        p.x1 - 2.0,
        p.y0 + 8.0 + 13.0 * rows as f32,
        WHITE,
        0,
    );
    for (i, (name, c)) in names.iter().take(shown).enumerate() {
        let y = p.y0 as usize + 6 + 13 * i;
        cv.fill_rect(
            lx as f32 + 4.0,
            y as f32,
            lx as f32 + 14.0,
            y as f32 + 7.0,
            *c,
            0,
        );
        draw_text(cv, lx + 18, y, name, 1, BLACK);
    }
    if shown < names.len() {
        let y = p.y0 as usize + 6 + 13 * shown;
        let s = format!("+{} more", names.len() - shown);
        draw_text(cv, lx + 18, y, &s, 1, BLACK);
    }
}

/// Draw one line chart into the rectangle `rect` of `cv` (used for multi-panel figures).
///
/// Points with a non-finite coordinate break the line; a series with one point is drawn as a dot.
pub fn draw_line_panel(
    cv: &mut Canvas,
    rect: (f32, f32, f32, f32),
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    opts: &ChartOptions,
) {
    let xr = finite_range(series.iter().flat_map(|s| s.1.iter().map(|p| p.0)));
    let yr = opts
        .y_range
        .or_else(|| finite_range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1))));
    let p = xy_axes(cv, rect, title, x_label, y_label, xr, yr);
    for (si, (_, pts)) in series.iter().enumerate() {
        let c = series_colour(si);
        let ok = |q: &(f64, f64)| q.0.is_finite() && q.1.is_finite();
        for w in pts.windows(2) {
            if ok(&w[0]) && ok(&w[1]) {
                let (ax, ay) = (p.px(w[0].0), p.py(w[0].1));
                let (bx, by) = (p.px(w[1].0), p.py(w[1].1));
                cv.blend_line(ax, ay, bx, by, c, 1.0);
                cv.blend_line(ax, ay + 1.0, bx, by + 1.0, c, 1.0);
            }
        }
        if pts.len() == 1 && ok(&pts[0]) {
            let (x, y) = (p.px(pts[0].0), p.py(pts[0].1));
            cv.fill_rect(x - 2.0, y - 2.0, x + 3.0, y + 3.0, c, 0);
        }
    }
    let names: Vec<(String, Rgb)> = series
        .iter()
        .enumerate()
        .map(|(i, s)| (s.0.clone(), series_colour(i)))
        .collect();
    legend(cv, &p, &names);
}

/// A line chart: one coloured line per named series of (x, y) points, numbered axes, a legend.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    path: &Path,
) -> anyhow::Result<()> {
    line_chart_with(
        title,
        x_label,
        y_label,
        series,
        &ChartOptions::default(),
        path,
    )
}

/// [`line_chart`] with options.
pub fn line_chart_with(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    opts: &ChartOptions,
    path: &Path,
) -> anyhow::Result<()> {
    let (w, h) = opts.size.unwrap_or((900, 480));
    let mut cv = Canvas::new(w, h);
    cv.clear(WHITE);
    draw_line_panel(
        &mut cv,
        (0.0, 0.0, w as f32, h as f32),
        title,
        x_label,
        y_label,
        series,
        opts,
    );
    save_png(&cv, path)
}

/// A scatter plot of labelled points `(label, x, y)`: a dot per point with its label beside it,
/// numbered axes. Points with a non-finite coordinate are left out.
pub fn scatter(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[(String, f64, f64)],
    path: &Path,
) -> anyhow::Result<()> {
    scatter_with(
        title,
        x_label,
        y_label,
        points,
        &ChartOptions::default(),
        path,
    )
}

/// [`scatter`] with options (colour groups and their legend, no point labels, size).
pub fn scatter_with(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[(String, f64, f64)],
    opts: &ChartOptions,
    path: &Path,
) -> anyhow::Result<()> {
    let (w, h) = opts.size.unwrap_or((900, 480));
    let mut cv = Canvas::new(w, h);
    cv.clear(WHITE);
    let ok = |q: &&(String, f64, f64)| q.1.is_finite() && q.2.is_finite();
    let xr = finite_range(points.iter().filter(ok).map(|p| p.1));
    let yr = opts
        .y_range
        .or_else(|| finite_range(points.iter().filter(ok).map(|p| p.2)));
    // Room for the labels: widen the fitted ranges a little.
    let pad = |r: Option<(f64, f64)>| {
        r.map(|(a, b)| {
            let m = ((b - a) * 0.05).max(1e-9);
            (a - m, b + m)
        })
    };
    let p = xy_axes(
        &mut cv,
        (0.0, 0.0, w as f32, h as f32),
        title,
        x_label,
        y_label,
        pad(xr),
        if opts.y_range.is_some() { yr } else { pad(yr) },
    );
    for (i, q) in points.iter().enumerate() {
        if !ok(&q) {
            continue;
        }
        let g = opts
            .groups
            .as_ref()
            .and_then(|g| g.get(i).copied())
            .unwrap_or(i);
        let c = series_colour(g);
        let (x, y) = (p.px(q.1), p.py(q.2));
        cv.fill_ellipse(x, y, 3.5, 3.5, c, 0);
        if !opts.no_point_labels {
            // Right of the dot, or left of it where the label would leave the canvas.
            let tw = text_width(&q.0, 1) as f32;
            let lx = if x + 6.0 + tw > w as f32 - 2.0 {
                (x - 6.0 - tw).max(0.0)
            } else {
                x + 6.0
            };
            draw_text(
                &mut cv,
                lx as usize,
                (y as usize).saturating_sub(3),
                &q.0,
                1,
                c,
            );
        }
    }
    let names: Vec<(String, Rgb)> = opts
        .legend
        .iter()
        .enumerate()
        .map(|(i, n)| (n.clone(), series_colour(i)))
        .collect();
    legend(&mut cv, &p, &names);
    save_png(&cv, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let ((lo, hi), t) = nice_ticks(0.13, 0.92, 5);
        assert_eq!((lo, hi), (0.0, 1.0));
        assert_eq!(t.len(), 6);
        assert!((t[1] - 0.2).abs() < 1e-12);
        let ((lo, hi), t) = nice_ticks(-3.0, 47.0, 5);
        assert_eq!((lo, hi), (-10.0, 50.0));
        assert_eq!(t.first().copied(), Some(-10.0));
        // A constant range is widened instead of dividing by zero.
        let ((lo, hi), _) = nice_ticks(5.0, 5.0, 5);
        assert!(lo < 5.0 && hi > 5.0);
        assert_eq!(tick_label(0.25, 0.05), "0.25");
        assert_eq!(tick_label(-1e-17, 0.5), "0.0");
        assert_eq!(tick_label(40.0, 10.0), "40");
    }

    #[test]
    fn charts_draw_their_series() {
        let dir = std::env::temp_dir().join(format!("dyronet-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("test step");
        let p = dir.join("line.png");
        let series = vec![
            (
                "a".to_string(),
                vec![(0.0, 0.0), (1.0, 2.0), (2.0, f64::NAN), (3.0, 1.0)],
            ),
            ("b".to_string(), vec![(0.0, 1.0)]),
        ];
        line_chart("T", "X", "Y", &series, &p).expect("test step");
        let img = image::open(&p).expect("test step").to_rgb8();
        assert_eq!(img.dimensions(), (900, 480));
        let has = |c: Rgb| img.pixels().any(|px| px.0 == c);
        assert!(has(series_colour(0)) && has(series_colour(1)));
        let p = dir.join("scatter.png");
        let pts = vec![
            ("p".to_string(), 1.0, 2.0),
            ("q".to_string(), 3.0, f64::INFINITY),
        ];
        scatter("S", "X", "Y", &pts, &p).expect("test step");
        let img = image::open(&p).expect("test step").to_rgb8();
        assert!(img.pixels().any(|px| px.0 == series_colour(0)));
        // The non-finite point is left out.
        assert!(!img.pixels().any(|px| px.0 == series_colour(1)));
        std::fs::remove_dir_all(&dir).ok();
    }
}
