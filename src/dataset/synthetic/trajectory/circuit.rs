//! The loop route's centreline: a closed circuit of town blocks, driven lap after lap, so that
//! a long run comes back to where it has been (the route place recognition and loop closure are
//! judged on).
//!
//! One lap, starting at s = 0 heading along world x:
//! - leg 0: a flat straight of [`LONG_LEG_M`], then a 90-degree left corner (the street's
//!   corners: peak curvature 0.03 /m, 20 m ramps);
//! - leg 1: a straight of [`SHORT_LEG_M`] over a hill (the grade rises to 6 %, holds, returns to
//!   flat: [`HILL_CLIMB_M`] of climb), then a corner;
//! - leg 2: as leg 0 (flat, the same length and corner);
//! - leg 3: as leg 1 with the opposite grade (the road descends what leg 1 climbed), then the
//!   corner that brings the heading back to world x at s = [`lap_length_m`].
//!
//! Why it closes exactly (to the quadrature's 1e-9 m): the corners lie on flat road and turn by
//! 90 degrees each, so the four corner displacements are one vector rotated by 0, 90, 180 and
//! 270 degrees and sum to zero; opposite legs have equal horizontal lengths (legs 1 and 3 have
//! pitch profiles of opposite sign and equal `cos(phi)`) and opposite directions; and the climb
//! of leg 1 is the descent of leg 3. Laps repeat the same profiles, so `position(s + lap)` is
//! `position(s)`: the scene is built for one lap and every lap drives through it.
//!
//! Legs 0 and 2 are geometrically identical (a flat straight and a left corner): the scene's
//! aliased variant gives them the same buildings, a place that looks like another.
//!
//! Speed is the street's time-based profile (5.3 .. 11.7 m/s), so each lap passes a place at a
//! different speed; about 790 frames per lap at 10 Hz.

use super::{Bump, CORNER_PEAK_CURVATURE, CORNER_RAMP_M, Centreline, HILL_GRADE, Step};

/// The flat straights (legs 0 and 2), m.
pub(crate) const LONG_LEG_M: f64 = 100.0;
/// The hilly straights (legs 1 and 3), m.
pub(crate) const SHORT_LEG_M: f64 = 90.0;
/// Where the hill starts on a hilly straight, m from the straight's start.
const HILL_OFFSET_M: f64 = 12.0;
/// Length of each pitch transition, m.
const HILL_RAMP_M: f64 = 25.0;
/// From the start of the climb to the start of its return to flat, m.
const HILL_HOLD_M: f64 = 40.0;
/// Height gained over leg 1 (and lost over leg 3), m: the grade's sine integrated over the
/// hill (its plateau plus the two half ramps).
#[cfg(test)]
const HILL_CLIMB_M: f64 = 2.39;

/// Length of one corner, m (two ramps and the plateau that makes 90 degrees).
fn corner_length_m() -> f64 {
    std::f64::consts::FRAC_PI_2 / CORNER_PEAK_CURVATURE + CORNER_RAMP_M
}

/// Length of one leg (its straight and the corner after it), m.
pub(crate) fn leg_length_m(leg: usize) -> f64 {
    let straight = if leg.is_multiple_of(2) {
        LONG_LEG_M
    } else {
        SHORT_LEG_M
    };
    straight + corner_length_m()
}

/// Length of one lap, m (about 669 m).
pub(crate) fn lap_length_m() -> f64 {
    (0..4).map(leg_length_m).sum()
}

/// Where leg `leg` (0..4) of lap `lap` starts, m.
pub(crate) fn leg_start_m(lap: usize, leg: usize) -> f64 {
    lap as f64 * lap_length_m() + (0..leg).map(leg_length_m).sum::<f64>()
}

/// The circuit's centreline over as many laps as cover `s_max` (> 0).
pub(crate) fn centreline(s_max: f64) -> Centreline {
    let s_max = s_max.max(super::TABLE_STEP_M);
    let plateau = std::f64::consts::FRAC_PI_2 / CORNER_PEAK_CURVATURE - CORNER_RAMP_M;
    let pitch = HILL_GRADE.atan();
    let (mut corners, mut hills) = (Vec::new(), Vec::new());
    let mut lap = 0usize;
    while leg_start_m(lap, 0) < s_max {
        for leg in 0..4 {
            let start = leg_start_m(lap, leg);
            let straight = leg_length_m(leg) - corner_length_m();
            if leg % 2 == 1 {
                let sign = if leg == 1 { 1.0 } else { -1.0 };
                hills.extend(Step::hill(
                    start + HILL_OFFSET_M,
                    HILL_HOLD_M,
                    HILL_RAMP_M,
                    sign * pitch,
                ));
            }
            corners.push(Bump {
                start: start + straight,
                ramp: CORNER_RAMP_M,
                plateau,
                peak: CORNER_PEAK_CURVATURE,
            });
        }
        lap += 1;
    }
    Centreline::from_profiles(corners, hills, s_max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lap_closes_on_itself_in_position_heading_and_height() {
        let lap = lap_length_m();
        let line = centreline(3.0 * lap + 50.0);
        for k in 1..=3 {
            let s = k as f64 * lap;
            let gap = (line.position(s) - line.position(0.0)).norm();
            assert!(gap < 1e-6, "lap {k} ends {gap} m from the start");
            let turned = line.heading(s) - 2.0 * std::f64::consts::PI * k as f64;
            assert!(
                turned.abs() < 1e-12,
                "lap {k} turns by {turned} rad too much"
            );
            assert!(line.pitch(s).abs() < 1e-12);
        }
        // Every lap drives through the same places, with the same axes.
        for i in 0..200 {
            let s = i as f64 * 3.37 + 0.4;
            let (a, b) = (line.frame(s), line.frame(s + 2.0 * lap));
            assert!((a.p - b.p).norm() < 1e-6, "s = {s}");
            assert!((a.t - b.t).norm() < 1e-9 && (a.u - b.u).norm() < 1e-9);
        }
    }

    #[test]
    fn the_hill_climbs_on_leg_one_and_descends_on_leg_three() {
        let line = centreline(lap_length_m() + 1.0);
        let z = |s: f64| line.position(s).z;
        let climb = z(leg_start_m(0, 2)) - z(leg_start_m(0, 1));
        assert!(
            (climb - HILL_CLIMB_M).abs() < 0.01,
            "leg 1 climbs {climb} m"
        );
        let descent = z(leg_start_m(0, 3)) - z(leg_start_m(1, 0));
        assert!(
            (descent - HILL_CLIMB_M).abs() < 0.01,
            "leg 3 descends {descent} m"
        );
        // The grade reaches 6 % and corners are flat.
        let max_grade = (0..2000)
            .map(|i| line.pitch(i as f64 * lap_length_m() / 2000.0).tan().abs())
            .fold(0.0, f64::max);
        assert!((max_grade - HILL_GRADE).abs() < 1e-9, "{max_grade}");
        for leg in 0..4 {
            let corner = leg_start_m(0, leg) + leg_length_m(leg) - corner_length_m();
            for j in 0..=10 {
                let s = corner + corner_length_m() * j as f64 / 10.0;
                assert_eq!(line.pitch(s), 0.0, "corner of leg {leg} at {s}");
            }
        }
    }

    #[test]
    fn opposite_legs_keep_the_streets_apart() {
        // Points of one lap farther than 150 m apart along the road are at least 100 m apart:
        // the street (buildings up to 22 m from the centreline) never meets another leg.
        let lap = lap_length_m();
        let line = centreline(lap + 1.0);
        let pts: Vec<(f64, nalgebra::Vector3<f64>)> = (0..=((lap / 2.0) as usize))
            .map(|i| (i as f64 * 2.0, line.position(i as f64 * 2.0)))
            .collect();
        let mut min_gap = f64::INFINITY;
        for (i, (si, pi)) in pts.iter().enumerate() {
            for (sj, pj) in &pts[i + 1..] {
                let along = (sj - si).min(lap - (sj - si));
                if along > 150.0 {
                    min_gap = min_gap.min((pi - pj).xy().norm());
                }
            }
        }
        assert!(min_gap > 100.0, "closest approach {min_gap:.1} m");
    }
}
