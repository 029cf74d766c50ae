//! The branch choice of a streaming run over time, per sequence, against its motion state and
//! ego speed.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::{colour, de, finite_runs, font, render, DrawResult, Figure, PlotError};

/// One row of [`timeline`]: a sequence, its per-frame motion state, and the processed frames
/// with the branch chosen for each.
#[derive(Debug, Clone, Default)]
pub struct TimelineRow {
    pub label: String,
    /// Motion state per frame ("stop", "straight", "turning"; anything else is drawn grey).
    pub motion: Vec<String>,
    /// Ego speed per frame (m/s; NaN where unknown), drawn as a curve under the motion band.
    pub speed: Vec<f64>,
    /// `(frame, branch index)` of every processed frame.
    pub chosen: Vec<(usize, usize)>,
}

const MOTIONS: [&str; 3] = ["stop", "straight", "turning"];

fn motion_colour(m: &str) -> RGBColor {
    match m {
        "stop" => RGBColor(150, 150, 150),
        "straight" => RGBColor(120, 190, 120),
        "turning" => RGBColor(230, 160, 60),
        _ => RGBColor(220, 220, 220),
    }
}

/// Lane positions on the y axis: branch `b` at `b + 0.5`, the motion band at -0.55, the speed
/// curve in -1.9..-1.1.
const MOTION_Y: f64 = -0.55;
const SPEED_Y: f64 = -1.5;

struct Timeline<'a> {
    title: &'a str,
    branches: &'a [String],
    rows: &'a [TimelineRow],
}

const FOOT_H: u32 = 34;

impl Timeline<'_> {
    fn row_h(&self) -> u32 {
        90 + 24 * self.branches.len() as u32
    }
    fn vmax(&self) -> f64 {
        self.rows
            .iter()
            .flat_map(|r| r.speed.iter().copied())
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
    }

    fn draw_row<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        area: &DrawingArea<DB, Shift>,
        r: &TimelineRow,
        vmax: f64,
    ) -> DrawResult {
        let nb = self.branches.len();
        let n = r.motion.len().max(r.speed.len()).max(1) as f64;
        let mut chart = ChartBuilder::on(area)
            .caption(&r.label, font(15))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(110)
            .build_cartesian_2d(0.0..n, -2.0..nb as f64)
            .map_err(de)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .disable_y_mesh()
            .y_label_formatter(&|_| String::new())
            .x_label_formatter(&|v| format!("{v:.0}"))
            .label_style(font(12))
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(de)?;
        // Lane names left of the axis, in the root's pixels.
        let mut lanes = vec![
            (SPEED_Y, "ego speed".to_string()),
            (MOTION_Y, "motion".to_string()),
        ];
        lanes.extend(
            self.branches
                .iter()
                .enumerate()
                .map(|(b, n)| (b as f64 + 0.5, n.clone())),
        );
        let right = font(12).pos(Pos::new(HPos::Right, VPos::Center));
        for (y, name) in lanes {
            let (px, py) = chart.backend_coord(&(0.0, y));
            root.draw(&Text::new(name, (px - 8, py), right.clone()))
                .map_err(de)?;
        }
        // A tick per processed frame in its branch's lane.
        chart
            .draw_series(r.chosen.iter().map(|&(f, b)| {
                let x = f as f64;
                Rectangle::new(
                    [(x, b as f64 + 0.15), (x + 1.0, b as f64 + 0.85)],
                    colour(b).filled(),
                )
            }))
            .map_err(de)?;
        // The motion band, one rectangle per stretch of one state.
        let mut spans: Vec<(usize, usize, &str)> = Vec::new();
        for (f, m) in r.motion.iter().enumerate() {
            match spans.last_mut() {
                Some(s) if s.2 == m.as_str() && s.1 == f => s.1 = f + 1,
                _ => spans.push((f, f + 1, m.as_str())),
            }
        }
        chart
            .draw_series(spans.iter().map(|&(a, b, m)| {
                Rectangle::new(
                    [(a as f64, MOTION_Y - 0.3), (b as f64, MOTION_Y + 0.3)],
                    motion_colour(m).filled(),
                )
            }))
            .map_err(de)?;
        // The ego speed on one scale for every row: 0 at -1.9, vmax at -1.1.
        if vmax > 0.0 {
            let pts: Vec<(f64, f64)> = r
                .speed
                .iter()
                .enumerate()
                .map(|(f, &v)| (f as f64 + 0.5, SPEED_Y - 0.4 + 0.8 * v / vmax))
                .collect();
            for run in finite_runs(&pts) {
                chart
                    .draw_series(LineSeries::new(run, BLACK.stroke_width(1)))
                    .map_err(de)?;
            }
        }
        Ok(())
    }

    fn draw_footer<DB: DrawingBackend>(
        &self,
        foot: &DrawingArea<DB, Shift>,
        vmax: f64,
    ) -> DrawResult {
        let y = 12;
        foot.draw(&Text::new("motion state:", (10, y - 2), font(13)))
            .map_err(de)?;
        let mut x = 110;
        for m in MOTIONS {
            foot.draw(&Rectangle::new(
                [(x, y), (x + 14, y + 10)],
                motion_colour(m).filled(),
            ))
            .map_err(de)?;
            foot.draw(&Text::new(m, (x + 18, y - 2), font(13)))
                .map_err(de)?;
            x += 100;
        }
        let mut note = "x: frame index".to_string();
        if vmax > 0.0 {
            note += &format!("; speed curve top = {vmax:.1} m/s");
        }
        foot.draw(&Text::new(note, (x + 20, y - 2), font(13)))
            .map_err(de)
    }
}

impl Figure for Timeline<'_> {
    fn size(&self) -> (u32, u32) {
        (
            960,
            40 + self.row_h() * self.rows.len().max(1) as u32 + FOOT_H,
        )
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        let body = root.titled(self.title, font(20)).map_err(de)?;
        let h = body.dim_in_pixel().1;
        let (rows_area, foot) = body.split_vertically(h.saturating_sub(FOOT_H));
        let vmax = self.vmax();
        for (area, r) in rows_area
            .split_evenly((self.rows.len().max(1), 1))
            .iter()
            .zip(self.rows)
        {
            self.draw_row(root, area, r, vmax)?;
        }
        self.draw_footer(&foot, vmax)
    }
}

/// Per sequence: a tick per processed frame in the lane of its branch, under it a band coloured by
/// motion state (stop / straight / turning), under that the ego speed (one scale for every row,
/// its maximum printed below).
pub fn timeline(
    title: &str,
    branches: &[String],
    rows: &[TimelineRow],
    path: &Path,
) -> Result<(), PlotError> {
    render(
        &Timeline {
            title,
            branches,
            rows,
        },
        path,
    )
}
