//! Rendering one frame of a [`Sequence`]: a forward-facing pinhole camera, the painter's
//! algorithm (sky, ground far to near, buildings, then street objects far to near), lighting and
//! weather, and the labelled boxes read back from the object-id buffer.

use std::f32::consts::PI;

use super::raster::{lerp_rgb, scale_rgb, Canvas, Rgb};
use super::rng::{hash, hash01, Rng};
use super::world::{
    Building, Kind, Object, Sequence, TimeOfDay, Weather, BIKE_LANE, CROSS_LEN, EGO_D, KERB, LANE,
    PARKING, SIDEWALK, VERGE, VIEW_AHEAD,
};

/// Camera height above the road, metres.
pub const CAMERA_HEIGHT: f32 = 1.6;
/// Focal length as a fraction of the image width (about 69 degrees horizontal field of view,
/// like Argoverse's ring_front_center).
pub const FOCAL_PER_WIDTH: f32 = 0.73;
/// Principal point row as a fraction of the height (the horizon sits a bit above the middle).
pub const HORIZON_PER_HEIGHT: f32 = 0.46;
const NEAR: f32 = 0.3;

/// One labelled box of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLabel {
    pub track: i64,
    pub category: i64,
    /// `[x, y, w, h]`: the visible extent, in pixels.
    pub bbox: [f64; 4],
}

type V3 = [f32; 3];

#[derive(Debug, Clone, Copy)]
struct Camera {
    x: f32,
    z: f32,
    sin: f32,
    cos: f32,
    heading: f32,
    sp: f32,
    cp: f32,
    f: f32,
    cx: f32,
    cy: f32,
}

impl Camera {
    #[inline]
    fn cam_space(&self, p: V3) -> V3 {
        let dx = p[0] - self.x;
        let dz = p[2] - self.z;
        let zc = dx * self.sin + dz * self.cos;
        let xc = dx * self.cos - dz * self.sin;
        let yc = CAMERA_HEIGHT - p[1];
        [xc, yc * self.cp + zc * self.sp, zc * self.cp - yc * self.sp]
    }

    #[inline]
    fn proj(&self, c: V3) -> (f32, f32) {
        let iz = 1.0 / c[2];
        (self.cx + self.f * c[0] * iz, self.cy + self.f * c[1] * iz)
    }

    fn horizon(&self) -> f32 {
        self.cy + self.f * self.sp / self.cp
    }
}

/// Lighting and atmosphere of a sequence.
#[derive(Debug, Clone, Copy)]
struct Env {
    ambient: [f32; 3],
    haze: Rgb,
    visibility: f32,
    sky_top: Rgb,
    sky_bottom: Rgb,
    night: bool,
    rain: bool,
    noise: f32,
}

impl Env {
    fn new(w: Weather, t: TimeOfDay) -> Self {
        let night = t == TimeOfDay::Night;
        let (ambient, haze, visibility, sky_top, sky_bottom) = match (w, night) {
            (Weather::Sunny, false) => (
                [1.05, 1.03, 1.0],
                [195, 208, 225],
                900.0,
                [70, 125, 205],
                [175, 200, 230],
            ),
            (Weather::Cloudy, false) => (
                [0.84, 0.85, 0.88],
                [172, 176, 182],
                450.0,
                [128, 133, 142],
                [185, 188, 192],
            ),
            (Weather::Rainy, false) => (
                [0.62, 0.64, 0.69],
                [125, 130, 137],
                200.0,
                [88, 93, 101],
                [135, 139, 145],
            ),
            (Weather::Sunny, true) => (
                [0.2, 0.21, 0.27],
                [22, 24, 34],
                500.0,
                [4, 6, 16],
                [24, 28, 42],
            ),
            (Weather::Cloudy, true) => (
                [0.18, 0.18, 0.22],
                [34, 33, 38],
                350.0,
                [18, 18, 24],
                [45, 42, 45],
            ),
            (Weather::Rainy, true) => (
                [0.15, 0.16, 0.2],
                [30, 31, 37],
                170.0,
                [14, 15, 20],
                [38, 38, 42],
            ),
        };
        Self {
            ambient,
            haze,
            visibility,
            sky_top,
            sky_bottom,
            night,
            rain: w == Weather::Rainy,
            noise: match (w, night) {
                (_, true) => 2.8,
                (Weather::Rainy, false) => 1.8,
                _ => 1.2,
            },
        }
    }

    /// A reflective surface colour at distance `z`.
    #[inline]
    fn lit(&self, c: Rgb, z: f32) -> Rgb {
        let c = [
            (c[0] as f32 * self.ambient[0]).min(255.0) as u8,
            (c[1] as f32 * self.ambient[1]).min(255.0) as u8,
            (c[2] as f32 * self.ambient[2]).min(255.0) as u8,
        ];
        self.fog(c, z)
    }

    /// A light source's colour at distance `z`.
    #[inline]
    fn emit(&self, c: Rgb, z: f32) -> Rgb {
        self.fog(c, z * 0.5)
    }

    #[inline]
    fn fog(&self, c: Rgb, z: f32) -> Rgb {
        lerp_rgb(c, self.haze, 1.0 - (-z.max(0.0) / self.visibility).exp())
    }
}

struct Renderer<'a> {
    cv: Canvas,
    cam: Camera,
    env: Env,
    seq: &'a Sequence,
    t: f32,
    ego_s: f32,
    /// Object index of each id (id - 1).
    owners: Vec<usize>,
}

/// Which face of a box.
#[derive(Clone, Copy, PartialEq)]
enum Face {
    Front,
    Back,
    Left,
    Right,
    Top,
}

/// An oriented box: ground centre, forward and right unit vectors, half extents, y range.
#[derive(Clone, Copy)]
struct Cuboid {
    c: [f32; 2],
    fw: [f32; 2],
    rt: [f32; 2],
    hl: f32,
    hw: f32,
    y0: f32,
    y1: f32,
}

impl Cuboid {
    fn new(
        x: f32,
        z: f32,
        heading: f32,
        along: f32,
        side: f32,
        dims: [f32; 2],
        y: [f32; 2],
    ) -> Self {
        let fw = [heading.sin(), heading.cos()];
        let rt = [heading.cos(), -heading.sin()];
        Self {
            c: [
                x + fw[0] * along + rt[0] * side,
                z + fw[1] * along + rt[1] * side,
            ],
            fw,
            rt,
            hl: dims[0] * 0.5,
            hw: dims[1] * 0.5,
            y0: y[0],
            y1: y[1],
        }
    }

    #[inline]
    fn pt(&self, a: f32, b: f32, y: f32) -> V3 {
        [
            self.c[0] + self.fw[0] * a + self.rt[0] * b,
            y,
            self.c[1] + self.fw[1] * a + self.rt[1] * b,
        ]
    }

    /// Face corners, counter-clockwise seen from outside: bottom-left, bottom-right, top-right,
    /// top-left (for Top: back-left, back-right, front-right, front-left).
    fn face(&self, f: Face) -> [V3; 4] {
        let (l, w, y0, y1) = (self.hl, self.hw, self.y0, self.y1);
        match f {
            Face::Back => [
                self.pt(-l, -w, y0),
                self.pt(-l, w, y0),
                self.pt(-l, w, y1),
                self.pt(-l, -w, y1),
            ],
            Face::Front => [
                self.pt(l, w, y0),
                self.pt(l, -w, y0),
                self.pt(l, -w, y1),
                self.pt(l, w, y1),
            ],
            Face::Right => [
                self.pt(-l, w, y0),
                self.pt(l, w, y0),
                self.pt(l, w, y1),
                self.pt(-l, w, y1),
            ],
            Face::Left => [
                self.pt(l, -w, y0),
                self.pt(-l, -w, y0),
                self.pt(-l, -w, y1),
                self.pt(l, -w, y1),
            ],
            Face::Top => [
                self.pt(-l, -w, y1),
                self.pt(-l, w, y1),
                self.pt(l, w, y1),
                self.pt(l, -w, y1),
            ],
        }
    }

    /// Whether the face points toward the camera at ground position `cam`.
    fn visible(&self, f: Face, cam: [f32; 2]) -> bool {
        let rel = [cam[0] - self.c[0], cam[1] - self.c[1]];
        let along = rel[0] * self.fw[0] + rel[1] * self.fw[1];
        let side = rel[0] * self.rt[0] + rel[1] * self.rt[1];
        match f {
            Face::Front => along > self.hl,
            Face::Back => along < -self.hl,
            Face::Right => side > self.hw,
            Face::Left => side < -self.hw,
            Face::Top => CAMERA_HEIGHT > self.y1,
        }
    }
}

/// A sub-rectangle of a face in its (u right, v up) fractions.
fn sub(q: &[V3; 4], u0: f32, u1: f32, v0: f32, v1: f32) -> [V3; 4] {
    let at = |u: f32, v: f32| -> V3 {
        let mut p = [0.0; 3];
        for k in 0..3 {
            let b = q[0][k] + (q[1][k] - q[0][k]) * u;
            let t = q[3][k] + (q[2][k] - q[3][k]) * u;
            p[k] = b + (t - b) * v;
        }
        p
    };
    [at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)]
}

impl Renderer<'_> {
    /// Clip a world polygon at the near plane, project it and fill it.
    fn poly(&mut self, pts: &[V3], c: Rgb, id: u16) {
        let mut cam = [[0f32; 3]; 8];
        let n = pts.len().min(8);
        let mut all_in = true;
        let mut any_in = false;
        for i in 0..n {
            cam[i] = self.cam.cam_space(pts[i]);
            let inside = cam[i][2] >= NEAR;
            all_in &= inside;
            any_in |= inside;
        }
        if !any_in {
            return;
        }
        let mut out = [(0f32, 0f32); 12];
        let mut m = 0;
        if all_in {
            for i in 0..n {
                out[i] = self.cam.proj(cam[i]);
            }
            m = n;
        } else {
            for i in 0..n {
                let a = cam[i];
                let b = cam[(i + 1) % n];
                let (ia, ib) = (a[2] >= NEAR, b[2] >= NEAR);
                if ia {
                    out[m] = self.cam.proj(a);
                    m += 1;
                }
                if ia != ib {
                    let t = (NEAR - a[2]) / (b[2] - a[2]);
                    let p = [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, NEAR];
                    out[m] = self.cam.proj(p);
                    m += 1;
                }
            }
        }
        // Cheap reject when entirely off-screen.
        let (w, h) = (self.cv.w as f32, self.cv.h as f32);
        let pts2 = &out[..m];
        if pts2.iter().all(|p| p.0 < 0.0)
            || pts2.iter().all(|p| p.0 > w)
            || pts2.iter().all(|p| p.1 < 0.0)
            || pts2.iter().all(|p| p.1 > h)
        {
            return;
        }
        self.cv.fill_convex(pts2, c, id);
    }

    fn depth(&self, p: V3) -> f32 {
        let dx = p[0] - self.cam.x;
        let dz = p[2] - self.cam.z;
        (dx * dx + dz * dz).sqrt()
    }

    /// Ground quad between arc lengths `s0..s1` and offsets `d0..d1`.
    fn ground(&mut self, s0: f32, s1: f32, d0: f32, d1: f32, c: Rgb, z: f32) {
        let r = &self.seq.road;
        let (a, b, _) = r.point(s0, d0);
        let (c2, d, _) = r.point(s1, d0);
        let (e, f, _) = r.point(s1, d1);
        let (g, h, _) = r.point(s0, d1);
        let col = self.env.lit(c, z);
        self.poly(
            &[[a, 0.0, b], [c2, 0.0, d], [e, 0.0, f], [g, 0.0, h]],
            col,
            0,
        );
    }

    fn sky(&mut self) {
        let hz = self.cam.horizon();
        let hrow = hz.clamp(0.0, self.cv.h as f32) as usize;
        self.cv
            .vertical_gradient(0, hrow, self.env.sky_top, self.env.sky_bottom);
        let seq = self.seq;
        let (f, cx) = (self.cam.f, self.cam.cx);
        // Clouds and stars fixed in azimuth: they move only when the ego turns.
        let mut r = Rng::new(seq.sky_seed);
        let (n, col, alpha_big) = match (seq.weather, self.env.night) {
            (Weather::Sunny, false) => (10, [250, 250, 252], 1.0),
            (Weather::Sunny, true) => (0, [0, 0, 0], 0.0),
            (Weather::Cloudy, false) => (40, [205, 207, 212], 1.0),
            (Weather::Cloudy, true) => (30, [40, 40, 46], 1.0),
            (Weather::Rainy, false) => (40, [110, 114, 120], 1.0),
            (Weather::Rainy, true) => (30, [26, 27, 32], 1.0),
        };
        let _ = alpha_big;
        for i in 0..n {
            let az = r.range(0.0, 2.0 * PI);
            let el = r.range(0.03, 0.35);
            let rx = r.range(0.04, 0.16);
            let ry = rx * r.range(0.25, 0.5);
            let shade = r.range(0.9, 1.06);
            let da = wrap(az - self.cam.heading);
            if da.abs() > 1.2 {
                continue;
            }
            let u = cx + f * da.tan();
            let v = hz - f * el.tan();
            let c = scale_rgb(col, shade);
            self.cv.fill_ellipse(u, v, f * rx, f * ry, c, 0);
            self.cv.fill_ellipse(
                u + f * rx * 0.5,
                v + f * ry * 0.3,
                f * rx * 0.7,
                f * ry * 0.8,
                scale_rgb(c, 0.97),
                0,
            );
            let _ = i;
        }
        if seq.weather == Weather::Sunny && self.env.night {
            for _ in 0..150 {
                let az = r.range(0.0, 2.0 * PI);
                let el = r.range(0.02, 0.6);
                let da = wrap(az - self.cam.heading);
                if da.abs() > 1.2 {
                    continue;
                }
                let u = cx + f * da.tan();
                let v = hz - f * el.tan();
                if u >= 0.0 && v >= 0.0 && (u as usize) < self.cv.w && (v as usize) < hrow {
                    let b = r.range(120.0, 230.0) as u8;
                    self.cv.fill_rect(u, v, u + 1.0, v + 1.0, [b, b, b], 0);
                }
            }
        }
        // The distant skyline: blocky silhouettes by azimuth.
        let sky_col = lerp_rgb(self.env.haze, scale_rgb(self.env.sky_top, 0.7), 0.3);
        let city = lerp_rgb(
            self.env.haze,
            [70, 75, 85],
            if self.env.night { 0.5 } else { 0.28 },
        );
        for u in 0..self.cv.w {
            let az = self.cam.heading + ((u as f32 + 0.5 - cx) / f).atan();
            let bin = (az.to_degrees() * 1.5).floor() as i64;
            let hgt = hash01(&[seq.sky_seed, bin as u64]);
            let el = 0.004 + 0.028 * hgt * hgt;
            let top = hz - f * el;
            let c = if hgt > 0.5 {
                city
            } else {
                lerp_rgb(city, sky_col, 0.35)
            };
            self.cv
                .fill_rect(u as f32, top, u as f32 + 1.0, hz + 1.0, c, 0);
        }
    }

    fn ground_all(&mut self) {
        let hz = self.cam.horizon();
        let far_col = self.env.fog([90, 98, 80], VIEW_AHEAD * 2.0);
        self.cv
            .fill_rect(0.0, hz, self.cv.w as f32, self.cv.h as f32, far_col, 0);
        let seq = self.seq;
        let ego = self.ego_s;
        let mut s_far = (ego + VIEW_AHEAD).floor();
        let s_near = (ego - 1.0).floor();
        let asphalt_edges = [
            -PARKING.1,
            -PARKING.0,
            -BIKE_LANE.0,
            -LANE,
            0.0,
            LANE,
            BIKE_LANE.0,
            PARKING.0,
            PARKING.1,
        ];
        while s_far > s_near {
            let dist = s_far - ego;
            let step = if dist > 90.0 {
                4.0
            } else if dist > 45.0 {
                2.0
            } else {
                1.0
            };
            let s1 = s_far;
            let s0 = ((s_far - step) / step).ceil() * step;
            let s0 = if s0 >= s1 { s1 - step } else { s0 };
            let si = s0.floor() as i64 as u64;
            let z = (s0 - ego).max(0.0);
            let crossing = seq
                .intersections
                .iter()
                .find(|x| s1 > x.s && s0 < x.s + CROSS_LEN)
                .copied();
            // Beyond the kerbs: verge, sidewalk, kerb, or the cross street's asphalt.
            for side in [-1.0f32, 1.0] {
                let salt = if side > 0.0 { 1 } else { 2 };
                if crossing.is_some() {
                    let v = 6.0 * (hash01(&[si, 90 + salt]) - 0.5);
                    let c = [(74.0 + v) as u8, (74.0 + v) as u8, (77.0 + v) as u8];
                    self.ground(s0, s1, side * KERB.0, side * VERGE.1, c, z);
                    continue;
                }
                let g = hash01(&[si / 2, 10 + salt]);
                let verge = [
                    (62.0 + 22.0 * g) as u8,
                    (88.0 + 18.0 * g) as u8,
                    (48.0 + 8.0 * g) as u8,
                ];
                self.ground(s0, s1, side * VERGE.0, side * VERGE.1, verge, z);
                let tile = (s0 / 1.5).floor() as i64;
                let t = if tile % 2 == 0 { 0.0 } else { 10.0 } + 8.0 * hash01(&[si, 20 + salt]);
                let walk = [(142.0 + t) as u8, (140.0 + t) as u8, (134.0 + t) as u8];
                self.ground(s0, s1, side * SIDEWALK.0, side * SIDEWALK.1, walk, z);
                self.ground(s0, s1, side * KERB.0, side * KERB.1, [182, 180, 172], z);
            }
            // Asphalt, lane by lane, with world-fixed shade patches.
            let wet = if self.env.rain { 0.8 } else { 1.0 };
            for k in 0..asphalt_edges.len() - 1 {
                let v = 14.0 * (hash01(&[si, k as u64]) - 0.5);
                let base = 80.0 + v;
                let c = scale_rgb([base as u8, base as u8, (base + 3.0) as u8], wet);
                self.ground(s0, s1, asphalt_edges[k], asphalt_edges[k + 1], c, z);
            }
            // Markings.
            let yellow = [205, 175, 60];
            let white = [215, 215, 210];
            let in_cross = crossing.is_some();
            if !in_cross {
                self.ground(s0, s1, -0.2, -0.08, yellow, z);
                self.ground(s0, s1, 0.08, 0.2, yellow, z);
                for side in [-1.0f32, 1.0] {
                    self.ground(
                        s0,
                        s1,
                        side * BIKE_LANE.0 - 0.08,
                        side * BIKE_LANE.0 + 0.08,
                        white,
                        z,
                    );
                }
                // Dashes 3 m on, 6 m off, world-aligned.
                let mut s = (s0 / 9.0).floor() * 9.0;
                while s < s1 {
                    let (a, b) = (s.max(s0), (s + 3.0).min(s1));
                    if a < b {
                        for side in [-1.0f32, 1.0] {
                            self.ground(a, b, side * LANE - 0.07, side * LANE + 0.07, white, z);
                        }
                    }
                    s += 9.0;
                }
            }
            for x in &seq.intersections {
                // Zebra crossing and stop line before the cross street.
                let (za, zb) = (x.s - 4.5, x.s - 0.5);
                if s1 > za && s0 < zb {
                    let (a, b) = (s0.max(za), s1.min(zb));
                    let mut d = -PARKING.1 + 0.3;
                    while d < PARKING.1 - 0.3 {
                        self.ground(a, b, d, d + 0.55, white, z);
                        d += 1.2;
                    }
                }
                let (la, lb) = (x.s - 6.0, x.s - 5.6);
                if s1 > la && s0 < lb {
                    self.ground(s0.max(la), s1.min(lb), 0.1, PARKING.0, white, z);
                }
            }
            s_far = s0;
        }
    }

    fn buildings(&mut self) {
        let seq = self.seq;
        let ego = self.ego_s;
        let mut list: Vec<(f32, &Building)> = seq
            .buildings
            .iter()
            .filter(|b| b.s1 > ego - 5.0 && b.s0 < ego + VIEW_AHEAD)
            .map(|b| {
                let (x, _, z) = {
                    let (x, z, _) = seq.road.point(0.5 * (b.s0 + b.s1), b.d_near);
                    (x, 0.0, z)
                };
                (self.depth([x, 0.0, z]), b)
            })
            .collect();
        list.sort_by(|a, b| b.0.total_cmp(&a.0));
        let camg = [self.cam.x, self.cam.z];
        for (dist, b) in list {
            let r = &seq.road;
            let corner = |s: f32, d: f32, y: f32| -> V3 {
                let (x, z, _) = r.point(s, d);
                [x, y, z]
            };
            let hgt = b.height;
            let facade = [
                corner(b.s0, b.d_near, 0.0),
                corner(b.s1, b.d_near, 0.0),
                corner(b.s1, b.d_near, hgt),
                corner(b.s0, b.d_near, hgt),
            ];
            // Side walls at both ends, visible when the camera is beyond that end.
            let (cx0, cz0, _) = r.point(b.s0, 0.0);
            let (hx, hz) = {
                let (_, _, h) = r.point(b.s0, 0.0);
                (h.sin(), h.cos())
            };
            let along0 = (camg[0] - cx0) * hx + (camg[1] - cz0) * hz;
            let (cx1, cz1, h1) = r.point(b.s1, 0.0);
            let along1 = (camg[0] - cx1) * h1.sin() + (camg[1] - cz1) * h1.cos();
            let wall = self.env.lit(b.wall, dist);
            let side_wall = self.env.lit(scale_rgb(b.wall, 0.78), dist);
            if along0 < 0.0 {
                let q = [
                    corner(b.s0, b.d_far, 0.0),
                    corner(b.s0, b.d_near, 0.0),
                    corner(b.s0, b.d_near, hgt),
                    corner(b.s0, b.d_far, hgt),
                ];
                self.poly(&q, side_wall, 0);
            }
            if along1 > 0.0 {
                let q = [
                    corner(b.s1, b.d_near, 0.0),
                    corner(b.s1, b.d_far, 0.0),
                    corner(b.s1, b.d_far, hgt),
                    corner(b.s1, b.d_near, hgt),
                ];
                self.poly(&q, side_wall, 0);
            }
            self.poly(&facade, wall, 0);
            // Windows, when they are big enough to see.
            let floors = (hgt / b.floor_h).floor().max(1.0) as usize;
            let cols = ((b.s1 - b.s0) / b.col_w).floor().max(1.0) as usize;
            let px_per_m = self.cam.f / dist.max(1.0);
            if b.col_w * px_per_m < 3.0 {
                continue;
            }
            let fh = b.floor_h / hgt;
            for fl in 0..floors {
                let v0 = fl as f32 * fh;
                for cl in 0..cols {
                    let u0 = cl as f32 / cols as f32;
                    let u1 = (cl + 1) as f32 / cols as f32;
                    let lit = self.env.night && hash01(&[b.seed, fl as u64, cl as u64]) < 0.3;
                    let c = if fl == 0 {
                        if lit || (self.env.night && cl % 3 == 0) {
                            self.env.emit([240, 215, 160], dist)
                        } else {
                            self.env.lit(scale_rgb(b.window, 0.8), dist)
                        }
                    } else if lit {
                        self.env.emit([235, 205, 140], dist)
                    } else {
                        let k = 0.85 + 0.3 * hash01(&[b.seed, fl as u64, cl as u64, 7]);
                        self.env.lit(scale_rgb(b.window, k), dist)
                    };
                    let q = if fl == 0 {
                        sub(
                            &facade,
                            u0 + 0.05 / cols as f32,
                            u1 - 0.05 / cols as f32,
                            v0 + 0.08 * fh,
                            v0 + 0.75 * fh,
                        )
                    } else {
                        let du = u1 - u0;
                        sub(
                            &facade,
                            u0 + 0.2 * du,
                            u1 - 0.2 * du,
                            v0 + 0.25 * fh,
                            v0 + 0.8 * fh,
                        )
                    };
                    self.poly(&q, c, 0);
                }
            }
        }
    }

    fn cuboid(&mut self, b: &Cuboid, c: Rgb, dist: f32, id: u16) {
        let camg = [self.cam.x, self.cam.z];
        for (f, k) in [
            (Face::Back, 0.9),
            (Face::Front, 0.95),
            (Face::Left, 0.78),
            (Face::Right, 0.78),
            (Face::Top, 1.08),
        ] {
            if b.visible(f, camg) {
                let col = self.env.lit(scale_rgb(c, k), dist);
                self.poly(&b.face(f), col, id);
            }
        }
    }

    /// Draw a detail rectangle on a face when that face is visible.
    #[allow(clippy::too_many_arguments)]
    fn detail(
        &mut self,
        b: &Cuboid,
        f: Face,
        uv: [f32; 4],
        c: Rgb,
        emissive: bool,
        dist: f32,
        id: u16,
    ) -> Option<[V3; 4]> {
        if !b.visible(f, [self.cam.x, self.cam.z]) {
            return None;
        }
        let q = sub(&b.face(f), uv[0], uv[1], uv[2], uv[3]);
        let col = if emissive {
            self.env.emit(c, dist)
        } else {
            self.env.lit(c, dist)
        };
        self.poly(&q, col, id);
        Some(q)
    }

    fn glow_at(&mut self, p: V3, radius_m: f32, c: Rgb, strength: f32) {
        let q = self.cam.cam_space(p);
        if q[2] < NEAR {
            return;
        }
        let (u, v) = self.cam.proj(q);
        let r = radius_m * self.cam.f / q[2];
        self.cv
            .add_glow(u, v, r.max(1.5).min(0.08 * self.cv.w as f32), c, strength);
    }

    #[allow(clippy::too_many_arguments)]
    fn wheels(
        &mut self,
        x: f32,
        z: f32,
        h: f32,
        positions: &[(f32, f32)],
        dims: [f32; 3],
        dist: f32,
        id: u16,
    ) {
        for &(a, s) in positions {
            let w = Cuboid::new(x, z, h, a, s, [dims[0], dims[1]], [0.0, dims[2]]);
            self.cuboid(&w, [22, 22, 24], dist, id);
        }
    }

    fn vehicle(&mut self, o: &Object, x: f32, z: f32, h: f32, dist: f32, id: u16) {
        let [len, wid, hgt] = o.size;
        let [main, second, _] = o.colours;
        let night = self.env.night;
        let glass = if night { [20, 24, 30] } else { [70, 85, 100] };
        let lights_on = night || self.env.rain;
        let mut tail = Vec::new();
        let mut head = Vec::new();
        match o.kind {
            Kind::Car => {
                let wp = [
                    (0.33 * len, 0.5 * wid - 0.14),
                    (0.33 * len, -0.5 * wid + 0.14),
                    (-0.33 * len, 0.5 * wid - 0.14),
                    (-0.33 * len, -0.5 * wid + 0.14),
                ];
                self.wheels(x, z, h, &wp, [0.64, 0.26, 0.64], dist, id);
                let body = Cuboid::new(x, z, h, 0.0, 0.0, [len, wid], [0.28, 0.58 * hgt]);
                self.cuboid(&body, main, dist, id);
                let cab = Cuboid::new(
                    x,
                    z,
                    h,
                    -0.06 * len,
                    0.0,
                    [0.52 * len, 0.86 * wid],
                    [0.58 * hgt, hgt],
                );
                self.cuboid(&cab, main, dist, id);
                for f in [Face::Front, Face::Back, Face::Left, Face::Right] {
                    self.detail(&cab, f, [0.07, 0.93, 0.08, 0.9], glass, false, dist, id);
                }
                for u in [[0.04, 0.2], [0.8, 0.96]] {
                    if let Some(q) = self.detail(
                        &body,
                        Face::Back,
                        [u[0], u[1], 0.55, 0.85],
                        [190, 25, 25],
                        lights_on,
                        dist,
                        id,
                    ) {
                        tail.push(q);
                    }
                    if let Some(q) = self.detail(
                        &body,
                        Face::Front,
                        [u[0], u[1], 0.5, 0.8],
                        [235, 235, 215],
                        lights_on,
                        dist,
                        id,
                    ) {
                        head.push(q);
                    }
                }
                self.detail(
                    &body,
                    Face::Back,
                    [0.38, 0.62, 0.25, 0.5],
                    [220, 220, 200],
                    false,
                    dist,
                    id,
                );
                self.detail(
                    &body,
                    Face::Front,
                    [0.3, 0.7, 0.3, 0.7],
                    [40, 40, 42],
                    false,
                    dist,
                    id,
                );
            }
            Kind::Truck => {
                let cab_l = 2.3f32.min(0.35 * len);
                let wp = [
                    (0.5 * len - 1.0, 0.5 * wid - 0.2),
                    (0.5 * len - 1.0, -0.5 * wid + 0.2),
                    (-0.35 * len, 0.5 * wid - 0.2),
                    (-0.35 * len, -0.5 * wid + 0.2),
                ];
                self.wheels(x, z, h, &wp, [1.0, 0.35, 1.0], dist, id);
                let cargo = Cuboid::new(
                    x,
                    z,
                    h,
                    -0.5 * cab_l,
                    0.0,
                    [len - cab_l - 0.2, wid],
                    [0.6, hgt],
                );
                let cab = Cuboid::new(
                    x,
                    z,
                    h,
                    0.5 * len - 0.5 * cab_l,
                    0.0,
                    [cab_l, wid * 0.96],
                    [0.5, 0.8 * hgt],
                );
                // Draw the nearer part last.
                let cam_along = (self.cam.x - x) * h.sin() + (self.cam.z - z) * h.cos();
                let parts = if cam_along > 0.0 {
                    [(cargo, second), (cab, main)]
                } else {
                    [(cab, main), (cargo, second)]
                };
                for (p, c) in parts {
                    self.cuboid(&p, c, dist, id);
                }
                self.detail(
                    &cab,
                    Face::Front,
                    [0.08, 0.92, 0.55, 0.9],
                    glass,
                    false,
                    dist,
                    id,
                );
                for f in [Face::Left, Face::Right] {
                    self.detail(&cab, f, [0.1, 0.6, 0.55, 0.9], glass, false, dist, id);
                }
                for u in [[0.03, 0.15], [0.85, 0.97]] {
                    if let Some(q) = self.detail(
                        &cargo,
                        Face::Back,
                        [u[0], u[1], 0.04, 0.12],
                        [190, 25, 25],
                        lights_on,
                        dist,
                        id,
                    ) {
                        tail.push(q);
                    }
                    if let Some(q) = self.detail(
                        &cab,
                        Face::Front,
                        [u[0], u[1], 0.12, 0.25],
                        [235, 235, 215],
                        lights_on,
                        dist,
                        id,
                    ) {
                        head.push(q);
                    }
                }
                self.detail(
                    &cargo,
                    Face::Back,
                    [0.49, 0.51, 0.1, 0.98],
                    scale_rgb(second, 0.6),
                    false,
                    dist,
                    id,
                );
            }
            Kind::Bus => {
                let wp = [
                    (0.3 * len, 0.5 * wid - 0.2),
                    (0.3 * len, -0.5 * wid + 0.2),
                    (-0.3 * len, 0.5 * wid - 0.2),
                    (-0.3 * len, -0.5 * wid + 0.2),
                ];
                self.wheels(x, z, h, &wp, [1.0, 0.32, 1.0], dist, id);
                let body = Cuboid::new(x, z, h, 0.0, 0.0, [len, wid], [0.3, hgt]);
                self.cuboid(&body, main, dist, id);
                for f in [Face::Left, Face::Right] {
                    self.detail(&body, f, [0.03, 0.97, 0.45, 0.85], glass, false, dist, id);
                    let n = 8;
                    for k in 1..n {
                        let u = k as f32 / n as f32;
                        self.detail(
                            &body,
                            f,
                            [u - 0.006, u + 0.006, 0.45, 0.85],
                            main,
                            false,
                            dist,
                            id,
                        );
                    }
                }
                self.detail(
                    &body,
                    Face::Front,
                    [0.05, 0.95, 0.35, 0.9],
                    glass,
                    false,
                    dist,
                    id,
                );
                self.detail(
                    &body,
                    Face::Front,
                    [0.2, 0.8, 0.91, 0.97],
                    [240, 160, 30],
                    true,
                    dist,
                    id,
                );
                self.detail(
                    &body,
                    Face::Back,
                    [0.12, 0.88, 0.55, 0.85],
                    glass,
                    false,
                    dist,
                    id,
                );
                for u in [[0.04, 0.16], [0.84, 0.96]] {
                    if let Some(q) = self.detail(
                        &body,
                        Face::Back,
                        [u[0], u[1], 0.1, 0.22],
                        [190, 25, 25],
                        lights_on,
                        dist,
                        id,
                    ) {
                        tail.push(q);
                    }
                    if let Some(q) = self.detail(
                        &body,
                        Face::Front,
                        [u[0], u[1], 0.1, 0.2],
                        [235, 235, 215],
                        lights_on,
                        dist,
                        id,
                    ) {
                        head.push(q);
                    }
                }
            }
            Kind::Motorcycle | Kind::Bicycle => {
                let bike = o.kind == Kind::Bicycle;
                let (wr, ww, wheel_off) = if bike {
                    (0.66, 0.05, 0.52)
                } else {
                    (0.62, 0.16, 0.68)
                };
                self.wheels(
                    x,
                    z,
                    h,
                    &[(wheel_off, 0.0), (-wheel_off, 0.0)],
                    [wr, ww, wr],
                    dist,
                    id,
                );
                if bike {
                    let frame = Cuboid::new(x, z, h, 0.0, 0.0, [0.95, 0.06], [0.42, 0.9]);
                    self.cuboid(&frame, main, dist, id);
                    let bar = Cuboid::new(x, z, h, 0.45, 0.0, [0.05, 0.55], [0.95, 1.0]);
                    self.cuboid(&bar, [30, 30, 30], dist, id);
                } else {
                    let body = Cuboid::new(x, z, h, 0.0, 0.0, [1.4, 0.45], [0.35, 0.9]);
                    self.cuboid(&body, main, dist, id);
                    let bar = Cuboid::new(x, z, h, 0.55, 0.0, [0.06, 0.75], [1.0, 1.06]);
                    self.cuboid(&bar, [30, 30, 30], dist, id);
                    if let Some(q) = self.detail(
                        &body,
                        Face::Back,
                        [0.3, 0.7, 0.7, 0.95],
                        [190, 25, 25],
                        lights_on,
                        dist,
                        id,
                    ) {
                        tail.push(q);
                    }
                    if let Some(q) = self.detail(
                        &body,
                        Face::Front,
                        [0.3, 0.7, 0.7, 0.95],
                        [235, 235, 215],
                        lights_on,
                        dist,
                        id,
                    ) {
                        head.push(q);
                    }
                }
            }
            _ => {}
        }
        if night {
            for q in tail {
                self.glow_at(centre(&q), 0.35, [255, 40, 30], 0.6);
            }
            for q in head {
                self.glow_at(centre(&q), 0.6, [255, 245, 215], 0.7);
            }
        }
    }

    /// Screen placement of an upright billboard standing at ground point (x, z): centre column,
    /// ground row and pixels per metre; `None` when behind the camera.
    fn stand(&self, x: f32, z: f32, y: f32) -> Option<(f32, f32, f32)> {
        let q = self.cam.cam_space([x, y, z]);
        if q[2] < NEAR + 0.2 {
            return None;
        }
        let (u, v) = self.cam.proj(q);
        Some((u, v, self.cam.f / q[2]))
    }

    #[allow(clippy::too_many_arguments)]
    fn person(&mut self, o: &Object, x: f32, z: f32, gait: f32, riding: bool, dist: f32, id: u16) {
        let Some((u, vg, k)) = self.stand(x, z, 0.0) else {
            return;
        };
        let [_, wid, hgt] = o.size;
        let [shirt, pants, skin] = o.colours;
        let (shirt, pants, skin) = (
            self.env.lit(shirt, dist),
            self.env.lit(pants, dist),
            self.env.lit(skin, dist),
        );
        let hw = 0.5 * wid * k;
        let m = |y: f32| vg - y * k;
        if riding {
            let s = hgt / 1.75;
            self.cv.fill_rect(
                u - 0.32 * hw,
                m(0.95 * s),
                u + 0.32 * hw,
                m(0.35),
                pants,
                id,
            );
            self.cv.fill_rect(
                u - 0.9 * hw,
                m(1.5 * s),
                u + 0.9 * hw,
                m(0.9 * s),
                shirt,
                id,
            );
            self.cv
                .fill_ellipse(u, m(1.62 * s), 0.42 * hw, 0.13 * s * k, skin, id);
            return;
        }
        let swing = 0.25 * hw * gait.sin();
        let leg_top = m(0.47 * hgt);
        self.cv.fill_rect(
            u - 0.75 * hw + swing,
            leg_top,
            u - 0.08 * hw + swing,
            vg,
            pants,
            id,
        );
        self.cv.fill_rect(
            u + 0.08 * hw - swing,
            leg_top,
            u + 0.75 * hw - swing,
            vg,
            pants,
            id,
        );
        self.cv
            .fill_rect(u - hw, m(0.82 * hgt), u + hw, leg_top + 0.5, shirt, id);
        let arm = 0.18 * hw * gait.cos();
        self.cv.fill_rect(
            u - 1.22 * hw,
            m(0.8 * hgt) + arm,
            u - hw,
            m(0.5 * hgt) + arm,
            shirt,
            id,
        );
        self.cv.fill_rect(
            u + hw,
            m(0.8 * hgt) - arm,
            u + 1.22 * hw,
            m(0.5 * hgt) - arm,
            shirt,
            id,
        );
        self.cv
            .fill_ellipse(u, m(0.905 * hgt), 0.42 * hw, 0.085 * hgt * k, skin, id);
    }

    #[allow(clippy::too_many_arguments)]
    fn traffic_light(
        &mut self,
        o: &Object,
        pose_d: f32,
        s: f32,
        toward: bool,
        arm: Option<f32>,
        phase: f32,
        dist: f32,
        id: u16,
    ) {
        let r = &self.seq.road;
        let (x, z, h) = r.point(s, pose_d);
        let pole = self.env.lit([95, 98, 100], dist);
        let (y0, y1) = match arm {
            Some(a) => (a, a + 1.0),
            None => (2.5, 3.5),
        };
        let side = pose_d.signum();
        match arm {
            Some(_) => {
                let (px, pz, _) = r.point(s, KERB.1 + 0.3);
                let p = Cuboid::new(px, pz, h, 0.0, 0.0, [0.2, 0.2], [0.0, y1 + 0.4]);
                self.cuboid(&p, [95, 98, 100], dist, 0);
                let (mx, mz, _) = r.point(s, 0.5 * (KERB.1 + 0.3 + pose_d));
                let span = KERB.1 + 0.3 - pose_d + 0.3;
                let a = Cuboid::new(mx, mz, h, 0.0, 0.0, [0.12, span], [y1 + 0.15, y1 + 0.3]);
                self.cuboid(&a, [95, 98, 100], dist, 0);
                let hang = Cuboid::new(x, z, h, 0.0, 0.0, [0.05, 0.05], [y1, y1 + 0.16]);
                self.cuboid(&hang, [95, 98, 100], dist, 0);
            }
            None => {
                let p = Cuboid::new(x, z, h, 0.0, 0.0, [0.14, 0.14], [0.0, y0]);
                self.cuboid(&p, [95, 98, 100], dist, 0);
                let _ = side;
            }
        }
        let _ = pole;
        let hous = Cuboid::new(x, z, h, 0.0, 0.0, [o.size[0], o.size[1]], [y0, y1]);
        self.cuboid(&hous, o.colours[0], dist, id);
        if !toward {
            return;
        }
        let face = Face::Back; // the face looking back toward oncoming-ego traffic
        if !hous.visible(face, [self.cam.x, self.cam.z]) {
            return;
        }
        let cyc = (self.t + phase).rem_euclid(24.0);
        let on = if cyc < 10.0 {
            2
        } else if cyc < 13.0 {
            1
        } else {
            0
        };
        let cols = [[255, 40, 30], [255, 190, 30], [40, 255, 120]];
        let q = hous.face(face);
        for (i, v) in [0.8f32, 0.5, 0.2].into_iter().enumerate() {
            let c = centre(&sub(&q, 0.5, 0.5, v, v));
            let Some((u, vv, k)) = self.stand(c[0], c[2], c[1]) else {
                continue;
            };
            let col = if i == on {
                self.env.emit(cols[i], dist)
            } else {
                self.env.lit(scale_rgb(cols[i], 0.25), dist)
            };
            self.cv.fill_ellipse(u, vv, 0.11 * k, 0.11 * k, col, id);
            if i == on && self.env.night {
                self.cv.add_glow(u, vv, (0.7 * k).max(2.0), cols[i], 0.7);
            }
        }
    }

    fn stop_sign(&mut self, x: f32, z: f32, h: f32, toward: bool, dist: f32, id: u16) {
        let p = Cuboid::new(x, z, h, 0.0, 0.0, [0.07, 0.07], [0.0, 2.1]);
        self.cuboid(&p, [150, 150, 150], dist, 0);
        let Some((u, v, k)) = self.stand(x, z, 2.1 + 0.38) else {
            return;
        };
        let r = 0.38 * k;
        let oct = |rr: f32| -> Vec<(f32, f32)> {
            (0..8)
                .map(|i| {
                    let a = (i as f32 + 0.5) * PI / 4.0;
                    (u + rr * a.cos(), v + rr * a.sin())
                })
                .collect()
        };
        if toward {
            self.cv
                .fill_convex(&oct(r), self.env.lit([240, 240, 240], dist), id);
            self.cv
                .fill_convex(&oct(0.88 * r), self.env.lit([195, 20, 25], dist), id);
            self.cv.fill_rect(
                u - 0.62 * r,
                v - 0.14 * r,
                u + 0.62 * r,
                v + 0.14 * r,
                self.env.lit([240, 240, 240], dist),
                id,
            );
        } else {
            self.cv
                .fill_convex(&oct(r), self.env.lit([140, 140, 140], dist), 0);
        }
    }

    fn tree(&mut self, o: &Object, x: f32, z: f32, dist: f32) {
        let Some((u, vg, k)) = self.stand(x, z, 0.0) else {
            return;
        };
        let [trunk_w, crown, hgt] = o.size;
        let [leaf, bark, _] = o.colours;
        self.cv.fill_rect(
            u - 0.5 * trunk_w * k,
            vg - 0.55 * hgt * k,
            u + 0.5 * trunk_w * k,
            vg,
            self.env.lit(bark, dist),
            0,
        );
        let cy = vg - 0.66 * hgt * k;
        let (rx, ry) = (0.5 * crown * k, 0.34 * hgt * k);
        self.cv
            .fill_ellipse(u, cy, rx, ry, self.env.lit(leaf, dist), 0);
        if rx > 4.0 {
            let mut r = Rng::new(o.seed);
            for _ in 0..7 {
                let (dx, dy) = (r.range(-0.6, 0.6) * rx, r.range(-0.6, 0.5) * ry);
                let kk = r.range(0.7, 1.25);
                self.cv.fill_ellipse(
                    u + dx,
                    cy + dy,
                    rx * 0.35,
                    ry * 0.3,
                    self.env.lit(scale_rgb(leaf, kk), dist),
                    0,
                );
            }
        }
    }

    fn lamp(&mut self, x: f32, z: f32, h: f32, d: f32, dist: f32) {
        let p = Cuboid::new(x, z, h, 0.0, 0.0, [0.16, 0.16], [0.0, 7.0]);
        self.cuboid(&p, [90, 92, 95], dist, 0);
        let toward = -d.signum();
        let head = Cuboid::new(x, z, h, 0.0, toward * 0.9, [0.3, 1.8], [6.9, 7.1]);
        self.cuboid(&head, [90, 92, 95], dist, 0);
        if self.env.night {
            let c = head.pt(0.0, toward * 0.9, 6.85);
            self.glow_at(c, 0.9, [255, 215, 150], 0.6);
        }
    }

    fn objects(&mut self) {
        let seq = self.seq;
        let ego = self.ego_s;
        let mut order: Vec<(f32, usize, f32, f32, f32)> = Vec::new();
        for (i, o) in seq.objects.iter().enumerate() {
            let p = o.pose(self.t, ego);
            if p.s < ego - 12.0 || p.s > ego + VIEW_AHEAD {
                continue;
            }
            let (x, z, _) = seq.road.point(p.s, p.d);
            let mut key = self.depth([x, 0.0, z]);
            if matches!(o.kind, Kind::Person { riding: true }) {
                key -= 0.3;
            }
            order.push((key, i, p.s, p.d, p.gait));
        }
        order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for (dist, i, s, d, gait) in order {
            let o = &seq.objects[i];
            let id = if o.kind.category().is_some() {
                self.owners.push(i);
                self.owners.len().min(u16::MAX as usize) as u16
            } else {
                0
            };
            let (x, z, rh) = seq.road.point(s, d);
            let h = rh + o.facing;
            match o.kind {
                Kind::Car | Kind::Truck | Kind::Bus | Kind::Motorcycle | Kind::Bicycle => {
                    self.vehicle(o, x, z, h, dist, id)
                }
                Kind::Person { riding } => self.person(o, x, z, gait, riding, dist, id),
                Kind::TrafficLight { toward, arm, phase } => {
                    self.traffic_light(o, d, s, toward, arm, phase, dist, id)
                }
                Kind::StopSign { toward } => self.stop_sign(x, z, rh, toward, dist, id),
                Kind::Tree => self.tree(o, x, z, dist),
                Kind::Lamp => self.lamp(x, z, rh, d, dist),
            }
        }
    }

    /// The ego's own headlights on the road ahead.
    fn headlights(&mut self) {
        let hz = self.cam.horizon();
        let (w, h) = (self.cv.w, self.cv.h);
        let cx = self.cam.cx;
        let col: Vec<f32> = (0..w)
            .map(|u| {
                let a = (u as f32 + 0.5 - cx) / (0.42 * w as f32);
                (-a * a).exp()
            })
            .collect();
        for y in (hz.max(0.0) as usize)..h {
            let dv = y as f32 + 0.5 - hz;
            if dv <= 0.5 {
                continue;
            }
            let dist = self.cam.f * CAMERA_HEIGHT / dv;
            let row = 2.2 * (-dist / 28.0).exp() * (1.0 - (-dist / 4.0).exp());
            if row < 0.02 {
                continue;
            }
            for (x, &c) in col.iter().enumerate() {
                let g = 1.0 + row * c;
                let p = 3 * (y * w + x);
                for ch in 0..3 {
                    let v = self.cv.rgb[p + ch] as f32 * g + 6.0 * row * c;
                    self.cv.rgb[p + ch] = v.min(255.0) as u8;
                }
            }
        }
    }

    fn rain(&mut self, r: &mut Rng) {
        let (w, h) = (self.cv.w as f32, self.cv.h as f32);
        let n = (w * h / 700.0) as usize;
        let scale = h / 600.0;
        let (c, a) = if self.env.night {
            ([150, 152, 160], 0.35)
        } else {
            ([205, 208, 215], 0.3)
        };
        for _ in 0..n {
            let x = r.range(0.0, w);
            let y = r.range(0.0, h);
            let len = r.range(8.0, 26.0) * scale;
            self.cv.blend_line(x, y, x + 0.18 * len, y + len, c, a);
        }
    }

    fn noise(&mut self, r: &mut Rng) {
        let sigma = self.env.noise;
        let k = sigma / 104.0;
        let px = self.cv.rgb.chunks_exact_mut(3);
        let mut bits = 0u64;
        let mut left = 0;
        for p in px {
            if left == 0 {
                bits = r.next_u64();
                left = 4;
            }
            let a = (bits & 0xff) as i32 + ((bits >> 8) & 0xff) as i32 - 255;
            bits >>= 16;
            left -= 1;
            let n = (a as f32 * k) as i32;
            for ch in p {
                *ch = (*ch as i32 + n).clamp(0, 255) as u8;
            }
        }
    }

    fn labels(&self) -> Vec<FrameLabel> {
        let n = self.owners.len();
        let mut bb = vec![(u32::MAX, u32::MAX, 0u32, 0u32); n];
        for y in 0..self.cv.h {
            let row = &self.cv.ids[y * self.cv.w..(y + 1) * self.cv.w];
            for (x, &id) in row.iter().enumerate() {
                if id == 0 {
                    continue;
                }
                let b = &mut bb[id as usize - 1];
                let (x, y) = (x as u32, y as u32);
                if b.0 == u32::MAX {
                    *b = (x, y, x, y);
                } else {
                    b.0 = b.0.min(x);
                    b.2 = b.2.max(x);
                    b.3 = y;
                }
            }
        }
        let mut out = Vec::new();
        for (k, b) in bb.iter().enumerate() {
            if b.0 == u32::MAX {
                continue;
            }
            let (w, h) = (b.2 - b.0 + 1, b.3 - b.1 + 1);
            if w < 2 || h < 2 {
                continue;
            }
            let o = &self.seq.objects[self.owners[k]];
            let Some(category) = o.kind.category() else {
                continue;
            };
            out.push(FrameLabel {
                track: o.track,
                category,
                bbox: [b.0 as f64, b.1 as f64, w as f64, h as f64],
            });
        }
        out
    }
}

fn centre(q: &[V3; 4]) -> V3 {
    let mut c = [0.0; 3];
    for p in q {
        for k in 0..3 {
            c[k] += 0.25 * p[k];
        }
    }
    c
}

fn wrap(a: f32) -> f32 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Render frame `fid` of `seq` at `w` x `h` pixels: the image and its labelled boxes.
pub fn render_frame(seq: &Sequence, fid: usize, w: usize, h: usize) -> (Canvas, Vec<FrameLabel>) {
    let e = seq.ego[fid.min(seq.ego.len() - 1)];
    let (x, z, heading) = seq.road.point(e.s, EGO_D);
    let f = FOCAL_PER_WIDTH * w as f32;
    let cam = Camera {
        x,
        z,
        sin: heading.sin(),
        cos: heading.cos(),
        heading,
        sp: e.pitch.sin(),
        cp: e.pitch.cos(),
        f,
        cx: 0.5 * w as f32,
        cy: HORIZON_PER_HEIGHT * h as f32,
    };
    let mut r = Renderer {
        cv: Canvas::new(w, h),
        cam,
        env: Env::new(seq.weather, seq.time),
        seq,
        t: fid as f32 / super::world::FPS,
        ego_s: e.s,
        owners: Vec::new(),
    };
    r.sky();
    r.ground_all();
    r.buildings();
    r.objects();
    let labels = r.labels();
    if r.env.night {
        r.headlights();
    }
    let mut rng = Rng::new(hash(&[seq.seed, fid as u64, 0xf4a3e]));
    if r.env.rain {
        r.rain(&mut rng);
    }
    r.noise(&mut rng);
    (r.cv, labels)
}
