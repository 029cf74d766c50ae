//! A minimal software rasteriser: an RGB canvas with a per-pixel object-id buffer.
//!
//! Every opaque fill writes both the colour and the id (0 = nothing labelled), so after the
//! painter's algorithm has drawn the scene far to near, the pixels still carrying an object's id
//! are exactly its visible part. Translucent effects (rain, glow, text) leave the ids alone.
//! Sampling is at pixel centres: a pixel is covered when its centre `(x + 0.5, y + 0.5)` is inside.

/// An RGB colour.
pub type Rgb = [u8; 3];

/// An RGB image plus the id of the object that owns each pixel.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    /// Row-major RGB, `3 * w * h` bytes.
    pub rgb: Vec<u8>,
    /// Row-major object ids, `w * h`; 0 means "no labelled object".
    pub ids: Vec<u16>,
}

const BIG: f32 = 1.0e6;

impl Canvas {
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            w,
            h,
            rgb: vec![0; 3 * w * h],
            ids: vec![0; w * h],
        }
    }

    /// Rows covered by `[y0, y1)` (pixel-centre rule), clamped to the canvas.
    #[inline]
    fn rows(&self, y0: f32, y1: f32) -> (usize, usize) {
        let a = (y0.clamp(-BIG, BIG) - 0.5).ceil().max(0.0) as usize;
        let b = ((y1.clamp(-BIG, BIG) - 0.5).ceil().max(0.0) as usize).min(self.h);
        (a, b)
    }

    #[inline]
    fn cols(&self, x0: f32, x1: f32) -> (usize, usize) {
        let a = (x0.clamp(-BIG, BIG) - 0.5).ceil().max(0.0) as usize;
        let b = ((x1.clamp(-BIG, BIG) - 0.5).ceil().max(0.0) as usize).min(self.w);
        (a, b)
    }

    /// Fill one horizontal span of row `y`, columns `[a, b)`.
    #[inline]
    fn span(&mut self, y: usize, a: usize, b: usize, c: Rgb, id: u16) {
        if a >= b {
            return;
        }
        let row = y * self.w;
        for px in self.rgb[3 * (row + a)..3 * (row + b)].chunks_exact_mut(3) {
            px.copy_from_slice(&c);
        }
        self.ids[row + a..row + b].fill(id);
    }

    /// Fill every pixel with one colour and id 0.
    pub fn clear(&mut self, c: Rgb) {
        for px in self.rgb.chunks_exact_mut(3) {
            px.copy_from_slice(&c);
        }
        self.ids.fill(0);
    }

    /// Fill the rows `[y0, y1)` with a vertical gradient from `top` to `bottom`.
    pub fn vertical_gradient(&mut self, y0: usize, y1: usize, top: Rgb, bottom: Rgb) {
        let y1 = y1.min(self.h);
        let n = (y1.saturating_sub(y0)).max(1) as f32;
        for y in y0..y1 {
            let t = (y - y0) as f32 / n;
            let c = lerp_rgb(top, bottom, t);
            let w = self.w;
            self.span(y, 0, w, c, 0);
        }
    }

    /// Fill the axis-aligned rectangle `[x0, x1) x [y0, y1)`.
    pub fn fill_rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: Rgb, id: u16) {
        let (ra, rb) = self.rows(y0, y1);
        let (ca, cb) = self.cols(x0, x1);
        for y in ra..rb {
            self.span(y, ca, cb, c, id);
        }
    }

    /// Fill a convex polygon (any winding).
    pub fn fill_convex(&mut self, pts: &[(f32, f32)], c: Rgb, id: u16) {
        if pts.len() < 3 {
            return;
        }
        let (mut ymin, mut ymax) = (f32::INFINITY, f32::NEG_INFINITY);
        for &(_, y) in pts {
            ymin = ymin.min(y);
            ymax = ymax.max(y);
        }
        let (ra, rb) = self.rows(ymin, ymax);
        for y in ra..rb {
            let yc = y as f32 + 0.5;
            let (mut xl, mut xr) = (f32::INFINITY, f32::NEG_INFINITY);
            for i in 0..pts.len() {
                let (x0, y0) = pts[i];
                let (x1, y1) = pts[(i + 1) % pts.len()];
                if (y0 <= yc && yc < y1) || (y1 <= yc && yc < y0) {
                    let x = x0 + (yc - y0) * (x1 - x0) / (y1 - y0);
                    xl = xl.min(x);
                    xr = xr.max(x);
                }
            }
            if xl < xr {
                let (a, b) = self.cols(xl, xr);
                self.span(y, a, b, c, id);
            }
        }
    }

    /// Fill an axis-aligned ellipse.
    pub fn fill_ellipse(&mut self, cx: f32, cy: f32, rx: f32, ry: f32, c: Rgb, id: u16) {
        if rx <= 0.0 || ry <= 0.0 {
            return;
        }
        let (ra, rb) = self.rows(cy - ry, cy + ry);
        for y in ra..rb {
            let dy = (y as f32 + 0.5 - cy) / ry;
            let t = 1.0 - dy * dy;
            if t <= 0.0 {
                continue;
            }
            let hw = rx * t.sqrt();
            let (a, b) = self.cols(cx - hw, cx + hw);
            self.span(y, a, b, c, id);
        }
    }

    /// Add a soft radial glow (additive light, ids untouched): `strength` at the centre, falling
    /// off quadratically to 0 at radius `r`.
    pub fn add_glow(&mut self, cx: f32, cy: f32, r: f32, c: Rgb, strength: f32) {
        if r <= 0.5 {
            return;
        }
        let (ra, rb) = self.rows(cy - r, cy + r);
        let (ca, cb) = self.cols(cx - r, cx + r);
        let inv = 1.0 / (r * r);
        for y in ra..rb {
            let dy = y as f32 + 0.5 - cy;
            for x in ca..cb {
                let dx = x as f32 + 0.5 - cx;
                let d = 1.0 - (dx * dx + dy * dy) * inv;
                if d <= 0.0 {
                    continue;
                }
                let k = strength * d * d;
                let p = 3 * (y * self.w + x);
                for (o, &cc) in self.rgb[p..p + 3].iter_mut().zip(&c) {
                    *o = (*o as f32 + k * cc as f32).min(255.0) as u8;
                }
            }
        }
    }

    /// Blend a one-pixel line from `(x0, y0)` to `(x1, y1)` with opacity `alpha` (ids untouched).
    pub fn blend_line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: Rgb, alpha: f32) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f32 / n as f32;
            let x = x0 + (x1 - x0) * t;
            let y = y0 + (y1 - y0) * t;
            if x < 0.0 || y < 0.0 {
                continue;
            }
            let (xi, yi) = (x as usize, y as usize);
            if xi >= self.w || yi >= self.h {
                continue;
            }
            self.blend_px(xi, yi, c, alpha);
        }
    }

    #[inline]
    pub fn blend_px(&mut self, x: usize, y: usize, c: Rgb, alpha: f32) {
        let p = 3 * (y * self.w + x);
        for (o, &cc) in self.rgb[p..p + 3].iter_mut().zip(&c) {
            let v = *o as f32;
            *o = (v + (cc as f32 - v) * alpha) as u8;
        }
    }

    /// Draw the outline of a rectangle, `t` pixels thick, opaque (ids untouched).
    pub fn outline(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, t: i64, c: Rgb) {
        for y in y0..=y1 {
            for x in x0..=x1 {
                let edge = x < x0 + t || x > x1 - t || y < y0 + t || y > y1 - t;
                if edge && x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
                    let p = 3 * (y as usize * self.w + x as usize);
                    self.rgb[p..p + 3].copy_from_slice(&c);
                }
            }
        }
    }
}

/// Linear interpolation between two colours (`t` in `[0, 1]`).
#[inline]
pub fn lerp_rgb(a: Rgb, b: Rgb, t: f32) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    [
        (a[0] as f32 + (b[0] as f32 - a[0] as f32) * t) as u8,
        (a[1] as f32 + (b[1] as f32 - a[1] as f32) * t) as u8,
        (a[2] as f32 + (b[2] as f32 - a[2] as f32) * t) as u8,
    ]
}

/// Scale a colour by `k` (saturating).
#[inline]
pub fn scale_rgb(c: Rgb, k: f32) -> Rgb {
    [
        (c[0] as f32 * k).min(255.0) as u8,
        (c[1] as f32 * k).min(255.0) as u8,
        (c[2] as f32 * k).min(255.0) as u8,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_covers_pixel_centres_and_sets_ids() {
        let mut c = Canvas::new(10, 10);
        c.fill_rect(1.0, 2.0, 4.0, 5.0, [255, 0, 0], 7);
        let n = c.ids.iter().filter(|&&i| i == 7).count();
        assert_eq!(n, 9);
        assert_eq!(c.ids[2 * 10 + 1], 7);
        assert_eq!(c.ids[5 * 10 + 1], 0);
    }

    #[test]
    fn convex_square_equals_rect() {
        let mut a = Canvas::new(16, 16);
        let mut b = Canvas::new(16, 16);
        a.fill_rect(2.2, 3.7, 9.1, 11.4, [1, 2, 3], 1);
        b.fill_convex(
            &[(2.2, 3.7), (9.1, 3.7), (9.1, 11.4), (2.2, 11.4)],
            [1, 2, 3],
            1,
        );
        assert_eq!(a.ids, b.ids);
    }
}
