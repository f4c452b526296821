//! The centreline and the vehicle that drives along it: the street's layout here, the
//! highway's in `highway`; a scene's [`Drive`] bundles its centreline, speed profile and camera
//! mount.
//!
//! The centreline is parameterised by arc length `s` (metres) through two smooth profiles: the
//! heading `psi(s)` (integral of the horizontal curvature) and the pitch `phi(s)` (the road's
//! grade angle). Both are sums of raised-cosine transitions, so curvature and vertical curvature
//! are continuous (C1 heading rate), and both have closed forms. The position is the integral of
//! the unit tangent `t(s) = (cos phi cos psi, cos phi sin psi, sin phi)`, tabulated once with
//! 4-point Gauss-Legendre quadrature (error far below 1e-9 m); every consumer, the scene mesh and
//! the camera alike, calls the same [`Centreline::position`], so the ground truth is consistent
//! by construction whatever the quadrature error.
//!
//! World frame: z up, x along the initial heading, y to the left; `p(0) = 0`. The local frame of
//! the road at `s` is (tangent `t`, left `n`, up `u = t x n`), and a point with lateral offset `l`
//! (positive left) and height `h` above the road is `W(s, l, h) = p(s) + l n(s) + h u(s)`.
//!
//! The street's layout is fixed (independent of the seed) so that its properties are guaranteed:
//! - corners: 90-degree left turns (peak curvature 0.03 /m, radius 33 m, 20 m ramps), the first
//!   starting at s = 4 m, the next after straights of 74 m, 104 m, 134 m, ... The straights grow
//!   so that the path is a square spiral that never comes near itself (see the tests);
//! - hills: the grade rises to 6 % over s = 20..45 m, holds, and returns to flat over
//!   s = 95..120 m (4.5 m of climb); the pattern repeats every 260 m with alternating sign, so
//!   the elevation stays bounded;
//! - speed: `v(t) = 8.5 - 2.5 cos(2 pi t / 7 s) + 0.7 sin(2 pi t / 2.9 s)` m/s, in [5.3, 11.7],
//!   with closed-form distance `s(t)`: it accelerates and brakes, with a varying rate.

use nalgebra::Vector3;

use super::SyntheticScene;
use crate::geometry::{Se3, So3};

pub(crate) mod circuit;
mod highway;

/// Peak horizontal curvature of a corner, 1/m (radius 33 m).
const CORNER_PEAK_CURVATURE: f64 = 0.03;
/// Length of the curvature ramps at each end of a corner, m.
const CORNER_RAMP_M: f64 = 20.0;
/// Where the first corner starts, m (early, so that short runs already turn).
const FIRST_CORNER_START_M: f64 = 4.0;
/// The straight after the first corner, m; each later straight is longer by the growth below.
const FIRST_STRAIGHT_M: f64 = 74.0;
/// Growth of successive straights, m: keeps parallel legs of the square spiral over 55 m apart
/// (the street with its buildings is 43.5 m wide).
const STRAIGHT_GROWTH_M: f64 = 30.0;

/// Grade of the hills (rise over run).
const HILL_GRADE: f64 = 0.06;
/// Length of the pitch transitions, m.
const HILL_RAMP_M: f64 = 25.0;
/// Start of the first climb, m.
const HILL_START_M: f64 = 20.0;
/// From the start of a climb to the start of its return to flat, m.
const HILL_HOLD_M: f64 = 75.0;
/// The hill pattern's period, m (alternating climb and descent).
const HILL_PERIOD_M: f64 = 260.0;

/// Step of the position table, m.
const TABLE_STEP_M: f64 = 0.5;

/// Mean speed, m/s, and the two speed oscillations (amplitude m/s, period s).
const SPEED_MEAN: f64 = 8.5;
const SPEED_A1: f64 = 2.5;
const SPEED_T1: f64 = 7.0;
const SPEED_A2: f64 = 0.7;
const SPEED_T2: f64 = 2.9;

/// The camera's lateral offset from the centreline, m (the middle of the right-hand lane).
pub(crate) const CAMERA_LATERAL_M: f64 = -1.75;
/// The camera's height above the road, m.
pub(crate) const CAMERA_HEIGHT_M: f64 = 1.5;

/// A raised-cosine bump of a rate (curvature): 0 before `start`, rises to `peak` over `ramp`,
/// holds for `plateau`, falls back to 0 over `ramp`.
#[derive(Debug, Clone, Copy)]
struct Bump {
    start: f64,
    ramp: f64,
    plateau: f64,
    peak: f64,
}

impl Bump {
    /// The rate at `s`.
    fn rate(&self, s: f64) -> f64 {
        let x = s - self.start;
        let (r, p) = (self.ramp, self.plateau);
        if x <= 0.0 || x >= 2.0 * r + p {
            0.0
        } else if x < r {
            self.peak * 0.5 * (1.0 - (std::f64::consts::PI * x / r).cos())
        } else if x <= r + p {
            self.peak
        } else {
            let y = 2.0 * r + p - x;
            self.peak * 0.5 * (1.0 - (std::f64::consts::PI * y / r).cos())
        }
    }

    /// The integral of the rate from -inf to `s` (closed form).
    fn integral(&self, s: f64) -> f64 {
        let x = s - self.start;
        let (r, p) = (self.ramp, self.plateau);
        let pi = std::f64::consts::PI;
        // Integral of peak (1 - cos(pi x / r)) / 2 from 0 to x.
        let ramp_int = |x: f64| self.peak * 0.5 * (x - r / pi * (pi * x / r).sin());
        if x <= 0.0 {
            0.0
        } else if x < r {
            ramp_int(x)
        } else if x <= r + p {
            ramp_int(r) + self.peak * (x - r)
        } else if x < 2.0 * r + p {
            let y = 2.0 * r + p - x;
            2.0 * ramp_int(r) + self.peak * p - ramp_int(y)
        } else {
            2.0 * ramp_int(r) + self.peak * p
        }
    }

    fn end(&self) -> f64 {
        self.start + 2.0 * self.ramp + self.plateau
    }
}

/// A smooth step of a value (the pitch): 0 before `start`, `delta` after `start + ramp`.
#[derive(Debug, Clone, Copy)]
struct Step {
    start: f64,
    ramp: f64,
    delta: f64,
}

impl Step {
    /// A hill: the pitch rises to `pitch` over `ramp` from `start`, holds, and returns to flat
    /// over `ramp` from `start + hold`.
    fn hill(start: f64, hold: f64, ramp: f64, pitch: f64) -> [Step; 2] {
        [
            Step {
                start,
                ramp,
                delta: pitch,
            },
            Step {
                start: start + hold,
                ramp,
                delta: -pitch,
            },
        ]
    }

    fn value(&self, s: f64) -> f64 {
        let x = (s - self.start) / self.ramp;
        if x <= 0.0 {
            0.0
        } else if x >= 1.0 {
            self.delta
        } else {
            self.delta * 0.5 * (1.0 - (std::f64::consts::PI * x).cos())
        }
    }

    fn derivative(&self, s: f64) -> f64 {
        let x = (s - self.start) / self.ramp;
        if x <= 0.0 || x >= 1.0 {
            0.0
        } else {
            self.delta * 0.5 * std::f64::consts::PI / self.ramp * (std::f64::consts::PI * x).sin()
        }
    }
}

/// The road's local frame at one arc length.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RoadFrame {
    /// Centreline point, world.
    pub p: Vector3<f64>,
    /// Unit tangent (forward, follows the grade).
    pub t: Vector3<f64>,
    /// Unit left vector (horizontal).
    pub n: Vector3<f64>,
    /// Unit up vector `t x n` (tilted with the grade).
    pub u: Vector3<f64>,
}

impl RoadFrame {
    /// The world point at lateral offset `l` (left positive) and height `h` above the road.
    pub fn point(&self, l: f64, h: f64) -> Vector3<f64> {
        self.p + self.n * l + self.u * h
    }
}

/// A centreline over `[0, s_max]` (a straight line before 0).
#[derive(Debug, Clone)]
pub(crate) struct Centreline {
    corners: Vec<Bump>,
    hills: Vec<Step>,
    /// Positions at `k * TABLE_STEP_M`.
    table: Vec<Vector3<f64>>,
    s_max: f64,
}

/// 4-point Gauss-Legendre nodes and weights on [-1, 1].
const GL4: [(f64, f64); 4] = [
    (-0.861_136_311_594_052_6, 0.347_854_845_137_453_85),
    (-0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.861_136_311_594_052_6, 0.347_854_845_137_453_85),
];

impl Centreline {
    /// The street's centreline covering arc lengths up to `s_max` (> 0).
    pub fn new(s_max: f64) -> Self {
        let s_max = s_max.max(TABLE_STEP_M);
        let plateau = std::f64::consts::FRAC_PI_2 / CORNER_PEAK_CURVATURE - CORNER_RAMP_M;
        let mut corners = Vec::new();
        let mut start = FIRST_CORNER_START_M;
        let mut straight = FIRST_STRAIGHT_M;
        while start < s_max {
            let b = Bump {
                start,
                ramp: CORNER_RAMP_M,
                plateau,
                peak: CORNER_PEAK_CURVATURE,
            };
            start = b.end() + straight;
            straight += STRAIGHT_GROWTH_M;
            corners.push(b);
        }
        let pitch = HILL_GRADE.atan();
        let mut hills = Vec::new();
        let mut k = 0usize;
        loop {
            let s0 = HILL_START_M + k as f64 * HILL_PERIOD_M;
            if s0 >= s_max {
                break;
            }
            let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
            hills.extend(Step::hill(s0, HILL_HOLD_M, HILL_RAMP_M, sign * pitch));
            k += 1;
        }
        Self::from_profiles(corners, hills, s_max)
    }

    /// The centreline of the given curvature bumps and pitch steps up to `s_max`, its position
    /// table integrated once.
    fn from_profiles(corners: Vec<Bump>, hills: Vec<Step>, s_max: f64) -> Self {
        let mut line = Self {
            corners,
            hills,
            table: Vec::new(),
            s_max,
        };
        let n = (s_max / TABLE_STEP_M).ceil() as usize + 1;
        let mut table = Vec::with_capacity(n + 1);
        let mut p = Vector3::zeros();
        table.push(p);
        for k in 0..n {
            let a = k as f64 * TABLE_STEP_M;
            p += line.integrate_tangent(a, a + TABLE_STEP_M);
            table.push(p);
        }
        line.table = table;
        line
    }

    /// The largest arc length covered, m.
    pub fn s_max(&self) -> f64 {
        self.s_max
    }

    /// Heading `psi(s)`, radians (0 along world x, positive to the left).
    pub fn heading(&self, s: f64) -> f64 {
        self.corners.iter().map(|b| b.integral(s)).sum()
    }

    /// Horizontal curvature `d psi / ds`, 1/m.
    pub fn curvature(&self, s: f64) -> f64 {
        self.corners.iter().map(|b| b.rate(s)).sum()
    }

    /// Pitch (grade angle) `phi(s)`, radians, positive uphill.
    pub fn pitch(&self, s: f64) -> f64 {
        self.hills.iter().map(|h| h.value(s)).sum()
    }

    /// Vertical curvature `d phi / ds`, 1/m.
    pub fn pitch_rate(&self, s: f64) -> f64 {
        self.hills.iter().map(|h| h.derivative(s)).sum()
    }

    /// Unit tangent at `s`.
    pub fn tangent(&self, s: f64) -> Vector3<f64> {
        let (psi, phi) = (self.heading(s), self.pitch(s));
        Vector3::new(phi.cos() * psi.cos(), phi.cos() * psi.sin(), phi.sin())
    }

    fn integrate_tangent(&self, a: f64, b: f64) -> Vector3<f64> {
        let (mid, half) = (0.5 * (a + b), 0.5 * (b - a));
        GL4.iter()
            .map(|&(x, w)| self.tangent(mid + half * x) * (w * half))
            .sum()
    }

    /// The centreline point at `s` (straight extrapolation before 0; clamped to `s_max` after).
    pub fn position(&self, s: f64) -> Vector3<f64> {
        if s <= 0.0 {
            // Before the first corner and hill the road is the world x axis.
            return Vector3::new(s, 0.0, 0.0);
        }
        let s = s.min(self.s_max);
        let k = ((s / TABLE_STEP_M).floor() as usize).min(self.table.len() - 1);
        let a = k as f64 * TABLE_STEP_M;
        self.table[k] + self.integrate_tangent(a, s)
    }

    /// The road frame's axes (t, n, u) at `s`, without the (costlier) position.
    pub fn axes(&self, s: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let (psi, phi) = (self.heading(s), self.pitch(s));
        let (sp, cp) = psi.sin_cos();
        let (sf, cf) = phi.sin_cos();
        (
            Vector3::new(cf * cp, cf * sp, sf),
            Vector3::new(-sp, cp, 0.0),
            Vector3::new(-sf * cp, -sf * sp, cf),
        )
    }

    /// The road frame at `s`.
    pub fn frame(&self, s: f64) -> RoadFrame {
        let (t, n, u) = self.axes(s);
        RoadFrame {
            p: self.position(s),
            t,
            n,
            u,
        }
    }

    /// The world point with road coordinates (s, l, h).
    pub fn point(&self, s: f64, l: f64, h: f64) -> Vector3<f64> {
        self.frame(s).point(l, h)
    }
}

/// A speed profile `v(t) = mean - a1 cos(2 pi t / t1) + a2 sin(2 pi t / t2)`: two
/// incommensurate oscillations, so the vehicle accelerates and brakes at a varying rate and a
/// constant-velocity model is exact nowhere; the distance has a closed form.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SpeedProfile {
    /// Mean speed, m/s.
    pub mean_mps: f64,
    /// Amplitude (m/s) and period (s) of the slow oscillation.
    pub a1_mps: f64,
    pub t1_s: f64,
    /// Amplitude (m/s) and period (s) of the fast oscillation.
    pub a2_mps: f64,
    pub t2_s: f64,
}

impl SpeedProfile {
    /// The street's: 5.3 .. 11.7 m/s.
    pub const STREET: Self = Self {
        mean_mps: SPEED_MEAN,
        a1_mps: SPEED_A1,
        t1_s: SPEED_T1,
        a2_mps: SPEED_A2,
        t2_s: SPEED_T2,
    };

    /// Distance driven after `t` seconds, m (the closed-form integral of the speed).
    pub fn distance_at(&self, t: f64) -> f64 {
        let w1 = 2.0 * std::f64::consts::PI / self.t1_s;
        let w2 = 2.0 * std::f64::consts::PI / self.t2_s;
        self.mean_mps * t - self.a1_mps / w1 * (w1 * t).sin()
            + self.a2_mps / w2 * (1.0 - (w2 * t).cos())
    }

    /// Speed after `t` seconds, m/s.
    pub fn speed_at(&self, t: f64) -> f64 {
        let w1 = 2.0 * std::f64::consts::PI / self.t1_s;
        let w2 = 2.0 * std::f64::consts::PI / self.t2_s;
        self.mean_mps - self.a1_mps * (w1 * t).cos() + self.a2_mps * (w2 * t).sin()
    }

    /// The band the speed stays in, m/s (`mean -+ (a1 + a2)`).
    #[cfg(test)]
    pub fn band_mps(&self) -> (f64, f64) {
        let a = self.a1_mps.abs() + self.a2_mps.abs();
        (self.mean_mps - a, self.mean_mps + a)
    }
}

/// Distance driven on the street after `t` seconds, m.
#[cfg(test)]
pub(crate) fn distance_at(t: f64) -> f64 {
    SpeedProfile::STREET.distance_at(t)
}

/// Street speed after `t` seconds, m/s.
#[cfg(test)]
pub(crate) fn speed_at(t: f64) -> f64 {
    SpeedProfile::STREET.speed_at(t)
}

/// Which way a scene's vehicle drives: the centreline layout, the speed profile and where the
/// camera is mounted. A property of the scene, so each scene's guarantees (tests) are about its
/// own drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Drive {
    /// The scene whose centreline this is.
    pub scene: SyntheticScene,
    /// The vehicle's speed over time.
    pub speed: SpeedProfile,
    /// The camera's lateral offset from the centreline, m (positive left).
    pub camera_lateral_m: f64,
    /// The camera's height above the road, m.
    pub camera_height_m: f64,
}

impl Drive {
    /// The street: right-hand lane of a two-lane street, 1.5 m up, 5.3 .. 11.7 m/s.
    pub const STREET: Self = Self {
        scene: SyntheticScene::Street,
        speed: SpeedProfile::STREET,
        camera_lateral_m: CAMERA_LATERAL_M,
        camera_height_m: CAMERA_HEIGHT_M,
    };

    /// The drive of `scene`.
    pub fn for_scene(scene: SyntheticScene) -> Self {
        match scene {
            SyntheticScene::Street => Self::STREET,
            SyntheticScene::Highway => highway::DRIVE,
        }
    }

    /// The scene's centreline up to `s_max`.
    pub fn centreline(&self, s_max: f64) -> Centreline {
        match self.scene {
            SyntheticScene::Street => Centreline::new(s_max),
            SyntheticScene::Highway => highway::centreline(s_max),
        }
    }

    /// The camera pose (camera-to-world) at arc length `s` (see [`camera_t_wc_at`]).
    pub fn camera_t_wc(&self, line: &Centreline, s: f64) -> Se3 {
        camera_t_wc_at(line, s, self.camera_lateral_m, self.camera_height_m)
    }
}

/// The camera pose (camera-to-world) on the road at arc length `s`: at lateral offset
/// `lateral_m` and height `height_m`, looking along the tangent (so it pitches with the grade),
/// OpenCV axes (x right = -n, y down = -u, z forward = t).
fn camera_t_wc_at(line: &Centreline, s: f64, lateral_m: f64, height_m: f64) -> Se3 {
    let f = line.frame(s);
    let r_wc = nalgebra::Matrix3::from_columns(&[-f.n, -f.u, f.t]);
    Se3::new(
        So3::from_matrix_unchecked(&r_wc),
        f.point(lateral_m, height_m),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bump_integral_matches_quadrature_of_rate() {
        let b = Bump {
            start: 3.0,
            ramp: 7.0,
            plateau: 5.0,
            peak: 0.4,
        };
        // Independent reference: fine midpoint rule of the rate.
        let n = 200_000;
        let (a, z) = (0.0, 30.0);
        let h = (z - a) / n as f64;
        let mut acc = 0.0;
        for i in 0..n {
            let s = a + (i as f64 + 0.5) * h;
            acc += b.rate(s) * h;
            if i % 10_000 == 9_999 {
                let s_end = a + (i + 1) as f64 * h;
                assert!((acc - b.integral(s_end)).abs() < 1e-8, "at {s_end}");
            }
        }
        assert!((b.integral(100.0) - 0.4 * (7.0 + 5.0)).abs() < 1e-12);
    }

    #[test]
    fn step_derivative_matches_finite_difference() {
        let st = Step {
            start: 2.0,
            ramp: 5.0,
            delta: -0.3,
        };
        for i in 0..80 {
            let s = i as f64 * 0.1 + 0.05;
            let fd = (st.value(s + 1e-6) - st.value(s - 1e-6)) / 2e-6;
            assert!((fd - st.derivative(s)).abs() < 1e-7, "s = {s}");
        }
    }

    #[test]
    fn position_is_parameterised_by_arc_length() {
        let line = Centreline::new(600.0);
        for i in 0..300 {
            let s = i as f64 * 1.97 + 0.3;
            let h = 1e-4;
            let d = (line.position(s + h) - line.position(s - h)) / (2.0 * h);
            // dp/ds is the unit tangent (central difference error ~h^2 kappa^2).
            assert!((d - line.tangent(s)).norm() < 1e-7, "s = {s}: {d:?}");
            let dpsi = (line.heading(s + h) - line.heading(s - h)) / (2.0 * h);
            assert!((dpsi - line.curvature(s)).abs() < 1e-7, "curvature at {s}");
            let dphi = (line.pitch(s + h) - line.pitch(s - h)) / (2.0 * h);
            assert!(
                (dphi - line.pitch_rate(s)).abs() < 1e-7,
                "pitch rate at {s}"
            );
        }
        // Continuity across the table nodes and at 0.
        assert!((line.position(1e-9) - line.position(-1e-9)).norm() < 1e-8);
        let node = 10.0 * TABLE_STEP_M;
        assert!((line.position(node + 1e-9) - line.position(node - 1e-9)).norm() < 1e-8);
    }

    #[test]
    fn road_frame_is_right_handed_orthonormal() {
        let line = Centreline::new(300.0);
        for i in 0..60 {
            let f = line.frame(i as f64 * 4.9);
            let m = nalgebra::Matrix3::from_columns(&[f.t, f.n, f.u]);
            assert!((m.transpose() * m - nalgebra::Matrix3::identity()).norm() < 1e-12);
            assert!((m.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn speed_is_derivative_of_distance_and_in_range() {
        for i in 0..2000 {
            let t = i as f64 * 0.05;
            let fd = (distance_at(t + 1e-6) - distance_at(t - 1e-6)) / 2e-6;
            assert!((fd - speed_at(t)).abs() < 1e-6);
            assert!(
                (5.0..=12.0).contains(&speed_at(t)),
                "v({t}) = {}",
                speed_at(t)
            );
        }
        assert_eq!(distance_at(0.0), 0.0);
    }

    #[test]
    fn corners_are_ninety_degrees_and_the_spiral_keeps_its_distance() {
        let line = Centreline::new(4500.0);
        for c in &line.corners {
            let turn = c.integral(c.end() + 1.0);
            assert!((turn - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        }
        // Any two centreline points farther apart than 150 m along the road are at least 55 m
        // apart in space: the street (facades up to 22 m from the centreline) never meets itself.
        let pts: Vec<(f64, Vector3<f64>)> = (0..=900)
            .map(|i| {
                let s = i as f64 * 5.0;
                (s, line.position(s))
            })
            .collect();
        let mut min_gap = f64::INFINITY;
        for (i, (si, pi)) in pts.iter().enumerate() {
            for (sj, pj) in &pts[i + 1..] {
                if sj - si > 150.0 {
                    let d = (pi - pj).xy().norm();
                    min_gap = min_gap.min(d);
                }
            }
        }
        assert!(min_gap > 55.0, "closest approach {min_gap:.1} m");
        // The backward extension (s in [-40, 0]) is clear of everything farther than 150 m on.
        for (s, p) in &pts {
            if *s > 150.0 {
                for k in 0..=8 {
                    let q = line.position(-5.0 * k as f64);
                    assert!((p - q).xy().norm() > 55.0, "s = {s} near the start");
                }
            }
        }
        // Elevation stays bounded (hills alternate).
        let z_max = pts.iter().map(|(_, p)| p.z.abs()).fold(0.0, f64::max);
        assert!(z_max < 10.0, "elevation drifts to {z_max}");
    }
}
