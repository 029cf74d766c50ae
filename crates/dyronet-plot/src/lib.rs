//! The charts of the dyronet tools: bar charts, overlaid histograms, line charts (one panel or
//! several stacked), labelled scatter plots and the branch-choice timeline of a streaming run;
//! and annotated camera frames ([`frame`]: detection boxes with class names and scores, caption
//! bands with the branch, latency and deadline state).
//!
//! Every chart is drawn with [`plotters`] and written as PNG or SVG, chosen by the output path's
//! extension (`.png` / `.svg`, any case). Text is set in DejaVu Sans, embedded in the library and
//! rasterised by `ab_glyph`: no system font or font library is needed at build or run time (SVG
//! files name the family `sans-serif` and leave the glyphs to the viewer). Framework-free.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

mod charts;
pub mod frame;
mod timeline;

pub use charts::{
    bar_chart, histograms, line_chart, line_chart_with, line_panels, scatter, scatter_with,
    LinePanel,
};
pub use timeline::{timeline, TimelineRow};

/// DejaVu Sans (Bitstream Vera / DejaVu licence, `fonts/LICENSE-DejaVu`).
static DEJAVU_SANS: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// The family every text of the charts is set in.
const FAMILY: &str = "sans-serif";

/// A chart that could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: unknown chart format (the file name must end in .png or .svg)", path.display())]
    Format { path: PathBuf },
    #[error("the embedded font cannot be read")]
    Font,
    #[error("{}: cannot draw the chart: {message}", path.display())]
    Draw { path: PathBuf, message: String },
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {} as PNG", path.display())]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{}: {width}x{height} RGB needs {} bytes, got {got}", path.display(), (*width as usize) * (*height as usize) * 3)]
    Size {
        path: PathBuf,
        width: u32,
        height: u32,
        got: usize,
    },
}

/// The output format of a chart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Png,
    Svg,
}

impl Format {
    /// The format `path`'s extension names.
    pub fn of(path: &Path) -> Result<Format, PlotError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => Err(PlotError::Format {
                path: path.to_path_buf(),
            }),
        }
    }
}

/// Ten distinguishable series colours (matplotlib's tab10).
pub const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The colour of series (or group) `i`, as 8-bit RGB.
pub fn series_colour(i: usize) -> [u8; 3] {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    [r, g, b]
}

fn colour(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// Optional settings of [`line_chart_with`], [`line_panels`] and [`scatter_with`]; `Default`
/// gives what [`line_chart`] and [`scatter`] draw.
#[derive(Debug, Clone, Default)]
pub struct ChartOptions {
    /// Image size in pixels (default 900 x 480; per panel for [`line_panels`]).
    pub size: Option<(u32, u32)>,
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

/// Drawing errors of any backend, as text (the backends' error types differ).
type DrawResult = Result<(), String>;

fn de<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// The text style of the charts at `size` pixels.
fn font(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&BLACK)
}

/// Registers the embedded font with plotters once.
fn ensure_font() -> Result<(), PlotError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, DEJAVU_SANS).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// Something drawn on a whole image of a fixed size, on any backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult;
}

/// Draw `fig` and write it to `path` in the format its extension names.
fn render(fig: &impl Figure, path: &Path) -> Result<(), PlotError> {
    let format = Format::of(path)?;
    ensure_font()?;
    let (w, h) = fig.size();
    let draw_err = |message: String| PlotError::Draw {
        path: path.to_path_buf(),
        message,
    };
    match format {
        Format::Png => {
            let mut buf = vec![255u8; w as usize * h as usize * 3];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                root.fill(&WHITE).map_err(de).map_err(draw_err)?;
                fig.draw(&root).map_err(draw_err)?;
                root.present().map_err(de).map_err(draw_err)?;
            }
            save_rgb_png(w, h, buf, path)
        }
        Format::Svg => {
            let mut text = String::new();
            {
                let root = SVGBackend::with_string(&mut text, (w, h)).into_drawing_area();
                root.fill(&WHITE).map_err(de).map_err(draw_err)?;
                fig.draw(&root).map_err(draw_err)?;
                root.present().map_err(de).map_err(draw_err)?;
            }
            std::fs::write(path, text).map_err(|source| PlotError::Write {
                path: path.to_path_buf(),
                source,
            })
        }
    }
}

/// Write an 8-bit RGB image (`width * height * 3` bytes, row-major) as PNG: the drawn frames of
/// the tools (detection boxes on a camera image) go out through here.
pub fn save_rgb_png(
    width: u32,
    height: u32,
    rgb: impl Into<Vec<u8>>,
    path: &Path,
) -> Result<(), PlotError> {
    let rgb = rgb.into();
    let got = rgb.len();
    let img = image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| PlotError::Size {
        path: path.to_path_buf(),
        width,
        height,
        got,
    })?;
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| PlotError::Encode {
            path: path.to_path_buf(),
            source,
        })
}

/// Range of the finite values of `v` (`None` when there are none).
fn finite_range(v: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    v.filter(|x| x.is_finite()).fold(None, |r, x| match r {
        None => Some((x, x)),
        Some((a, b)) => Some((a.min(x), b.max(x))),
    })
}

/// A drawable axis range: `(0, 1)` for none, widened when empty, padded by `pad` of its width.
fn axis_range(r: Option<(f64, f64)>, pad: f64) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = r.unwrap_or((0.0, 1.0));
    if hi - lo < 1e-12 * lo.abs().max(1.0) {
        let m = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= m;
        hi += m;
    }
    let m = (hi - lo) * pad;
    (lo - m)..(hi + m)
}

/// The maximal runs of consecutive points with finite coordinates (a non-finite point breaks a
/// line).
fn finite_runs(pts: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for &p in pts {
        if p.0.is_finite() && p.1.is_finite() {
            if let Some(r) = runs.last_mut() {
                r.push(p);
            }
        } else if runs.last().is_some_and(|r| !r.is_empty()) {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

#[cfg(test)]
mod tests;
