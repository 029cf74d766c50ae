//! The simulated world of one sequence: a road built from the ego's own path, the ego's motion
//! schedule (stop / straight / turning), and every object with its own trajectory.
//!
//! The schedule comes in two modes ([`ScheduleMode`]). `classic` (the first worlds, and the one
//! the bundled bank was trained on) holds each state for 2 to 7 s, so a 4 s clip often shows one
//! state at one constant speed. `varying` (the default) changes state every 1 to 4 s (median
//! 2.5 s) with real transitions under acceleration limits ([`VARYING_ACCEL`], [`VARYING_BRAKE`]):
//! pulling away, braking to a stop, changing speed, turning in and out; and while the ego stands, a
//! moving vehicle is kept in view so that the frame difference of a stop is other traffic, not only
//! sensor noise.
//!
//! Coordinates: the ground plane is (x, z) in metres, y is up. A point on the road is addressed by
//! arc length `s` along the road centreline and lateral offset `d` (positive to the right of the
//! direction of travel). Right-hand traffic: the ego drives at `d = EGO_D`.

use super::raster::Rgb;
use super::rng::Rng;

/// Frames per second of every sequence (Argoverse-HD, SPEC §5.4).
pub const FPS: f32 = 30.0;
/// Lateral offset of the ego lane centre.
pub const EGO_D: f32 = 1.65;
/// Lane width.
pub const LANE: f32 = 3.3;
/// Lateral offsets of the road layout (right side; the left side mirrors it).
pub const BIKE_LANE: (f32, f32) = (6.6, 8.1);
pub const PARKING: (f32, f32) = (8.1, 10.4);
pub const KERB: (f32, f32) = (10.4, 10.6);
pub const SIDEWALK: (f32, f32) = (10.6, 14.0);
pub const VERGE: (f32, f32) = (14.0, 22.0);
/// Smallest turning radius of the road, so the ground strips never fold over on the inside.
pub const MIN_RADIUS: f32 = 24.0;
/// How far ahead the world is drawn.
pub const VIEW_AHEAD: f32 = 230.0;
/// Length of the cross street at an intersection (along s).
pub const CROSS_LEN: f32 = 14.0;

/// Acceleration range of the `varying` schedule's speed-ups (drawn per segment), m/s².
pub const VARYING_ACCEL: (f32, f32) = (2.0, 3.0);
/// Deceleration range of the `varying` schedule's slow-downs and stops (drawn per segment; a stop
/// from high speed brakes harder, up to the top of the range, so it takes at most 4.4 s), m/s².
pub const VARYING_BRAKE: (f32, f32) = (3.5, 5.0);
/// Acceleration limits of the `classic` schedule (speeding up, braking), m/s².
pub const CLASSIC_LIMITS: (f32, f32) = (2.5, 4.0);

/// How the ego's motion schedule is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ScheduleMode {
    /// Segments of 2 to 7 s cycling stop / straight (slow, medium, fast) / turning, the first at
    /// its target speed; accelerating at up to 2.5 m/s², braking at up to 4 m/s², the yaw ramping
    /// over 0.7 s. Exactly the generator of the first synthetic worlds (same seed, same bytes).
    Classic,
    /// Segments of about 1 to 4 s (median 2.5 s; a stop from 22 m/s up to 5.4 s), each a
    /// transition through the acceleration limits [`VARYING_ACCEL`] / [`VARYING_BRAKE`] followed
    /// by a hold of 0.3 to 1 s: pulling away from a stop, braking to one, speeding up by 2.4 to
    /// 7.2 m/s or slowing down by 2.1 to 6 m/s (2.5 to 22 m/s), or turning at 6 to 10 m/s and 12
    /// to 22 deg/s with the yaw ramping over 0.5 s. The first segment, at any speed, holds 0.8 to
    /// 1.6 s, and the first change is always one of motion state, so a 4 s clip holds two or more
    /// motion states or a speed range of 8 m/s or more. While the ego stands, a moving vehicle is
    /// kept in view.
    #[default]
    Varying,
}

impl ScheduleMode {
    pub const ALL: [ScheduleMode; 2] = [Self::Classic, Self::Varying];

    pub fn name(self) -> &'static str {
        match self {
            Self::Classic => "classic",
            Self::Varying => "varying",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }
}

impl std::fmt::Display for ScheduleMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Weather of a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Weather {
    Sunny,
    Cloudy,
    Rainy,
}

impl Weather {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sunny => "sunny",
            Self::Cloudy => "cloudy",
            Self::Rainy => "rainy",
        }
    }
}

/// Lighting of a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeOfDay {
    Day,
    Night,
}

impl TimeOfDay {
    pub fn name(self) -> &'static str {
        match self {
            Self::Day => "day",
            Self::Night => "night",
        }
    }
}

/// The labelled ego motion state of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MotionState {
    /// Speed below 0.3 m/s.
    Stop,
    /// Moving with |yaw rate| below 3 deg/s.
    Straight,
    /// Moving with |yaw rate| of 3 deg/s or more.
    Turning,
}

impl MotionState {
    pub const ALL: [MotionState; 3] = [Self::Stop, Self::Straight, Self::Turning];

    pub fn name(self) -> &'static str {
        match self {
            Self::Stop => "stop",
            Self::Straight => "straight",
            Self::Turning => "turning",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }

    fn classify(speed: f32, yaw_rate_rad: f32) -> Self {
        if speed < 0.3 {
            Self::Stop
        } else if yaw_rate_rad.abs().to_degrees() >= 3.0 {
            Self::Turning
        } else {
            Self::Straight
        }
    }
}

/// The ego state at one frame.
#[derive(Debug, Clone, Copy)]
pub struct EgoFrame {
    /// Arc length along the road.
    pub s: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Yaw rate, rad/s (positive = turning right).
    pub yaw_rate: f32,
    pub state: MotionState,
    /// Camera pitch from road roughness, rad.
    pub pitch: f32,
}

/// The road centreline, sampled every metre of arc length.
#[derive(Debug, Clone)]
pub struct Road {
    s0: f32,
    x: Vec<f32>,
    z: Vec<f32>,
    h: Vec<f32>,
}

impl Road {
    /// Centreline position and heading at arc length `s` (straight extrapolation off the ends).
    pub fn at(&self, s: f32) -> (f32, f32, f32) {
        let n = self.x.len();
        let u = s - self.s0;
        if u <= 0.0 {
            let h = self.h[0];
            return (self.x[0] + u * h.sin(), self.z[0] + u * h.cos(), h);
        }
        let i = u.floor() as usize;
        if i + 1 >= n {
            let h = self.h[n - 1];
            let e = u - (n - 1) as f32;
            return (self.x[n - 1] + e * h.sin(), self.z[n - 1] + e * h.cos(), h);
        }
        let f = u - i as f32;
        (
            self.x[i] + (self.x[i + 1] - self.x[i]) * f,
            self.z[i] + (self.z[i + 1] - self.z[i]) * f,
            self.h[i] + (self.h[i + 1] - self.h[i]) * f,
        )
    }

    /// World point at arc length `s`, lateral offset `d`, and the road heading there.
    #[inline]
    pub fn point(&self, s: f32, d: f32) -> (f32, f32, f32) {
        let (x, z, h) = self.at(s);
        (x + d * h.cos(), z - d * h.sin(), h)
    }

    /// Largest |curvature| (1/m) over `[s0, s1]`.
    pub fn max_curvature(&self, s0: f32, s1: f32) -> f32 {
        let mut k: f32 = 0.0;
        let mut s = s0;
        while s < s1 {
            let (_, _, a) = self.at(s);
            let (_, _, b) = self.at(s + 1.0);
            k = k.max((b - a).abs());
            s += 1.0;
        }
        k
    }
}

/// A controllable part of a sequence's motion schedule: the speed follows `speed` within the
/// acceleration limits, the yaw rate ramps to `yaw` and back over `yaw_ramp` seconds at the ends.
#[derive(Debug, Clone, Copy)]
struct Segment {
    frames: usize,
    speed: f32,
    yaw: f32,
    /// Largest speed-up and slow-down, m/s².
    accel: f32,
    brake: f32,
    /// Seconds of the yaw ramp at each end.
    yaw_ramp: f32,
}

/// How an object moves.
#[derive(Debug, Clone, Copy)]
pub enum Motion {
    /// Along the road at lateral `d`: `s(t) = s0 + v t`.
    Along { s0: f32, v: f32, d: f32 },
    /// Across the road at `s`: `d(t) = clamp(d0 + vd (t - t0))` within `[lo, hi]`.
    Crossing {
        s: f32,
        d0: f32,
        vd: f32,
        t0: f32,
        lo: f32,
        hi: f32,
    },
    /// In the ego lane ahead of the ego, at a gap that varies with the distance driven.
    Lead { gap: f32, amp: f32, freq: f32 },
}

/// What an object is; the first eight map to the Argoverse-HD classes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    Car,
    Truck,
    Bus,
    Motorcycle,
    Bicycle,
    /// `riding`: seated on the bicycle or motorcycle at the same place.
    Person {
        riding: bool,
    },
    /// `toward`: the lamps face the ego; `arm`: hangs from a mast arm at this height.
    TrafficLight {
        toward: bool,
        arm: Option<f32>,
        phase: f32,
    },
    /// `toward`: the sign faces the ego (a sign seen from behind is not labelled).
    StopSign {
        toward: bool,
    },
    Tree,
    Lamp,
}

impl Kind {
    /// Argoverse-HD category id (SPEC §5.2), or `None` for unlabelled scenery.
    pub fn category(self) -> Option<i64> {
        match self {
            Self::Person { .. } => Some(0),
            Self::Bicycle => Some(1),
            Self::Car => Some(2),
            Self::Motorcycle => Some(3),
            Self::Bus => Some(4),
            Self::Truck => Some(5),
            Self::TrafficLight { .. } => Some(6),
            Self::StopSign { toward: true } => Some(7),
            Self::StopSign { toward: false } | Self::Tree | Self::Lamp => None,
        }
    }
}

/// One object with its own motion.
#[derive(Debug, Clone)]
pub struct Object {
    pub kind: Kind,
    /// Track id, unique within the sequence.
    pub track: i64,
    pub motion: Motion,
    /// Heading relative to the road direction, rad (0 = along, PI = oncoming).
    pub facing: f32,
    /// Length, width, height in metres.
    pub size: [f32; 3],
    /// Main, secondary and detail colours.
    pub colours: [Rgb; 3],
    pub seed: u64,
}

/// The pose of an object at one time.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    pub s: f32,
    pub d: f32,
    /// Heading relative to the road.
    pub facing: f32,
    /// Walk-cycle phase in radians (persons).
    pub gait: f32,
}

impl Object {
    pub fn pose(&self, t: f32, ego_s: f32) -> Pose {
        match self.motion {
            Motion::Along { s0, v, d } => Pose {
                s: s0 + v * t,
                d,
                facing: self.facing,
                gait: v.abs() * t * 4.0,
            },
            Motion::Crossing {
                s,
                d0,
                vd,
                t0,
                lo,
                hi,
            } => {
                let raw = d0 + vd * (t - t0).max(0.0);
                let d = raw.clamp(lo, hi);
                let walking = raw > lo && raw < hi && t > t0;
                Pose {
                    s,
                    d,
                    facing: self.facing,
                    gait: if walking { (d - d0) * 4.0 } else { 0.0 },
                }
            }
            Motion::Lead { gap, amp, freq } => Pose {
                // The gap varies with the distance driven, so it holds still while the ego stops.
                s: ego_s + gap + amp * (freq * 0.1 * ego_s).sin(),
                d: EGO_D,
                facing: 0.0,
                gait: 0.0,
            },
        }
    }
}

/// A building block beside the road, in road coordinates.
#[derive(Debug, Clone)]
pub struct Building {
    pub s0: f32,
    pub s1: f32,
    /// Signed lateral offsets of the facade and the back (|near| < |far|).
    pub d_near: f32,
    pub d_far: f32,
    pub height: f32,
    pub wall: Rgb,
    pub window: Rgb,
    pub floor_h: f32,
    pub col_w: f32,
    pub seed: u64,
}

/// An intersection with a cross street starting at `s`.
#[derive(Debug, Clone, Copy)]
pub struct Intersection {
    pub s: f32,
    /// Traffic lights (else stop signs).
    pub lights: bool,
}

/// Everything about one sequence; frames are rendered from it as pure functions of the frame index.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub name: String,
    pub weather: Weather,
    pub time: TimeOfDay,
    pub road: Road,
    pub ego: Vec<EgoFrame>,
    pub objects: Vec<Object>,
    pub buildings: Vec<Building>,
    pub intersections: Vec<Intersection>,
    pub seed: u64,
    /// Azimuth phase of the distant skyline and clouds.
    pub sky_seed: u64,
    /// How the ego schedule was built.
    pub schedule: ScheduleMode,
}

const CAR_COLOURS: [Rgb; 10] = [
    [235, 235, 232],
    [30, 30, 34],
    [160, 163, 168],
    [95, 98, 104],
    [150, 25, 28],
    [30, 55, 120],
    [25, 70, 45],
    [190, 175, 140],
    [120, 20, 40],
    [200, 200, 205],
];
const SHIRTS: [Rgb; 8] = [
    [200, 40, 40],
    [40, 80, 170],
    [230, 230, 225],
    [30, 30, 30],
    [60, 140, 70],
    [230, 180, 40],
    [120, 60, 140],
    [150, 150, 150],
];
const PANTS: [Rgb; 4] = [[35, 45, 80], [25, 25, 28], [150, 130, 95], [80, 80, 85]];
const SKIN: [Rgb; 4] = [
    [235, 200, 170],
    [200, 150, 110],
    [140, 95, 65],
    [90, 60, 40],
];
const WALLS: [Rgb; 7] = [
    [150, 80, 60],
    [175, 165, 150],
    [200, 190, 165],
    [120, 120, 125],
    [90, 110, 130],
    [210, 205, 195],
    [110, 75, 55],
];

fn pick(r: &mut Rng, c: &[Rgb]) -> Rgb {
    c[r.below(c.len())]
}

/// Build the ego schedule: segments whose target states cycle through stop, straight (slow to
/// fast) and turning, in a seed-dependent order.
fn schedule(r: &mut Rng, frames: usize) -> Vec<Segment> {
    let mut segs = Vec::new();
    let mut total = 0;
    let mut last = usize::MAX;
    while total < frames {
        let mut k = r.weighted(&[0.25, 0.45, 0.3]);
        if k == last && k != 1 {
            k = 1;
        }
        last = k;
        let secs = match k {
            0 => r.range(2.5, 6.0),
            1 => r.range(2.0, 7.0),
            _ => r.range(2.0, 4.5),
        };
        let (speed, yaw) = match k {
            0 => (0.0, 0.0),
            1 => {
                // Slow, medium or fast.
                let band = r.below(3);
                let (lo, hi) = [(2.0, 7.0), (7.0, 13.0), (13.0, 22.0)][band];
                (r.range(lo, hi), 0.0)
            }
            _ => (
                r.range(6.0, 10.0),
                r.sign() * r.range(12.0, 22.0).to_radians(),
            ),
        };
        let n = (secs * FPS) as usize;
        segs.push(Segment {
            frames: n,
            speed,
            yaw,
            accel: CLASSIC_LIMITS.0,
            brake: CLASSIC_LIMITS.1,
            yaw_ramp: 0.7,
        });
        total += n;
    }
    segs
}

/// What a `varying` segment does (its motion state once the target is reached).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    Stop,
    Straight,
    Turn,
}

/// Build the `varying` ego schedule: short segments, each a transition to a new target through
/// the acceleration limits followed by a short hold, so a few seconds see several states.
///
/// Each segment lasts at least the time its transition needs at the drawn rate plus its hold, so
/// every target is reached (the speed at a segment's start is the previous target).
fn schedule_varying(r: &mut Rng, frames: usize) -> Vec<Segment> {
    const YAW_RAMP: f32 = 0.5;
    /// A turn lasts long enough for the yaw to ramp fully in and out.
    const MIN_TURN: f32 = 1.3;
    let turn_yaw = |r: &mut Rng| r.sign() * r.range(12.0, 22.0).to_radians();
    let to_frames = |secs: f32| (secs * FPS).ceil() as usize;
    let mut segs = Vec::new();
    // The first segment starts at its target speed: any state, any speed.
    let (mut kind, mut v, yaw) = match r.weighted(&[0.25, 0.55, 0.2]) {
        0 => (Target::Stop, 0.0, 0.0),
        1 => {
            let band = r.weighted(&[0.2, 0.3, 0.5]);
            let (lo, hi) = [(2.5, 7.0), (7.0, 13.0), (13.0, 22.0)][band];
            (Target::Straight, r.range(lo, hi), 0.0)
        }
        _ => (Target::Turn, r.range(6.0, 10.0), turn_yaw(r)),
    };
    let mut secs = r.range(0.8, 1.6);
    if kind == Target::Turn {
        secs = secs.max(MIN_TURN);
    }
    let mut total = to_frames(secs);
    segs.push(Segment {
        frames: total,
        speed: v,
        yaw,
        accel: VARYING_ACCEL.1,
        brake: VARYING_BRAKE.1,
        yaw_ramp: YAW_RAMP,
    });
    let mut first_change = true;
    while total < frames {
        let accel = r.range(VARYING_ACCEL.0, VARYING_ACCEL.1);
        let mut brake = r.range(VARYING_BRAKE.0, VARYING_BRAKE.1);
        // The next state differs from this one; a change of speed band alone is not the first
        // change (so that a short clip always shows two motion states or a large speed range).
        let next = match kind {
            Target::Stop => {
                if r.chance(0.8) {
                    Target::Straight
                } else {
                    Target::Turn
                }
            }
            // Weights of stop, straight, turn. Fast: mostly brake to a stop; slow: speed up.
            Target::Straight => match r.weighted(if v >= 10.0 {
                &[0.45, 0.3, 0.25]
            } else {
                &[0.2, 0.55, 0.25]
            }) {
                0 => Target::Stop,
                1 if !first_change => Target::Straight,
                _ => Target::Turn,
            },
            Target::Turn => {
                if r.chance(0.7) {
                    Target::Straight
                } else {
                    Target::Stop
                }
            }
        };
        let (target, yaw) = match next {
            Target::Stop => {
                // From high speed brake harder, so that a stop takes at most 4.4 s.
                brake = brake.max(v / 4.0).min(VARYING_BRAKE.1);
                (0.0, 0.0)
            }
            Target::Turn => (r.range(6.0, 10.0), turn_yaw(r)),
            Target::Straight => {
                // Pull away / speed up at low speed, slow down at high speed, either between.
                let up = if v < 10.0 {
                    true
                } else if v > 16.0 {
                    false
                } else {
                    r.chance(0.5)
                };
                let t = if up {
                    v + accel * r.range(1.2, 2.4)
                } else {
                    v - brake * r.range(0.6, 1.2)
                };
                (t.clamp(2.5, 22.0), 0.0)
            }
        };
        let rate = if target > v { accel } else { brake };
        let transition = (target - v).abs() / rate;
        let mut secs = transition + r.range(0.3, 1.0);
        if next == Target::Turn {
            secs = secs.max(MIN_TURN);
        }
        let n = to_frames(secs);
        segs.push(Segment {
            frames: n,
            speed: target,
            yaw,
            accel,
            brake,
            yaw_ramp: YAW_RAMP,
        });
        total += n;
        kind = next;
        v = target;
        first_change = false;
    }
    segs
}

/// Simulate the ego and build the road from its path.
fn simulate_ego(r: &mut Rng, frames: usize, mode: ScheduleMode) -> (Vec<EgoFrame>, Road) {
    let segs = match mode {
        ScheduleMode::Classic => schedule(r, frames),
        ScheduleMode::Varying => schedule_varying(r, frames),
    };
    let dt = 1.0 / FPS;
    let bob_phase = r.range(0.0, std::f32::consts::TAU);
    let mut v = segs[0].speed;
    let mut s = 0.0f32;
    let mut heading = 0.0f32;
    let mut ego = Vec::with_capacity(frames);
    let mut path: Vec<(f32, f32)> = Vec::with_capacity(frames + 1);
    let (mut seg_i, mut in_seg) = (0usize, 0usize);
    for f in 0..frames {
        let seg = segs[seg_i.min(segs.len() - 1)];
        let ramp = seg.yaw_ramp * FPS;
        let t = f as f32 * dt;
        // Yaw ramps in and out over `yaw_ramp` s at the segment's ends; capped by the minimum
        // radius.
        let edge = (in_seg as f32).min((seg.frames - in_seg) as f32);
        let k = (edge / ramp).min(1.0);
        let mut w = seg.yaw * k * (v / 4.0).min(1.0);
        let wmax = v / MIN_RADIUS;
        w = w.clamp(-wmax, wmax);
        if v < 0.05 {
            w = 0.0;
        }
        let pitch = 0.0035 * (v / 20.0).min(1.0) * (t * 9.0 + bob_phase).sin()
            + 0.0015 * (v / 20.0).min(1.0) * (t * 23.0 + 2.0 * bob_phase).sin();
        ego.push(EgoFrame {
            s,
            speed: v,
            yaw_rate: w,
            state: MotionState::classify(v, w),
            pitch,
        });
        path.push((s, heading));
        s += v * dt;
        heading += w * dt;
        // Speed follows the target with comfortable limits.
        let dv = (seg.speed - v).clamp(-seg.brake * dt, seg.accel * dt);
        v = (v + dv).max(0.0);
        in_seg += 1;
        if in_seg >= seg.frames {
            seg_i += 1;
            in_seg = 0;
        }
    }
    path.push((s, heading));
    // Road heading on a 1 m grid: straight before the start, the ego's heading along its path,
    // then the last curvature fading out, then gentle random bends.
    let s_start = -80.0f32;
    let s_end = s + VIEW_AHEAD + 120.0;
    let n = (s_end - s_start).ceil() as usize + 1;
    let mut h = Vec::with_capacity(n);
    let last_k = ego.last().map_or(0.0, |e| {
        if e.speed > 0.5 {
            e.yaw_rate / e.speed
        } else {
            0.0
        }
    });
    let mut j = 0usize;
    let mut ext_h = heading;
    let mut ext_k = last_k;
    let bend_k = r.range(-1.0, 1.0) / 600.0;
    for i in 0..n {
        let si = s_start + i as f32;
        if si <= 0.0 {
            h.push(0.0);
        } else if si <= s {
            while j + 1 < path.len() && path[j + 1].0 < si {
                j += 1;
            }
            let (sa, ha) = path[j];
            let (sb, hb) = path[(j + 1).min(path.len() - 1)];
            let f = if sb > sa { (si - sa) / (sb - sa) } else { 1.0 };
            h.push(ha + (hb - ha) * f.clamp(0.0, 1.0));
        } else {
            ext_k = ext_k * 0.97 + bend_k * 0.03;
            ext_h += ext_k;
            h.push(ext_h);
        }
    }
    let mut x = vec![0.0f32; n];
    let mut z = vec![0.0f32; n];
    // Anchor s = 0 at the origin.
    let i0 = (-s_start) as usize;
    for i in i0 + 1..n {
        let a = 0.5 * (h[i - 1] + h[i]);
        x[i] = x[i - 1] + a.sin();
        z[i] = z[i - 1] + a.cos();
    }
    for i in (0..i0).rev() {
        let a = 0.5 * (h[i + 1] + h[i]);
        x[i] = x[i + 1] - a.sin();
        z[i] = z[i + 1] - a.cos();
    }
    (
        ego,
        Road {
            s0: s_start,
            x,
            z,
            h,
        },
    )
}

/// A random sequence name shaped like an Argoverse log id (8-4-4-4-12 hex).
fn log_name(r: &mut Rng) -> String {
    let a = r.next_u64();
    let b = r.next_u64();
    format!(
        "{:08x}-{:04x}-{:04x}-{:04x}-{:012x}",
        a >> 32,
        (a >> 16) & 0xffff,
        a & 0xffff,
        b >> 48,
        b & 0xffff_ffff_ffff
    )
}

impl Sequence {
    /// Generate one sequence of `frames` frames with the ego schedule of `schedule`.
    pub fn generate(
        seed: u64,
        frames: usize,
        weather: Weather,
        time: TimeOfDay,
        schedule: ScheduleMode,
    ) -> Self {
        let root = Rng::new(seed);
        let mut r_name = root.fork(1);
        let mut r_ego = root.fork(2);
        let mut r = root.fork(3);
        let name = log_name(&mut r_name);
        let (ego, road) = simulate_ego(&mut r_ego, frames.max(1), schedule);
        let duration = frames as f32 / FPS;
        let s_last = ego.last().map_or(0.0, |e| e.s);
        let (s_lo, s_hi) = (-40.0f32, s_last + VIEW_AHEAD + 20.0);
        let mut objects: Vec<Object> = Vec::new();
        let mut track = 1i64;
        let mut add = |objects: &mut Vec<Object>, o: Object| {
            let mut o = o;
            o.track = track;
            track += 1;
            objects.push(o);
        };

        // Intersections.
        let mut intersections = Vec::new();
        let mut s = r.range(25.0, 90.0);
        while s < s_hi {
            if road.max_curvature(s - 20.0, s + CROSS_LEN + 20.0) < 1.0 / 300.0 {
                intersections.push(Intersection {
                    s,
                    lights: r.chance(0.75),
                });
            }
            s += r.range(60.0, 130.0);
        }
        let near_crossing = |s: f32, margin: f32| {
            intersections
                .iter()
                .any(|x| s > x.s - margin && s < x.s + CROSS_LEN + margin)
        };

        // Traffic in lanes: one flow speed per lane so vehicles never overlap.
        let vehicle = |r: &mut Rng| -> (Kind, [f32; 3], [Rgb; 3]) {
            let k = r.weighted(&[0.74, 0.13, 0.07, 0.06]);
            let main = pick(r, &CAR_COLOURS);
            match k {
                0 => (
                    Kind::Car,
                    [r.range(4.0, 4.9), r.range(1.75, 1.95), r.range(1.4, 1.75)],
                    [main, [40, 50, 60], [200, 30, 30]],
                ),
                1 => (
                    Kind::Truck,
                    [r.range(6.5, 10.0), 2.5, r.range(3.0, 3.8)],
                    [
                        main,
                        pick(r, &[[225, 225, 220], [180, 180, 175], [140, 40, 30]]),
                        [200, 30, 30],
                    ],
                ),
                2 => (
                    Kind::Bus,
                    [r.range(11.0, 12.5), 2.55, 3.2],
                    [
                        pick(
                            r,
                            &[
                                [230, 190, 30],
                                [40, 90, 170],
                                [235, 235, 230],
                                [180, 40, 40],
                            ],
                        ),
                        [40, 50, 60],
                        [200, 30, 30],
                    ],
                ),
                _ => (
                    Kind::Motorcycle,
                    [2.0, 0.7, 1.2],
                    [
                        pick(r, &[[30, 30, 30], [170, 20, 20], [40, 60, 150]]),
                        [60, 60, 60],
                        [200, 30, 30],
                    ],
                ),
            }
        };
        let lanes: [(f32, f32, f32); 3] = [
            (EGO_D + LANE, r.range(7.0, 13.0), 0.0),
            (-EGO_D, -r.range(8.0, 14.0), std::f32::consts::PI),
            (-EGO_D - LANE, -r.range(8.0, 14.0), std::f32::consts::PI),
        ];
        for (d, v, facing) in lanes {
            let reach = v.abs() * duration;
            let mut s = s_lo - reach - r.range(0.0, 40.0);
            while s < s_hi + reach {
                let (kind, size, colours) = vehicle(&mut r);
                let len = size[0];
                add(
                    &mut objects,
                    Object {
                        kind,
                        track: 0,
                        motion: Motion::Along { s0: s, v, d },
                        facing,
                        size,
                        colours,
                        seed: r.next_u64(),
                    },
                );
                if kind == Kind::Motorcycle {
                    let p = person(&mut r, true);
                    add(
                        &mut objects,
                        Object {
                            motion: Motion::Along { s0: s, v, d },
                            facing,
                            ..p
                        },
                    );
                }
                s += len + r.range(8.0, 70.0);
            }
        }
        // A lead vehicle in the ego lane in most sequences.
        if r.chance(0.6) {
            let (kind, size, colours) = vehicle(&mut r);
            let kind = if kind == Kind::Motorcycle {
                Kind::Car
            } else {
                kind
            };
            let size = if kind == Kind::Car {
                size
            } else {
                [size[0], size[1], size[2]]
            };
            add(
                &mut objects,
                Object {
                    kind,
                    track: 0,
                    motion: Motion::Lead {
                        gap: r.range(14.0, 40.0),
                        amp: r.range(2.0, 8.0),
                        freq: r.range(0.1, 0.4),
                    },
                    facing: 0.0,
                    size,
                    colours,
                    seed: r.next_u64(),
                },
            );
        }
        // Parked vehicles.
        for side in [1.0f32, -1.0] {
            let d = side * 0.5 * (PARKING.0 + PARKING.1);
            let mut s = s_lo + r.range(0.0, 10.0);
            while s < s_hi {
                if !near_crossing(s, 6.0) && r.chance(0.35) {
                    let truck = r.chance(0.15);
                    let size = if truck {
                        [r.range(5.5, 7.5), 2.3, r.range(2.6, 3.2)]
                    } else {
                        [r.range(4.0, 4.8), 1.8, r.range(1.4, 1.7)]
                    };
                    add(
                        &mut objects,
                        Object {
                            kind: if truck { Kind::Truck } else { Kind::Car },
                            track: 0,
                            motion: Motion::Along { s0: s, v: 0.0, d },
                            facing: if side > 0.0 {
                                0.0
                            } else {
                                std::f32::consts::PI
                            },
                            size,
                            colours: [pick(&mut r, &CAR_COLOURS), [220, 220, 215], [200, 30, 30]],
                            seed: r.next_u64(),
                        },
                    );
                }
                s += r.range(6.0, 9.0);
            }
        }
        // Cyclists in the bike lanes.
        for side in [1.0f32, -1.0] {
            let d = side * 0.5 * (BIKE_LANE.0 + BIKE_LANE.1);
            let v = side * r.range(3.0, 6.0);
            let reach = v.abs() * duration;
            let mut s = s_lo - reach + r.range(0.0, 60.0);
            while s < s_hi + reach {
                let facing = if side > 0.0 {
                    0.0
                } else {
                    std::f32::consts::PI
                };
                add(
                    &mut objects,
                    Object {
                        kind: Kind::Bicycle,
                        track: 0,
                        motion: Motion::Along { s0: s, v, d },
                        facing,
                        size: [1.75, 0.55, 1.05],
                        colours: [
                            pick(
                                &mut r,
                                &[[180, 30, 30], [30, 30, 30], [40, 120, 180], [220, 220, 220]],
                            ),
                            [20, 20, 20],
                            [90, 90, 90],
                        ],
                        seed: r.next_u64(),
                    },
                );
                let p = person(&mut r, true);
                add(
                    &mut objects,
                    Object {
                        motion: Motion::Along { s0: s, v, d },
                        facing,
                        ..p
                    },
                );
                s += r.range(60.0, 220.0);
            }
        }
        // Pedestrians on the sidewalks, walking or standing.
        for side in [1.0f32, -1.0] {
            let mut s = s_lo + r.range(0.0, 5.0);
            while s < s_hi + 60.0 {
                let d = side * r.range(SIDEWALK.0 + 0.5, SIDEWALK.1 - 0.4);
                let v = if r.chance(0.25) {
                    0.0
                } else {
                    r.sign() * r.range(0.8, 1.6)
                };
                let p = person(&mut r, false);
                add(
                    &mut objects,
                    Object {
                        motion: Motion::Along { s0: s, v, d },
                        facing: if v >= 0.0 { 0.0 } else { std::f32::consts::PI },
                        ..p
                    },
                );
                s += r.range(9.0, 45.0);
            }
        }
        // Intersection furniture: crossing pedestrians, lights or stop signs, lamps.
        for x in &intersections {
            let n = r.below(4);
            for _ in 0..n {
                let dir = r.sign();
                let p = person(&mut r, false);
                add(
                    &mut objects,
                    Object {
                        motion: Motion::Crossing {
                            s: x.s - r.range(1.2, 3.8),
                            d0: -dir * r.range(11.0, 13.5),
                            vd: dir * r.range(1.0, 1.6),
                            t0: r.range(0.0, duration.max(1.0)),
                            lo: -13.5,
                            hi: 13.5,
                        },
                        facing: dir * std::f32::consts::FRAC_PI_2,
                        ..p
                    },
                );
            }
            let fixed = |s: f32, d: f32| Motion::Along { s0: s, v: 0.0, d };
            if x.lights {
                let phase = r.range(0.0, 30.0);
                let housing = [[40, 40, 35], [25, 25, 25], [120, 120, 120]];
                let tl = |toward: bool, arm: Option<f32>| Object {
                    kind: Kind::TrafficLight { toward, arm, phase },
                    track: 0,
                    motion: fixed(0.0, 0.0),
                    facing: 0.0,
                    size: [0.3, 0.36, 1.0],
                    colours: housing,
                    seed: 0,
                };
                let far = x.s + CROSS_LEN + 1.0;
                for (s, d, toward, arm) in [
                    (x.s - 1.0, KERB.1 + 0.3, true, None),
                    (far, -(KERB.1 + 0.3), true, None),
                    (far, EGO_D, true, Some(5.6)),
                    (far, EGO_D + LANE, true, Some(5.6)),
                    (x.s - 1.0, -(KERB.1 + 0.3), false, None),
                    // Signals for the cross street, seen from the side.
                    (x.s + CROSS_LEN + 1.0, KERB.1 + 0.3, false, None),
                    (x.s - 1.0, KERB.1 + 0.8, false, Some(5.2)),
                ] {
                    add(
                        &mut objects,
                        Object {
                            motion: fixed(s, d),
                            seed: r.next_u64(),
                            ..tl(toward, arm)
                        },
                    );
                }
            } else {
                for (s, d, toward) in [
                    (x.s - 1.5, KERB.1 + 0.3, true),
                    (x.s + CROSS_LEN + 1.5, -(KERB.1 + 0.3), false),
                ] {
                    add(
                        &mut objects,
                        Object {
                            kind: Kind::StopSign { toward },
                            track: 0,
                            motion: fixed(s, d),
                            facing: 0.0,
                            size: [0.05, 0.76, 2.1],
                            colours: [[190, 20, 25], [240, 240, 240], [130, 130, 130]],
                            seed: r.next_u64(),
                        },
                    );
                }
            }
        }
        // Roadside trees and lamps (unlabelled).
        for side in [1.0f32, -1.0] {
            let mut s = s_lo + r.range(0.0, 8.0);
            while s < s_hi + 60.0 {
                if !near_crossing(s, 3.0) {
                    let tree = r.chance(0.7);
                    add(
                        &mut objects,
                        Object {
                            kind: if tree { Kind::Tree } else { Kind::Lamp },
                            track: 0,
                            motion: Motion::Along {
                                s0: s,
                                v: 0.0,
                                d: side * (SIDEWALK.0 + 0.45),
                            },
                            facing: 0.0,
                            size: if tree {
                                [0.3, r.range(2.5, 4.2), r.range(5.0, 8.5)]
                            } else {
                                [0.2, 0.2, 7.0]
                            },
                            colours: [
                                pick(
                                    &mut r,
                                    &[[55, 95, 40], [40, 80, 35], [75, 105, 45], [60, 85, 50]],
                                ),
                                [85, 60, 40],
                                [255, 220, 150],
                            ],
                            seed: r.next_u64(),
                        },
                    );
                }
                s += r.range(9.0, 20.0);
            }
        }

        // Varying schedule: while the ego stands, keep a moving vehicle in view (one more car in
        // the adjacent lane where none is), so a stop's frame difference is traffic, not noise.
        // Its own random stream, so nothing above moves.
        if schedule == ScheduleMode::Varying {
            let mut rs = root.fork(5);
            let (lane_d, lane_v, _) = lanes[0];
            for (f, e) in ego.iter().enumerate() {
                if e.state != MotionState::Stop {
                    continue;
                }
                let t = f as f32 / FPS;
                let covered = objects.iter().any(|o| {
                    let p = o.pose(t, e.s);
                    moving_vehicle(o) && ahead_in_view(&road, e.s, p.s, p.d, 6.0, 60.0)
                });
                if covered {
                    continue;
                }
                for ahead in [20.0f32, 26.0, 14.0, 32.0, 40.0] {
                    let s_at = e.s + ahead;
                    let free = objects.iter().all(|o| match o.motion {
                        Motion::Along { d, .. } if d == lane_d => {
                            (o.pose(t, e.s).s - s_at).abs() > 14.0
                        }
                        _ => true,
                    });
                    if free && ahead_in_view(&road, e.s, s_at, lane_d, 6.0, 60.0) {
                        add(
                            &mut objects,
                            Object {
                                kind: Kind::Car,
                                track: 0,
                                motion: Motion::Along {
                                    s0: s_at - lane_v * t,
                                    v: lane_v,
                                    d: lane_d,
                                },
                                facing: 0.0,
                                size: [
                                    rs.range(4.0, 4.9),
                                    rs.range(1.75, 1.95),
                                    rs.range(1.4, 1.75),
                                ],
                                colours: [pick(&mut rs, &CAR_COLOURS), [40, 50, 60], [200, 30, 30]],
                                seed: rs.next_u64(),
                            },
                        );
                        break;
                    }
                }
            }
        }

        // Buildings along both sides, with gaps at cross streets and tight bends.
        let mut buildings = Vec::new();
        for side in [1.0f32, -1.0] {
            let mut s = s_lo - 30.0;
            while s < s_hi + 80.0 {
                let len = r.range(10.0, 35.0);
                let (s0, s1) = (s, s + len);
                let d_near = side * r.range(VERGE.0 + 0.5, VERGE.0 + 3.0);
                let d_far = d_near + side * r.range(10.0, 18.0);
                let bend = road.max_curvature(s0 - 5.0, s1 + 5.0);
                let blocked = intersections
                    .iter()
                    .any(|x| s1 > x.s - 4.0 && s0 < x.s + CROSS_LEN + 4.0);
                if !blocked && bend * (d_far.abs() + 6.0) < 0.9 {
                    let floors = r.range(2.0, 9.0).floor();
                    let floor_h = r.range(3.0, 3.6);
                    buildings.push(Building {
                        s0,
                        s1,
                        d_near,
                        d_far,
                        height: floors * floor_h + r.range(0.0, 2.0),
                        wall: pick(&mut r, &WALLS),
                        window: pick(
                            &mut r,
                            &[[60, 75, 90], [45, 55, 70], [90, 110, 125], [35, 40, 45]],
                        ),
                        floor_h,
                        col_w: r.range(2.2, 3.4),
                        seed: r.next_u64(),
                    });
                }
                s = s1
                    + if r.chance(0.3) {
                        r.range(2.0, 10.0)
                    } else {
                        0.3
                    };
            }
        }
        Self {
            name,
            weather,
            time,
            road,
            ego,
            objects,
            buildings,
            intersections,
            seed,
            sky_seed: root.fork(4).next_u64(),
            schedule,
        }
    }
}

/// A vehicle (bicycles included) that drives along the road.
fn moving_vehicle(o: &Object) -> bool {
    matches!(
        o.kind,
        Kind::Car | Kind::Truck | Kind::Bus | Kind::Motorcycle | Kind::Bicycle
    ) && matches!(o.motion, Motion::Along { v, .. } if v != 0.0)
}

/// Whether the road point `(s, d)` is in the camera's view from the ego at `ego_s`: `near` to
/// `far` metres ahead and within about 29 degrees of the heading (the image edges are at about
/// ±34 degrees).
fn ahead_in_view(road: &Road, ego_s: f32, s: f32, d: f32, near: f32, far: f32) -> bool {
    let (ex, ez, h) = road.point(ego_s, EGO_D);
    let (x, z, _) = road.point(s, d);
    let (dx, dz) = (x - ex, z - ez);
    let ahead = dx * h.sin() + dz * h.cos();
    let right = dx * h.cos() - dz * h.sin();
    (near..=far).contains(&ahead) && right.abs() <= 0.55 * ahead
}

/// A person with random clothing; `riding` ones sit on a bicycle or motorcycle.
fn person(r: &mut Rng, riding: bool) -> Object {
    let h = r.range(1.55, 1.9);
    Object {
        kind: Kind::Person { riding },
        track: 0,
        motion: Motion::Along {
            s0: 0.0,
            v: 0.0,
            d: 0.0,
        },
        facing: 0.0,
        size: [0.3, r.range(0.42, 0.55), h],
        colours: [pick(r, &SHIRTS), pick(r, &PANTS), pick(r, &SKIN)],
        seed: r.next_u64(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At the demo's clip length (120 frames), every `varying` clip shows two motion states or a
    /// speed range of 8 m/s or more.
    #[test]
    fn varying_clips_of_4_s_change() {
        for seed in 0..2000u64 {
            let (ego, _) = simulate_ego(&mut Rng::new(seed), 120, ScheduleMode::Varying);
            let states: std::collections::BTreeSet<MotionState> =
                ego.iter().map(|e| e.state).collect();
            let lo = ego.iter().map(|e| e.speed).fold(f32::MAX, f32::min);
            let hi = ego.iter().map(|e| e.speed).fold(0.0, f32::max);
            assert!(
                states.len() >= 2 || hi - lo >= 8.0,
                "seed {seed}: {states:?}, {lo}..{hi} m/s"
            );
        }
    }

    /// Every `varying` segment is long enough for its transition: the simulated speed is at the
    /// segment's target on its last frame, and the first segment holds 0.8 to 1.6 s (1.3 s or
    /// more for a turn).
    #[test]
    fn varying_segments_reach_their_targets() {
        for seed in 0..300u64 {
            let r = Rng::new(seed);
            let segs = schedule_varying(&mut r.clone(), 300);
            let (ego, _) = simulate_ego(&mut r.clone(), 300, ScheduleMode::Varying);
            let first = segs[0].frames as f32 / FPS;
            assert!((0.8..=1.64).contains(&first), "seed {seed}: first {first}");
            let mut end = 0;
            for (i, seg) in segs.iter().enumerate() {
                end += seg.frames;
                if end > ego.len() {
                    break;
                }
                let v = ego[end - 1].speed;
                assert!(
                    (v - seg.speed).abs() < 1e-3,
                    "seed {seed} segment {i}: speed {v} at its end, target {}",
                    seg.speed
                );
                assert!(seg.accel <= VARYING_ACCEL.1 && seg.brake <= VARYING_BRAKE.1);
                assert!(seg.frames as f32 / FPS >= 0.8, "seed {seed} segment {i}");
            }
        }
    }
}
