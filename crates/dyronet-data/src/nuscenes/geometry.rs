//! The geometry of the nuScenes devkit's 2D export (`export_2d_annotations_as_json.py`):
//! quaternions as pyquaternion computes them, the box corners of `Box.corners()`, the projection of
//! `view_points`, and `post_process_coords` (convex hull ∩ image canvas, then min/max) with our own
//! monotone-chain hull and Sutherland–Hodgman clip instead of shapely.

/// A quaternion `(w, x, y, z)` as nuScenes stores rotations. Not necessarily unit length: like
/// pyquaternion, [`Quat::rotation_matrix`] normalises first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A row-major 3×3 matrix.
pub type Mat3 = [[f64; 3]; 3];

impl Quat {
    pub fn new(wxyz: [f64; 4]) -> Self {
        let [w, x, y, z] = wxyz;
        Self { w, x, y, z }
    }

    pub fn norm(&self) -> f64 {
        (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    fn normalised(&self) -> Self {
        let n = self.norm();
        if n > 0.0 {
            Self {
                w: self.w / n,
                x: self.x / n,
                y: self.y / n,
                z: self.z / n,
            }
        } else {
            *self
        }
    }

    /// The inverse `conj(q) / |q|²` (pyquaternion's `.inverse`).
    pub fn inverse(&self) -> Self {
        let n2 = self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z;
        Self {
            w: self.w / n2,
            x: -self.x / n2,
            y: -self.y / n2,
            z: -self.z / n2,
        }
    }

    /// The Hamilton product `self ⊗ r` (pyquaternion's `self * r`).
    pub fn mul(&self, r: &Self) -> Self {
        let (a, b) = (self, r);
        Self {
            w: a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
            x: a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
            y: a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
            z: a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
        }
    }

    /// The rotation matrix of the normalised quaternion, computed as pyquaternion does
    /// (`Q(q) · Q̄(q)ᵀ` without its first row and column), so the diagonal is `w² + x² − y² − z²`
    /// and so on rather than `1 − 2(y² + z²)`.
    pub fn rotation_matrix(&self) -> Mat3 {
        let q = self.normalised();
        let (w, x, y, z) = (q.w, q.x, q.y, q.z);
        // Rows 1..3 of the left and right multiplication matrices.
        let left = [[x, w, -z, y], [y, z, w, -x], [z, -y, x, w]];
        let right = [[x, w, z, -y], [y, -z, w, x], [z, y, -x, w]];
        let mut m = [[0.0; 3]; 3];
        for (i, l) in left.iter().enumerate() {
            for (j, r) in right.iter().enumerate() {
                m[i][j] = l[0] * r[0] + l[1] * r[1] + l[2] * r[2] + l[3] * r[3];
            }
        }
        m
    }
}

pub fn mat_vec(m: &Mat3, v: &Vec3) -> Vec3 {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

fn sub(a: &Vec3, b: &Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// A 3D box as the devkit's `Box`: centre, size `(w, l, h)` and orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3 {
    pub center: Vec3,
    /// `(width, length, height)`, nuScenes' `size` order.
    pub wlh: Vec3,
    pub orientation: Quat,
}

impl Box3 {
    /// `Box.translate(-t)` then `Box.rotate(q.inverse)`: express the box in the frame whose pose
    /// (frame → parent) is `(t, q)`.
    pub fn into_frame(&self, t: &Vec3, q: &Quat) -> Self {
        let inv = q.inverse();
        let r = inv.rotation_matrix();
        Self {
            center: mat_vec(&r, &sub(&self.center, t)),
            wlh: self.wlh,
            orientation: inv.mul(&self.orientation),
        }
    }

    /// The 8 corners (`Box.corners()`): x along the length (forward), y along the width (left),
    /// z up; corners 0–3 face forward, 4–7 backward.
    pub fn corners(&self) -> [Vec3; 8] {
        let [w, l, h] = self.wlh;
        const XS: [f64; 8] = [1., 1., 1., 1., -1., -1., -1., -1.];
        const YS: [f64; 8] = [1., -1., -1., 1., 1., -1., -1., 1.];
        const ZS: [f64; 8] = [1., 1., -1., -1., 1., 1., -1., -1.];
        let r = self.orientation.rotation_matrix();
        let mut out = [[0.0; 3]; 8];
        for (k, c) in out.iter_mut().enumerate() {
            let local = [l / 2.0 * XS[k], w / 2.0 * YS[k], h / 2.0 * ZS[k]];
            let p = mat_vec(&r, &local);
            *c = [
                p[0] + self.center[0],
                p[1] + self.center[1],
                p[2] + self.center[2],
            ];
        }
        out
    }
}

/// The image canvas of the devkit's export: `(0, 0)`–`(1600, 900)`, hard-coded there.
pub const CANVAS: (f64, f64) = (1600.0, 900.0);

/// What became of one annotation in one camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BoxOutcome {
    /// `[x1, y1, x2, y2]`: min/max of (convex hull of the projected corners) ∩ canvas.
    Kept([f64; 4]),
    /// Every corner has depth `z <= 0` (no record upstream).
    NoCornerInFront,
    /// The hull does not meet the canvas (no record upstream).
    HullOutsideImage,
    /// The hull or its intersection with the canvas is a point or a segment while meeting the
    /// canvas: the devkit crashes there (`'LineString' object has no attribute 'exterior'`); we drop
    /// the box and count it.
    Degenerate,
}

impl BoxOutcome {
    pub fn label(&self) -> &'static str {
        match self {
            Self::Kept(_) => "kept",
            Self::NoCornerInFront => "dropped_no_corner_in_front",
            Self::HullOutsideImage => "dropped_hull_outside_image",
            Self::Degenerate => "dropped_degenerate",
        }
    }
}

/// `view_points(points, K, normalize=True)` for one point: `(K·p)` divided by its third row.
pub fn project(k: &Mat3, p: &Vec3) -> [f64; 2] {
    let q = mat_vec(k, p);
    [q[0] / q[2], q[1] / q[2]]
}

/// The devkit rule for a box already in the camera frame: keep corners with `z > 0`, project them,
/// then [`hull_canvas_bounds`].
pub fn box_2d(corners_cam: &[Vec3; 8], k: &Mat3, canvas: (f64, f64)) -> BoxOutcome {
    let pts: Vec<[f64; 2]> = corners_cam
        .iter()
        .filter(|c| c[2] > 0.0)
        .map(|c| project(k, c))
        .collect();
    if pts.is_empty() {
        return BoxOutcome::NoCornerInFront;
    }
    hull_canvas_bounds(&pts, canvas)
}

/// `post_process_coords`: the bounds of `convex_hull(points) ∩ [0, W] × [0, H]`.
pub fn hull_canvas_bounds(points: &[[f64; 2]], canvas: (f64, f64)) -> BoxOutcome {
    let hull = convex_hull(points);
    let (w, h) = canvas;
    match hull.len() {
        0 => BoxOutcome::NoCornerInFront,
        1 => {
            let [x, y] = hull[0];
            if (0.0..=w).contains(&x) && (0.0..=h).contains(&y) {
                BoxOutcome::Degenerate
            } else {
                BoxOutcome::HullOutsideImage
            }
        }
        2 => {
            if segment_meets_rect(hull[0], hull[1], canvas) {
                BoxOutcome::Degenerate
            } else {
                BoxOutcome::HullOutsideImage
            }
        }
        _ => {
            let clipped = clip_to_rect(&hull, canvas);
            if clipped.is_empty() {
                return BoxOutcome::HullOutsideImage;
            }
            if polygon_area2(&clipped) == 0.0 {
                // Touches the canvas in a point or along a side only.
                return BoxOutcome::Degenerate;
            }
            let mut b = [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ];
            for [x, y] in clipped {
                b[0] = b[0].min(x);
                b[1] = b[1].min(y);
                b[2] = b[2].max(x);
                b[3] = b[3].max(y);
            }
            BoxOutcome::Kept(b)
        }
    }
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull (Andrew's monotone chain), counter-clockwise in a y-up frame, without collinear or
/// repeated points: 1 vertex for a point, 2 for a segment.
pub fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = points.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() <= 2 {
        return p;
    }
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    // Lower chain left to right, then upper chain right to left; the upper chain never pops into
    // the lower one.
    for pass in 0..2 {
        let floor = hull.len() + 1;
        let push = |q: [f64; 2], hull: &mut Vec<[f64; 2]>| {
            while hull.len() >= floor.max(2)
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        };
        if pass == 0 {
            for &q in &p {
                push(q, &mut hull);
            }
        } else {
            for &q in p.iter().rev().skip(1) {
                push(q, &mut hull);
            }
        }
    }
    hull.pop(); // the first point again
    hull
}

/// Sutherland–Hodgman clip of a convex polygon against the closed rectangle `[0, W] × [0, H]`.
pub fn clip_to_rect(poly: &[[f64; 2]], canvas: (f64, f64)) -> Vec<[f64; 2]> {
    let (w, h) = canvas;
    // (axis, bound, keep the side where coordinate >= bound?)
    let planes = [
        (0usize, 0.0, true),
        (0, w, false),
        (1, 0.0, true),
        (1, h, false),
    ];
    let mut out: Vec<[f64; 2]> = poly.to_vec();
    for (axis, bound, ge) in planes {
        if out.is_empty() {
            break;
        }
        let inside = |p: &[f64; 2]| {
            if ge {
                p[axis] >= bound
            } else {
                p[axis] <= bound
            }
        };
        let input = std::mem::take(&mut out);
        for i in 0..input.len() {
            let cur = input[i];
            let prev = input[(i + input.len() - 1) % input.len()];
            let (ci, pi) = (inside(&cur), inside(&prev));
            if ci != pi {
                // The crossing of edge prev→cur with the line coordinate[axis] = bound.
                let t = (bound - prev[axis]) / (cur[axis] - prev[axis]);
                let mut x = [
                    prev[0] + t * (cur[0] - prev[0]),
                    prev[1] + t * (cur[1] - prev[1]),
                ];
                x[axis] = bound;
                out.push(x);
            }
            if ci {
                out.push(cur);
            }
        }
    }
    out
}

/// Twice the signed area (shoelace).
fn polygon_area2(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum()
}

/// Whether the closed segment `a`–`b` meets the closed rectangle (Liang–Barsky).
fn segment_meets_rect(a: [f64; 2], b: [f64; 2], canvas: (f64, f64)) -> bool {
    let (w, h) = canvas;
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-d[0], a[0]),
        (d[0], w - a[0]),
        (-d[1], a[1]),
        (d[1], h - a[1]),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    const C: (f64, f64) = (1600.0, 900.0);

    #[test]
    fn identity_and_axis_rotations() {
        let i = Quat::new([1.0, 0.0, 0.0, 0.0]).rotation_matrix();
        assert_eq!(i, [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]]);
        // 90° about z, not normalised: x → y.
        let s = std::f64::consts::FRAC_1_SQRT_2 * 2.0;
        let r = Quat::new([s, 0.0, 0.0, s]).rotation_matrix();
        let v = mat_vec(&r, &[1.0, 0.0, 0.0]);
        assert!((v[0]).abs() < 1e-15 && (v[1] - 1.0).abs() < 1e-15 && v[2].abs() < 1e-15);
        // q ⊗ q⁻¹ = identity.
        let q = Quat::new([0.3, -0.2, 0.9, 0.1]);
        let e = q.mul(&q.inverse());
        assert!((e.w - 1.0).abs() < 1e-15 && e.x.abs() < 1e-15 && e.y.abs() < 1e-15);
    }

    #[test]
    fn into_frame_undoes_the_pose() {
        let q = Quat::new([0.9, 0.1, -0.3, 0.2]);
        let t = [10.0, -4.0, 2.0];
        let b = Box3 {
            center: [1.0, 2.0, 3.0],
            wlh: [2.0, 4.0, 1.5],
            orientation: Quat::new([1.0, 0.0, 0.0, 0.0]),
        };
        // The box at `center` in the local frame sits at R·center + t in the parent frame.
        let r = q.rotation_matrix();
        let c = mat_vec(&r, &b.center);
        let parent = Box3 {
            center: [c[0] + t[0], c[1] + t[1], c[2] + t[2]],
            orientation: q,
            ..b
        };
        let back = parent.into_frame(&t, &q);
        for (x, y) in back.corners().iter().zip(b.corners().iter()) {
            for k in 0..3 {
                assert!((x[k] - y[k]).abs() < 1e-12, "{x:?} {y:?}");
            }
        }
    }

    #[test]
    fn hull_drops_interior_and_collinear_points() {
        let h = convex_hull(&[[0., 0.], [2., 0.], [1., 0.], [2., 2.], [0., 2.], [1., 1.]]);
        assert_eq!(h.len(), 4);
        assert_eq!(convex_hull(&[[1., 1.], [1., 1.]]), vec![[1., 1.]]);
        assert_eq!(convex_hull(&[[0., 0.], [1., 1.], [2., 2.]]).len(), 2);
    }

    #[test]
    fn bounds_are_hull_intersection_not_clamped_corners() {
        // A triangle that leaves the canvas through the top-left corner region: clamping the
        // corner min/max would give y1 = 0, the intersection starts lower.
        let tri = [[-100.0, -100.0], [200.0, 100.0], [-100.0, 400.0]];
        let BoxOutcome::Kept(b) = hull_canvas_bounds(&tri, C) else {
            panic!("kept")
        };
        // ∩ = (0,0), (50,0), (200,100), (0,300): the edge to (-100,400) leaves at x = 0, y = 300,
        // where clamping the corners would give y2 = 400.
        assert_eq!([b[0], b[1], b[2]], [0.0, 0.0, 200.0]);
        assert!((b[3] - 300.0).abs() < 1e-12, "{b:?}");
    }

    #[test]
    fn drops_and_degenerate_cases() {
        assert_eq!(
            hull_canvas_bounds(&[[-10., -10.], [-5., -20.], [-1., -3.]], C),
            BoxOutcome::HullOutsideImage
        );
        assert_eq!(hull_canvas_bounds(&[[5., 5.]], C), BoxOutcome::Degenerate);
        assert_eq!(
            hull_canvas_bounds(&[[-5., 5.]], C),
            BoxOutcome::HullOutsideImage
        );
        assert_eq!(
            hull_canvas_bounds(&[[-5., 5.], [5., 5.]], C),
            BoxOutcome::Degenerate
        );
        assert_eq!(
            hull_canvas_bounds(&[[-5., 5.], [-1., 50.]], C),
            BoxOutcome::HullOutsideImage
        );
        // A triangle touching the canvas in its corner (0, 0) only.
        assert_eq!(
            hull_canvas_bounds(&[[0., 0.], [-5., -1.], [-1., -5.]], C),
            BoxOutcome::Degenerate
        );
        // A triangle sharing part of the left side only.
        assert_eq!(
            hull_canvas_bounds(&[[0., 10.], [0., 50.], [-20., 30.]], C),
            BoxOutcome::Degenerate
        );
        let corners = [[0.0, 0.0, -1.0]; 8];
        let k = [[1000., 0., 800.], [0., 1000., 450.], [0., 0., 1.]];
        assert_eq!(box_2d(&corners, &k, C), BoxOutcome::NoCornerInFront);
    }
}
