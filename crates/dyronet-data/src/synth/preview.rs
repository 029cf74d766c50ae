//! `dyronet data preview`: a contact sheet of a few frames of one sequence with their boxes drawn
//! in class colours and the per-frame metadata printed under each frame.

use std::path::{Path, PathBuf};

use super::font::{draw_text, text_width, GLYPH_H};
use super::raster::{Canvas, Rgb};
use super::{annotation_path, tracking_root, SynthError, CATEGORIES};
use crate::coco::CocoGt;

/// Box colour of each category id 0..7.
pub const CLASS_COLOURS: [Rgb; 8] = [
    [255, 60, 60],
    [255, 160, 0],
    [0, 220, 255],
    [255, 0, 255],
    [255, 255, 0],
    [90, 130, 255],
    [0, 255, 110],
    [255, 255, 255],
];

/// Box colour of any category id: [`CLASS_COLOURS`] for 0..7, then distinct hues (nuScenes-H has
/// 23 classes).
pub fn class_colour(id: i64) -> Rgb {
    if let Some(c) = usize::try_from(id).ok().and_then(|i| CLASS_COLOURS.get(i)) {
        return *c;
    }
    // Golden-ratio hue steps, full saturation and value.
    let h = (id.unsigned_abs() as f64 * 0.618_033_988_75).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let q = |v: f64| (80.0 + 175.0 * v) as u8;
    [q(r), q(g), q(b)]
}

/// What to preview.
#[derive(Debug, Clone)]
pub struct PreviewOptions {
    pub split: String,
    /// Sequence index (`sid`) within the split.
    pub sequence: usize,
    pub frames: usize,
    pub tile_width: usize,
}

/// What was drawn.
#[derive(Debug, Clone)]
pub struct PreviewInfo {
    pub frames: usize,
    pub boxes: usize,
    pub sequence_name: String,
}

/// Downscale (or upscale) an RGB image to `tw` x `th` by averaging each target pixel's footprint.
fn resize(src: &[u8], sw: usize, sh: usize, tw: usize, th: usize) -> Vec<u8> {
    let mut out = vec![0u8; 3 * tw * th];
    for ty in 0..th {
        let y0 = ty * sh / th;
        let y1 = ((ty + 1) * sh / th).max(y0 + 1).min(sh);
        for tx in 0..tw {
            let x0 = tx * sw / tw;
            let x1 = ((tx + 1) * sw / tw).max(x0 + 1).min(sw);
            let mut acc = [0u32; 3];
            for y in y0..y1 {
                for x in x0..x1 {
                    let p = 3 * (y * sw + x);
                    for c in 0..3 {
                        acc[c] += src[p + c] as u32;
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            let q = 3 * (ty * tw + tx);
            for c in 0..3 {
                out[q + c] = (acc[c] / n) as u8;
            }
        }
    }
    out
}

fn field(extra: &serde_json::Map<String, serde_json::Value>, k: &str) -> Option<String> {
    extra.get(k).map(|v| match v {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Number(n) => n
            .as_f64()
            .map_or_else(|| n.to_string(), |f| format!("{f:.1}")),
        other => other.to_string(),
    })
}

/// Render the preview of one sequence of `root` to `out` (PNG).
pub fn write_preview(
    root: &Path,
    opts: &PreviewOptions,
    out: &Path,
) -> Result<PreviewInfo, SynthError> {
    let ann = annotation_path(root, &opts.split);
    let origin = ann.display().to_string();
    let gt = CocoGt::read(&ann)?;
    let by_seq = gt.frames_by_sequence(&origin)?;
    let Some(frames) = by_seq.get(opts.sequence) else {
        return Err(SynthError::Preview(format!(
            "{origin}: there is no sequence {} (the split has {} sequences, 0..{})",
            opts.sequence,
            by_seq.len(),
            by_seq.len().saturating_sub(1)
        )));
    };
    if frames.is_empty() {
        return Err(SynthError::Preview(format!(
            "{origin}: sequence {} has no frames",
            opts.sequence
        )));
    }
    if opts.frames == 0 || opts.tile_width < 32 {
        return Err(SynthError::Preview(
            "--frames must be at least 1 and --tile-width at least 32".into(),
        ));
    }
    let seq_name = gt
        .sequences
        .as_ref()
        .and_then(|s| s.get(opts.sequence))
        .cloned()
        .unwrap_or_default();
    let seq_dir = gt
        .seq_dirs
        .as_ref()
        .and_then(|s| s.get(opts.sequence))
        .cloned()
        .ok_or_else(|| {
            SynthError::Preview(format!(
                "{origin}: no seq_dirs entry for sequence {}",
                opts.sequence
            ))
        })?;
    let n = opts.frames.min(frames.len());
    let picks: Vec<usize> = (0..n)
        .map(|i| {
            if n == 1 {
                frames[0]
            } else {
                frames[i * (frames.len() - 1) / (n - 1)]
            }
        })
        .collect();
    let mut boxes_of: std::collections::HashMap<i64, Vec<usize>> = Default::default();
    for (k, a) in gt.annotations.iter().enumerate() {
        boxes_of.entry(a.image_id).or_default().push(k);
    }

    let cols = if n <= 2 {
        n
    } else if n <= 4 {
        2
    } else {
        3
    };
    let rows = n.div_ceil(cols);
    let tw = opts.tile_width;
    let scale = if tw >= 480 { 2 } else { 1 };
    let line = (GLYPH_H + 3) * scale;
    let pad = 6;
    // Tile height from the first frame's aspect.
    let mut tiles = Vec::with_capacity(n);
    let mut th = 0;
    let mut drawn = 0;
    let mut drawn_ids = std::collections::BTreeSet::new();
    for &pos in &picks {
        let im = &gt.images[pos];
        let name = im
            .name
            .as_deref()
            .or(im.file_name.as_deref())
            .ok_or_else(|| {
                SynthError::Preview(format!("{origin}: image id {} has no name", im.id))
            })?;
        let path: PathBuf = tracking_root(root).join(&seq_dir).join(name);
        let img = image::open(&path)
            .map_err(|source| SynthError::Image {
                path: path.clone(),
                source,
            })?
            .to_rgb8();
        let (sw, sh) = (img.width() as usize, img.height() as usize);
        let h = (sh * tw).div_ceil(sw.max(1)).max(1);
        th = th.max(h);
        let mut cv = Canvas::new(tw, h);
        cv.rgb = resize(img.as_raw(), sw, sh, tw, h);
        let k = tw as f64 / sw as f64;
        let mut nb = 0;
        for &ai in boxes_of.get(&im.id).map(|v| v.as_slice()).unwrap_or(&[]) {
            let a = &gt.annotations[ai];
            let c = class_colour(a.category_id);
            drawn_ids.insert(a.category_id);
            let [x, y, w, hh] = a.bbox;
            let (x0, y0) = ((x * k).floor() as i64, (y * k).floor() as i64);
            let (x1, y1) = (
                ((x + w) * k).ceil() as i64 - 1,
                ((y + hh) * k).ceil() as i64 - 1,
            );
            cv.outline(x0 - 1, y0 - 1, x1.max(x0) + 1, y1.max(y0) + 1, 1, c);
            nb += 1;
        }
        drawn += nb;
        let e = &im.extra;
        let mut l1 = format!("FID {}", im.fid.unwrap_or(-1));
        if let Some(st) = field(e, "motion_state") {
            l1 += &format!("  {st}");
        }
        if let Some(v) = field(e, "ego_speed_mps") {
            l1 += &format!("  {v} M/S");
        }
        if let Some(v) = field(e, "yaw_rate_dps") {
            l1 += &format!("  YAW {v} DEG/S");
        }
        let mut l2 = String::new();
        if let Some(v) = field(e, "weather") {
            l2 += &format!("{v} ");
        }
        if let Some(v) = field(e, "time_of_day") {
            l2 += &format!("{v}  ");
        }
        l2 += &format!("{nb} BOXES");
        tiles.push((cv, l1, l2));
    }

    let cell_w = tw + pad;
    let cell_h = th + 2 * line + pad;
    let header = line + pad;
    let legend = line + pad;
    let (w, h) = (cols * cell_w + pad, header + rows * cell_h + legend + pad);
    let mut sheet = Canvas::new(w, h);
    sheet.clear([24, 24, 28]);
    let title = format!(
        "{} / {} / SEQUENCE {} {}  ({} FRAMES)",
        root.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        opts.split,
        opts.sequence,
        seq_name,
        frames.len()
    );
    draw_text(&mut sheet, pad, pad, &title, scale, [235, 235, 235]);
    for (i, (cv, l1, l2)) in tiles.iter().enumerate() {
        let (cx, cy) = (pad + (i % cols) * cell_w, header + (i / cols) * cell_h);
        for y in 0..cv.h {
            let src = &cv.rgb[3 * y * cv.w..3 * (y + 1) * cv.w];
            let d = 3 * ((cy + y) * w + cx);
            sheet.rgb[d..d + src.len()].copy_from_slice(src);
        }
        draw_text(&mut sheet, cx, cy + cv.h + 2, l1, scale, [235, 235, 235]);
        draw_text(
            &mut sheet,
            cx,
            cy + cv.h + 2 + line,
            l2,
            scale,
            [170, 200, 235],
        );
    }
    let mut x = pad;
    let y = h - legend;
    // The legend: the file's categories (only those drawn when there are more than 8).
    let mut legend_items: Vec<(i64, String)> = gt
        .categories
        .iter()
        .map(|c| (c.id, c.name.clone()))
        .collect();
    if legend_items.is_empty() {
        legend_items = (0..)
            .zip(CATEGORIES.iter().map(|n| n.to_string()))
            .collect();
    }
    if legend_items.len() > CLASS_COLOURS.len() {
        legend_items.retain(|(id, _)| drawn_ids.contains(id));
    }
    for (id, name) in &legend_items {
        let sq = GLYPH_H * scale;
        if x + sq + 2 * scale + text_width(name, scale) > w {
            break;
        }
        sheet.fill_rect(
            x as f32,
            y as f32,
            (x + sq) as f32,
            (y + sq) as f32,
            class_colour(*id),
            0,
        );
        x += sq + 2 * scale;
        draw_text(&mut sheet, x, y, name, scale, [235, 235, 235]);
        x += text_width(name, scale) + 4 * scale;
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| SynthError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    let img = image::RgbImage::from_raw(w as u32, h as u32, sheet.rgb)
        .ok_or_else(|| SynthError::Preview("internal: preview buffer size".into()))?;
    img.save_with_format(out, image::ImageFormat::Png)
        .map_err(|source| SynthError::Image {
            path: out.to_path_buf(),
            source,
        })?;
    Ok(PreviewInfo {
        frames: n,
        boxes: drawn,
        sequence_name: seq_name,
    })
}
