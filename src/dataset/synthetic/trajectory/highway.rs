//! The highway's centreline and speed: a curved ramp of gentle S-bends at 20 .. 30 m/s.
//!
//! - bends: raised-cosine curvature up to 0.004 /m (radius 250 m) over 50 m ramps and a 37 m
//!   plateau, each turning by 20 degrees; the first starts at s = 15 m (so a 40-frame run is in
//!   the bend), then every 180 m of straight, with signs + - - + repeating: the heading stays
//!   within 0 .. +-20 degrees of world x, so the path runs along x and never comes back near
//!   itself, and its lateral excursion stays bounded (the far hills stand along world x);
//! - grade: up to 2.5 % over s = 30 .. 150 m, held, back to flat over 350 .. 470 m (8 m of
//!   climb), repeating every 1400 m with alternating sign, so the road stays 0 .. 8 m above its
//!   start (the terrain is a plane below it);
//! - speed: `v(t) = 25 - 3 cos(2 pi t / 9 s) + sin(2 pi t / 3.7 s)` m/s, in [21, 29], i.e. 2.1 ..
//!   2.9 m per frame at 10 Hz;
//! - camera: 1.5 m above the middle of three lanes (on the centreline).

use super::{Bump, Centreline, Drive, SpeedProfile, Step, SyntheticScene};

/// Peak curvature of a bend, 1/m (radius 250 m).
pub(crate) const BEND_PEAK_CURVATURE: f64 = 0.004;
/// Length of the curvature ramps of a bend, m.
const BEND_RAMP_M: f64 = 50.0;
/// Heading change of one bend, radians (20 degrees).
pub(crate) const BEND_TURN_RAD: f64 = 20.0 * std::f64::consts::PI / 180.0;
/// Where the first bend starts, m.
const FIRST_BEND_START_M: f64 = 15.0;
/// The straight between bends, m.
const BEND_STRAIGHT_M: f64 = 180.0;
/// Turn direction of successive bends (repeating): out, back, out the other way, back.
const BEND_SIGNS: [f64; 4] = [1.0, -1.0, -1.0, 1.0];

/// Grade of the climbs (rise over run).
const GRADE: f64 = 0.025;
/// Length of the pitch transitions, m.
const GRADE_RAMP_M: f64 = 120.0;
/// Start of the first climb, m.
const GRADE_START_M: f64 = 30.0;
/// From the start of a climb to the start of its return to flat, m.
const GRADE_HOLD_M: f64 = 320.0;
/// The grade pattern's period, m (alternating climb and descent).
const GRADE_PERIOD_M: f64 = 1400.0;

/// The highway's drive.
pub(crate) const DRIVE: Drive = Drive {
    scene: SyntheticScene::Highway,
    speed: SpeedProfile {
        mean_mps: 25.0,
        a1_mps: 3.0,
        t1_s: 9.0,
        a2_mps: 1.0,
        t2_s: 3.7,
    },
    camera_lateral_m: 0.0,
    camera_height_m: 1.5,
};

/// The highway's centreline up to `s_max` (> 0).
pub(crate) fn centreline(s_max: f64) -> Centreline {
    let s_max = s_max.max(super::TABLE_STEP_M);
    let plateau = BEND_TURN_RAD / BEND_PEAK_CURVATURE - BEND_RAMP_M;
    let mut corners = Vec::new();
    let mut start = FIRST_BEND_START_M;
    let mut k = 0usize;
    while start < s_max {
        let b = Bump {
            start,
            ramp: BEND_RAMP_M,
            plateau,
            peak: BEND_SIGNS[k % BEND_SIGNS.len()] * BEND_PEAK_CURVATURE,
        };
        start = b.end() + BEND_STRAIGHT_M;
        corners.push(b);
        k += 1;
    }
    let pitch = GRADE.atan();
    let mut hills = Vec::new();
    let mut k = 0usize;
    loop {
        let s0 = GRADE_START_M + k as f64 * GRADE_PERIOD_M;
        if s0 >= s_max {
            break;
        }
        let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
        hills.push(Step {
            start: s0,
            ramp: GRADE_RAMP_M,
            delta: sign * pitch,
        });
        hills.push(Step {
            start: s0 + GRADE_HOLD_M,
            ramp: GRADE_RAMP_M,
            delta: -sign * pitch,
        });
        k += 1;
    }
    Centreline::from_profiles(corners, hills, s_max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bends_turn_twenty_degrees_and_the_heading_stays_bounded() {
        let line = centreline(20_000.0);
        for c in &line.corners {
            let turn = c.integral(c.end() + 1.0).abs();
            assert!((turn - BEND_TURN_RAD).abs() < 1e-12, "turn {turn}");
        }
        let mut y = (f64::MAX, f64::MIN);
        let mut z = (f64::MAX, f64::MIN);
        let mut x_prev = f64::NEG_INFINITY;
        for i in 0..=10_000 {
            let s = i as f64 * 2.0;
            let psi = line.heading(s);
            assert!(psi.abs() <= BEND_TURN_RAD + 1e-9, "heading {psi} at {s}");
            let p = line.position(s);
            // Heading within 20 degrees of x: x grows with s, the path never meets itself.
            assert!(p.x > x_prev, "x not increasing at {s}");
            x_prev = p.x;
            y = (y.0.min(p.y), y.1.max(p.y));
            z = (z.0.min(p.z), z.1.max(p.z));
        }
        assert!(y.1 - y.0 < 200.0, "lateral excursion {y:?}");
        assert!(z.0 > -1e-6 && z.1 < 8.5, "elevation {z:?}");
    }

    #[test]
    fn speed_stays_in_its_band() {
        let (lo, hi) = DRIVE.speed.band_mps();
        assert!(lo >= 20.0 && hi <= 30.0, "band {lo} .. {hi}");
        for i in 0..5000 {
            let t = i as f64 * 0.1;
            let v = DRIVE.speed.speed_at(t);
            assert!((lo..=hi).contains(&v), "v({t}) = {v}");
            let fd = (DRIVE.speed.distance_at(t + 1e-6) - DRIVE.speed.distance_at(t - 1e-6)) / 2e-6;
            assert!((fd - v).abs() < 1e-5);
        }
    }
}
