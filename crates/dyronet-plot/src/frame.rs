//! Annotated camera frames: detection boxes labelled with class name and score, and caption
//! bands (the branch that ran, its latency, the deadline state of a streaming output), drawn on
//! an 8-bit RGB image in place. `dyronet detect --draw / --save-video`, `dyronet stream run
//! --save-video` and `dyronet demo` draw their frames through here.
//!
//! Text is set in the embedded DejaVu Sans (as every chart); labels sit on a filled tab in the
//! box's colour above the box (inside it when the box touches the top edge), as YOLOX's and
//! Ultralytics' visualisers place them.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::{de, ensure_font, PlotError};

/// One box to draw, in the frame's pixel coordinates (left, top, right, bottom; any part of it
/// may lie outside the frame: it is clipped).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameBox {
    pub ltrb: [f64; 4],
    /// Selects the colour ([`box_colour`]).
    pub class: usize,
    /// The tab's text, e.g. `car 0.87`; empty draws no tab.
    pub label: String,
}

/// Which edge of the frame a caption band is drawn along.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    Top,
    Bottom,
}

/// A line of text on a dark band across the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Caption {
    pub text: String,
    pub edge: Edge,
    /// The text colour (white for plain information; the streaming tools colour the deadline
    /// state: green on time, amber one frame late, red later).
    pub colour: [u8; 3],
}

impl Caption {
    pub fn new(text: impl Into<String>, edge: Edge) -> Self {
        Self {
            text: text.into(),
            edge,
            colour: [255, 255, 255],
        }
    }
    pub fn with_colour(mut self, colour: [u8; 3]) -> Self {
        self.colour = colour;
        self
    }
}

/// An 8-bit RGB frame (`width * height * 3` bytes, row-major).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl RgbFrame {
    /// From interleaved BGR bytes (the decoders' order, as OpenCV's).
    pub fn from_bgr(width: u32, height: u32, bgr: &[u8]) -> Result<Self, PlotError> {
        check_len(width, height, bgr.len())?;
        let mut rgb = Vec::with_capacity(bgr.len());
        for p in bgr.chunks_exact(3) {
            rgb.extend_from_slice(&[p[2], p[1], p[0]]);
        }
        Ok(Self { width, height, rgb })
    }

    /// Draw `boxes` and then `captions` on the frame ([`annotate_rgb`]).
    pub fn annotate(&mut self, boxes: &[FrameBox], captions: &[Caption]) -> Result<(), PlotError> {
        annotate_rgb(&mut self.rgb, self.width, self.height, boxes, captions)
    }
}

fn check_len(width: u32, height: u32, got: usize) -> Result<(), PlotError> {
    if width == 0 || height == 0 || got != width as usize * height as usize * 3 {
        return Err(PlotError::Size {
            path: "<frame>".into(),
            width,
            height,
            got,
        });
    }
    Ok(())
}

/// Twenty box colours, bright enough to read on road scenes; class `i` gets colour `i % 20`
/// (the first eight are the synthetic world's class colours of `data preview`).
pub const BOX_COLOURS: [[u8; 3]; 20] = [
    [255, 60, 60],
    [255, 160, 0],
    [0, 220, 255],
    [255, 0, 255],
    [255, 255, 0],
    [90, 130, 255],
    [0, 255, 110],
    [255, 255, 255],
    [255, 128, 128],
    [170, 255, 0],
    [0, 160, 160],
    [200, 120, 255],
    [255, 200, 150],
    [120, 200, 255],
    [160, 255, 200],
    [255, 100, 180],
    [210, 210, 0],
    [255, 140, 80],
    [130, 130, 255],
    [0, 255, 255],
];

/// The colour of class `class`.
pub fn box_colour(class: usize) -> [u8; 3] {
    BOX_COLOURS[class % BOX_COLOURS.len()]
}

/// Black or white, whichever reads better on `bg` (by its luma).
fn ink_on(bg: [u8; 3]) -> RGBColor {
    let luma = 0.299 * f64::from(bg[0]) + 0.587 * f64::from(bg[1]) + 0.114 * f64::from(bg[2]);
    if luma > 140.0 {
        BLACK
    } else {
        WHITE
    }
}

/// The text height for a frame `height` pixels tall: 11 px at 320 rows, growing with the frame.
fn text_px(height: u32) -> u32 {
    (height / 29).clamp(11, 48)
}

/// Draw `boxes` (2-pixel outlines, 3 from 720 rows, with their label tabs) and then `captions`
/// (bands of text: the top ones stacked downwards from the top edge, the bottom ones upwards)
/// on `rgb` in place.
pub fn annotate_rgb(
    rgb: &mut [u8],
    width: u32,
    height: u32,
    boxes: &[FrameBox],
    captions: &[Caption],
) -> Result<(), PlotError> {
    check_len(width, height, rgb.len())?;
    ensure_font()?;
    let err = |message: String| PlotError::Draw {
        path: "<frame>".into(),
        message,
    };
    let px = text_px(height);
    let font = (crate::FAMILY, px).into_font();
    let stroke = if height >= 720 { 3 } else { 2 };
    let root = BitMapBackend::with_buffer(rgb, (width, height)).into_drawing_area();
    let (w, h) = (i64::from(width), i64::from(height));
    let clip = |v: f64, hi: i64| (v.round() as i64).clamp(-1, hi) as i32;
    for b in boxes {
        let [l, t, r, bo] = b.ltrb;
        if ![l, t, r, bo].iter().all(|v| v.is_finite()) {
            continue;
        }
        let (x0, y0, x1, y1) = (clip(l, w), clip(t, h), clip(r, w), clip(bo, h));
        if x1 <= x0 || y1 <= y0 {
            continue;
        }
        let c = box_colour(b.class);
        let col = RGBColor(c[0], c[1], c[2]);
        root.draw(&Rectangle::new(
            [(x0, y0), (x1, y1)],
            col.stroke_width(stroke),
        ))
        .map_err(de)
        .map_err(err)?;
        if b.label.is_empty() {
            continue;
        }
        let (tw, th) = root
            .estimate_text_size(&b.label, &TextStyle::from(font.clone()))
            .map_err(de)
            .map_err(err)?;
        let (tw, th) = (tw as i32 + 4, th as i32 + 2);
        // Above the box, or inside it when there is no room above.
        let ty = if y0 - th >= 0 { y0 - th } else { y0.max(0) };
        let tx = x0.clamp(0, (width as i32 - tw).max(0));
        root.draw(&Rectangle::new(
            [(tx, ty), (tx + tw, ty + th)],
            col.filled(),
        ))
        .map_err(de)
        .map_err(err)?;
        root.draw(&Text::new(
            b.label.as_str(),
            (tx + 2, ty + 1),
            font.clone().color(&ink_on(c)),
        ))
        .map_err(de)
        .map_err(err)?;
    }
    let band = px as i32 + 6;
    let (mut top, mut bottom) = (0i32, height as i32);
    for c in captions {
        let y = match c.edge {
            Edge::Top => {
                top += band;
                top - band
            }
            Edge::Bottom => {
                bottom -= band;
                bottom
            }
        };
        root.draw(&Rectangle::new(
            [(0, y), (width as i32, y + band)],
            RGBColor(0, 0, 0).mix(0.65).filled(),
        ))
        .map_err(de)
        .map_err(err)?;
        let [r, g, bl] = c.colour;
        root.draw(&Text::new(
            c.text.as_str(),
            (4, y + band / 2),
            font.clone()
                .color(&RGBColor(r, g, bl))
                .pos(Pos::new(HPos::Left, VPos::Center)),
        ))
        .map_err(de)
        .map_err(err)?;
    }
    root.present().map_err(de).map_err(err)?;
    Ok(())
}

/// The caption colour of a streaming output `frames_late` frames after the deadline (an output
/// computed on frame k is on time when it is shown from frame k + 1, the first frame after it
/// was taken): green on time, amber one frame late, red later.
pub fn deadline_colour(frames_late: usize) -> [u8; 3] {
    match frames_late {
        0 => [80, 255, 120],
        1 => [255, 200, 0],
        _ => [255, 80, 80],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn px(f: &RgbFrame, x: u32, y: u32) -> [u8; 3] {
        let i = (y * f.width + x) as usize * 3;
        [f.rgb[i], f.rgb[i + 1], f.rgb[i + 2]]
    }

    fn grey(w: u32, h: u32) -> RgbFrame {
        RgbFrame {
            width: w,
            height: h,
            rgb: vec![40; (w * h * 3) as usize],
        }
    }

    #[test]
    fn from_bgr_swaps_the_channels() {
        let f = RgbFrame::from_bgr(2, 1, &[1, 2, 3, 4, 5, 6]).expect("draw");
        assert_eq!(f.rgb, vec![3, 2, 1, 6, 5, 4]);
        assert!(RgbFrame::from_bgr(2, 2, &[0; 6]).is_err());
    }

    #[test]
    fn a_box_is_outlined_in_its_class_colour_with_a_tab_above() {
        let mut f = grey(200, 160);
        let b = FrameBox {
            ltrb: [50.0, 60.0, 150.0, 120.0],
            class: 2,
            label: "car 0.87".into(),
        };
        f.annotate(&[b], &[]).expect("draw");
        let c = box_colour(2);
        assert_eq!(c, [0, 220, 255]);
        // The outline: left edge and bottom edge pixels.
        assert_eq!(px(&f, 50, 90), c);
        assert_eq!(px(&f, 100, 120), c);
        // Inside the box and far outside it: untouched.
        assert_eq!(px(&f, 100, 90), [40, 40, 40]);
        assert_eq!(px(&f, 10, 150), [40, 40, 40]);
        // The tab above the top-left corner is filled with the box colour (text pixels aside):
        // most of its pixels are the colour.
        let tab: Vec<[u8; 3]> = (51..60)
            .flat_map(|x| (50..59).map(move |y| (x, y)))
            .map(|(x, y)| px(&f, x, y))
            .collect();
        let filled = tab.iter().filter(|p| **p == c).count();
        assert!(
            filled > tab.len() / 3,
            "{filled} of {} tab pixels in the box colour",
            tab.len()
        );
        // Some text was drawn on the tab in black ink (the colour is light).
        let mut dark = 0;
        for y in 45..60 {
            for x in 50..110 {
                let p = px(&f, x, y);
                if p[0] < 60 && p[1] < 90 && p[2] < 90 && p != [40, 40, 40] {
                    dark += 1;
                }
            }
        }
        assert!(dark > 5, "no label text drawn ({dark} dark pixels)");
    }

    #[test]
    fn boxes_outside_the_frame_or_empty_are_skipped_and_edges_clipped() {
        let mut f = grey(64, 48);
        let boxes = [
            FrameBox {
                ltrb: [-500.0, -500.0, -400.0, -400.0],
                class: 0,
                label: "x".into(),
            },
            FrameBox {
                ltrb: [10.0, 10.0, 10.0, 30.0],
                class: 0,
                label: String::new(),
            },
            FrameBox {
                ltrb: [f64::NAN, 0.0, 5.0, 5.0],
                class: 0,
                label: String::new(),
            },
        ];
        f.annotate(&boxes, &[]).expect("draw");
        assert!(
            f.rgb.iter().all(|&v| v == 40),
            "nothing should have been drawn"
        );
        // A box larger than the frame is drawn along the frame's edges without panicking.
        let big = FrameBox {
            ltrb: [-10.0, 5.0, 1e9, 40.0],
            class: 1,
            label: String::new(),
        };
        f.annotate(&[big], &[]).expect("draw");
        assert_eq!(px(&f, 30, 5), box_colour(1));
    }

    #[test]
    fn captions_darken_bands_at_their_edges() {
        let mut f = RgbFrame {
            width: 120,
            height: 200,
            rgb: vec![200; 120 * 200 * 3],
        };
        let caps = [
            Caption::new("", Edge::Top),
            Caption::new("", Edge::Bottom).with_colour(deadline_colour(2)),
        ];
        f.annotate(&[], &caps).expect("draw");
        let band = text_px(200) + 6;
        // 65 % black over 200: 70.
        let dark = |p: [u8; 3]| p.iter().all(|&v| (60..=80).contains(&v));
        assert!(dark(px(&f, 60, 1)), "{:?}", px(&f, 60, 1));
        assert!(dark(px(&f, 60, 199)));
        assert_eq!(px(&f, 60, band + 2), [200, 200, 200]);
        assert_eq!(px(&f, 60, 200 - band - 2), [200, 200, 200]);
    }

    #[test]
    fn a_wrong_buffer_size_is_an_error() {
        let mut v = vec![0u8; 10];
        assert!(matches!(
            annotate_rgb(&mut v, 4, 4, &[], &[]),
            Err(PlotError::Size { .. })
        ));
    }
}
