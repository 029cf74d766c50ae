//! Bar chart, histograms, line charts and scatter plots.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::{
    axis_range, colour, de, finite_range, finite_runs, font, render, ChartOptions, DrawResult,
    Figure, PlotError,
};

/// Series in a legend at most (the rest are drawn but not named).
const LEGEND_MAX: usize = 16;

fn legend_swatch(c: RGBColor) -> impl Fn((i32, i32)) -> Rectangle<(i32, i32)> {
    move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled())
}

// ---------------------------------------------------------------------------------------------
// Bar chart

struct Bars<'a> {
    title: &'a str,
    labels: &'a [String],
    values: &'a [f64],
}

impl Figure for Bars<'_> {
    fn size(&self) -> (u32, u32) {
        (160 + 130 * self.labels.len().max(1) as u32, 440)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        let n = self.labels.len().max(1);
        let vmax = self
            .values
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(1e-9)
            * 1.15;
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, font(20))
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d((0..n).into_segmented(), 0.0..vmax)
            .map_err(de)?;
        let name = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(i) => self.labels.get(*i).cloned().unwrap_or_default(),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&name)
            .y_label_formatter(&|v| format!("{v:.3}"))
            .label_style(font(13))
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(de)?;
        let gap = (root.dim_in_pixel().0 as f64 / n as f64 * 0.18) as u32;
        chart
            .draw_series(self.values.iter().enumerate().map(|(i, &v)| {
                let mut r = Rectangle::new(
                    [
                        (SegmentValue::Exact(i), 0.0),
                        (SegmentValue::Exact(i + 1), v.max(0.0)),
                    ],
                    colour(i).filled(),
                );
                r.set_margin(0, 0, gap, gap);
                r
            }))
            .map_err(de)?;
        let above = font(13).pos(Pos::new(HPos::Center, VPos::Bottom));
        chart
            .draw_series(self.values.iter().enumerate().map(|(i, &v)| {
                Text::new(
                    format!("{v:.4}"),
                    (SegmentValue::CenterOf(i), v.max(0.0) + vmax * 0.01),
                    above.clone(),
                )
            }))
            .map_err(de)?;
        Ok(())
    }
}

/// A bar per label, its value printed on top.
pub fn bar_chart(
    title: &str,
    labels: &[String],
    values: &[f64],
    path: &Path,
) -> Result<(), PlotError> {
    render(
        &Bars {
            title,
            labels,
            values,
        },
        path,
    )
}

// ---------------------------------------------------------------------------------------------
// Histograms

struct Hists<'a> {
    title: &'a str,
    series: &'a [(String, Vec<f64>)],
}

const BINS: usize = 30;

impl Figure for Hists<'_> {
    fn size(&self) -> (u32, u32) {
        (820, 440)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        let (lo, hi) = match finite_range(self.series.iter().flat_map(|s| s.1.iter().copied())) {
            Some((lo, hi)) if hi > lo => (lo, hi),
            Some((v, _)) => (v - 0.5, v + 0.5),
            None => (0.0, 1.0),
        };
        let bw = (hi - lo) / BINS as f64;
        let counts: Vec<Vec<usize>> = self
            .series
            .iter()
            .map(|(_, s)| {
                let mut c = vec![0usize; BINS];
                for &v in s.iter().filter(|v| v.is_finite()) {
                    c[(((v - lo) / bw).floor() as usize).min(BINS - 1)] += 1;
                }
                c
            })
            .collect();
        let cmax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, font(20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(lo..hi, 0.0..cmax * 1.1)
            .map_err(de)?;
        chart
            .configure_mesh()
            .x_desc("ms")
            .y_desc("count")
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(font(13))
            .axis_desc_style(font(14))
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(de)?;
        let k = self.series.len().max(1) as f64;
        for (si, ((name, s), c)) in self.series.iter().zip(&counts).enumerate() {
            let col = colour(si);
            let rects = c.iter().enumerate().filter(|(_, &n)| n > 0).map(|(b, &n)| {
                let x0 = lo + bw * (b as f64 + si as f64 / k);
                Rectangle::new([(x0, 0.0), (x0 + bw / k, n as f64)], col.filled())
            });
            let mut sorted: Vec<f64> = s.iter().copied().filter(|v| v.is_finite()).collect();
            sorted.sort_by(f64::total_cmp);
            let med = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
            let ann = chart.draw_series(rects).map_err(de)?;
            if si < LEGEND_MAX {
                ann.label(format!("{name} (median {med:.1} ms)"))
                    .legend(legend_swatch(col));
            }
        }
        if !self.series.is_empty() {
            series_labels(&mut chart)?;
        }
        Ok(())
    }
}

/// Overlaid histograms of samples (milliseconds, 30 bins over the common range), one colour per
/// series, side by side within a bin, with a legend giving each series' median.
pub fn histograms(
    title: &str,
    series: &[(String, Vec<f64>)],
    path: &Path,
) -> Result<(), PlotError> {
    render(&Hists { title, series }, path)
}

fn series_labels<'a, DB: DrawingBackend + 'a, X: Ranged, Y: Ranged>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
) -> DrawResult {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.7))
        .border_style(RGBColor(170, 170, 170))
        .label_font(font(13))
        .draw()
        .map_err(de)
}

// ---------------------------------------------------------------------------------------------
// Line charts

/// One panel of a line figure: a title, axis labels and named series of (x, y) points.
#[derive(Debug, Clone, Default)]
pub struct LinePanel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Draw one panel into `area`. Points with a non-finite coordinate break the line; a stretch of
/// one point is drawn as a dot.
fn draw_line_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &LinePanel,
    opts: &ChartOptions,
) -> DrawResult {
    let xr = finite_range(p.series.iter().flat_map(|s| s.1.iter().map(|q| q.0)));
    let yr = opts
        .y_range
        .or_else(|| finite_range(p.series.iter().flat_map(|s| s.1.iter().map(|q| q.1))));
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, font(17))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(70)
        .build_cartesian_2d(
            axis_range(xr, 0.0),
            axis_range(yr, if opts.y_range.is_some() { 0.0 } else { 0.03 }),
        )
        .map_err(de)?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .label_style(font(12))
        .axis_desc_style(font(14))
        .light_line_style(WHITE)
        .bold_line_style(RGBColor(225, 225, 225))
        .draw()
        .map_err(de)?;
    let mut named = false;
    for (si, (name, pts)) in p.series.iter().enumerate() {
        let c = colour(si);
        for (k, run) in finite_runs(pts).into_iter().enumerate() {
            let ann = if run.len() == 1 {
                chart
                    .draw_series(std::iter::once(Circle::new(run[0], 3, c.filled())))
                    .map_err(de)?
            } else {
                chart
                    .draw_series(LineSeries::new(run, c.stroke_width(2)))
                    .map_err(de)?
            };
            if k == 0 && si < LEGEND_MAX {
                ann.label(name.as_str()).legend(legend_swatch(c));
                named = true;
            }
        }
    }
    if named {
        series_labels(&mut chart)?;
    }
    Ok(())
}

struct Lines<'a> {
    title: &'a str,
    panels: &'a [LinePanel],
    panel_size: (u32, u32),
    opts: &'a ChartOptions,
}

const TITLE_H: u32 = 36;

impl Figure for Lines<'_> {
    fn size(&self) -> (u32, u32) {
        let head = if self.title.is_empty() { 0 } else { TITLE_H };
        (
            self.panel_size.0,
            head + self.panel_size.1 * self.panels.len().max(1) as u32,
        )
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        let body = if self.title.is_empty() {
            root.clone()
        } else {
            root.titled(self.title, font(22)).map_err(de)?
        };
        for (area, p) in body
            .split_evenly((self.panels.len().max(1), 1))
            .iter()
            .zip(self.panels)
        {
            draw_line_panel(area, p, self.opts)?;
        }
        Ok(())
    }
}

/// Line panels stacked top to bottom under one title (none when `title` is empty), each
/// `panel_size` pixels; see [`LinePanel`].
pub fn line_panels(
    title: &str,
    panels: &[LinePanel],
    panel_size: (u32, u32),
    path: &Path,
) -> Result<(), PlotError> {
    render(
        &Lines {
            title,
            panels,
            panel_size,
            opts: &ChartOptions::default(),
        },
        path,
    )
}

/// A line chart: one coloured line per named series of (x, y) points, numbered axes, a legend.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    path: &Path,
) -> Result<(), PlotError> {
    line_chart_with(
        title,
        x_label,
        y_label,
        series,
        &ChartOptions::default(),
        path,
    )
}

/// [`line_chart`] with options (size, fixed y range).
pub fn line_chart_with(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    opts: &ChartOptions,
    path: &Path,
) -> Result<(), PlotError> {
    let panel = LinePanel {
        title: title.to_string(),
        x_label: x_label.to_string(),
        y_label: y_label.to_string(),
        series: series.to_vec(),
    };
    render(
        &Lines {
            title: "",
            panels: std::slice::from_ref(&panel),
            panel_size: opts.size.unwrap_or((900, 480)),
            opts,
        },
        path,
    )
}

// ---------------------------------------------------------------------------------------------
// Scatter

struct Scatter<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    points: &'a [(String, f64, f64)],
    opts: &'a ChartOptions,
}

impl Figure for Scatter<'_> {
    fn size(&self) -> (u32, u32) {
        self.opts.size.unwrap_or((900, 480))
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        let ok = |q: &&(String, f64, f64)| q.1.is_finite() && q.2.is_finite();
        let xr = finite_range(self.points.iter().filter(ok).map(|p| p.1));
        let yr = self
            .opts
            .y_range
            .or_else(|| finite_range(self.points.iter().filter(ok).map(|p| p.2)));
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, font(20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(70)
            .build_cartesian_2d(
                axis_range(xr, 0.06),
                axis_range(
                    yr,
                    if self.opts.y_range.is_some() {
                        0.0
                    } else {
                        0.06
                    },
                ),
            )
            .map_err(de)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .label_style(font(12))
            .axis_desc_style(font(14))
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(de)?;
        let group = |i: usize| {
            self.opts
                .groups
                .as_ref()
                .and_then(|g| g.get(i).copied())
                .unwrap_or(i)
        };
        let labels = !self.opts.no_point_labels;
        let dot = |i: usize, q: &(String, f64, f64)| {
            let c = colour(group(i));
            let e = EmptyElement::at((q.1, q.2)) + Circle::new((0, 0), 4, c.filled());
            let text = if labels { q.0.as_str() } else { "" };
            let style = TextStyle {
                color: c.to_backend_color(),
                ..font(12)
            };
            e + Text::new(text.to_string(), (7, -7), style)
        };
        // One series per legend group (so that the legend names them), then the ungrouped rest.
        let mut named = false;
        for (g, name) in self.opts.legend.iter().enumerate() {
            let members = self
                .points
                .iter()
                .enumerate()
                .filter(|(i, q)| ok(q) && group(*i) == g);
            let ann = chart
                .draw_series(members.map(|(i, q)| dot(i, q)))
                .map_err(de)?;
            if g < LEGEND_MAX {
                ann.label(name.as_str()).legend(legend_swatch(colour(g)));
                named = true;
            }
        }
        let rest = self
            .points
            .iter()
            .enumerate()
            .filter(|(i, q)| ok(q) && group(*i) >= self.opts.legend.len());
        chart
            .draw_series(rest.map(|(i, q)| dot(i, q)))
            .map_err(de)?;
        if named {
            series_labels(&mut chart)?;
        }
        Ok(())
    }
}

/// A scatter plot of labelled points `(label, x, y)`: a dot per point with its label beside it,
/// numbered axes. Points with a non-finite coordinate are left out.
pub fn scatter(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[(String, f64, f64)],
    path: &Path,
) -> Result<(), PlotError> {
    scatter_with(
        title,
        x_label,
        y_label,
        points,
        &ChartOptions::default(),
        path,
    )
}

/// [`scatter`] with options (colour groups and their legend, no point labels, size, y range).
pub fn scatter_with(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[(String, f64, f64)],
    opts: &ChartOptions,
    path: &Path,
) -> Result<(), PlotError> {
    render(
        &Scatter {
            title,
            x_label,
            y_label,
            points,
            opts,
        },
        path,
    )
}
