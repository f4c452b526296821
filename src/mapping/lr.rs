//! Adaptive learning rate (the paper's eq. 10): turning moves the position-lr schedule back.
//!
//! The Gaussians' position learning rate follows 3DGS's log-linear schedule
//! ([`ExponLr::for_positions`], 0.0096 -> 9.6e-6 over 30000 steps in a normalised map), evaluated
//! at a counter `N_iter` that the mapper advances by one per mapping iteration. At each keyframe,
//! with `theta` the rotation angle in degrees between the previous and the new keyframe,
//! ```text
//! if theta > 2:   N_iter <- floor(N_iter * max(0, 1 - sqrt(theta / 90)))
//! ```
//! so the rate rises again after a turn (10 degrees: x 0.67 of the counter; 90 degrees and more:
//! back to the start), and decays on straight roads.
//!
//! # Fixes of the reference (`slam_frontend.add_new_keyframe` of OpenGS-SLAM)
//! - `theta` comes from `2 atan2(|v|, w)` of the relative quaternion with `w >= 0`
//!   ([`rotation_angle_deg`]); the reference's `acos((tr R - 1) / 2)` is unclamped (NaN just above
//!   1 by rounding, which skips the adjustment) and loses all precision near 0.
//! - `theta > 2` as the paper writes; the code tests `>= 2`.
//! - The factor is clamped at 0: past 90 degrees the reference's counter goes negative and its
//!   schedule returns lr = 0, freezing the positions until the counter recovers.
//! - The reference's densification schedule (`iteration % 150 == 50`) reads the same counter, so
//!   every turn shifts it. Here the counter that drives the rate ([`AdaptiveLr::lr_step`]) is
//!   separate from the monotonic iteration count ([`AdaptiveLr::iteration`]) that schedules should
//!   use.
//!
//! The reference advances the counter in every mapping iteration, the initial map fit's included,
//! and sets the position rate to `schedule(counter)` after each; [`AdaptiveLr::step`] and
//! [`AdaptiveLr::position_lr`] are those two halves.
//!
//! As in the reference, only the position rate follows the counter; the other Gaussian rates are
//! constant. The angle is taken between the *tracked* (pre-BA) rotations of the two keyframes,
//! as the reference does; which poses to pass is the caller's choice.

use crate::error::{Error, Result};
use crate::geometry::So3;
use crate::optim::ExponLr;

/// Settings of [`AdaptiveLr`]. Defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveLrConfig {
    /// Adjust the counter at keyframes (the paper's ablation "w/o adaptive lr" sets false).
    pub enabled: bool,
    /// Rotations at or below this many degrees leave the counter alone (2).
    pub min_angle_deg: f64,
    /// Rotation in degrees that resets the counter to 0 (90).
    pub reset_angle_deg: f64,
}

impl Default for AdaptiveLrConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            min_angle_deg: 2.0,
            reset_angle_deg: 90.0,
        }
    }
}

impl AdaptiveLrConfig {
    /// Checks every field; errors name it (prefixed `mapping.adaptive_lr.`).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_angle_deg.is_finite() && self.min_angle_deg >= 0.0) {
            return Err(Error::invalid(
                "mapping.adaptive_lr.min_angle_deg",
                format!("must be finite and >= 0, got {}", self.min_angle_deg),
            ));
        }
        if !(self.reset_angle_deg.is_finite() && self.reset_angle_deg > self.min_angle_deg) {
            return Err(Error::invalid(
                "mapping.adaptive_lr.reset_angle_deg",
                format!(
                    "must be finite and above min_angle_deg {}, got {}",
                    self.min_angle_deg, self.reset_angle_deg
                ),
            ));
        }
        Ok(())
    }
}

/// Angle in degrees, in [0, 180], of the rotation between `r0` and `r1`: `2 atan2(|v|, w)` of
/// the quaternion of `r0^T r1` taken with `w >= 0` (accurate at every angle, unlike `acos` of the
/// trace). The result is the same for camera-from-world and world-from-camera rotations.
pub fn rotation_angle_deg(r0: &So3, r1: &So3) -> f64 {
    // `So3::angle` is exactly this formula.
    (r0.inverse() * *r1).angle().to_degrees()
}

/// Eq. 10 with the fixes of the module docs: the counter after a rotation of `theta_deg`.
/// A NaN angle leaves the counter unchanged.
pub fn adjusted_counter(counter: u64, theta_deg: f64, config: &AdaptiveLrConfig) -> u64 {
    if !config.enabled || theta_deg.is_nan() || theta_deg <= config.min_angle_deg {
        return counter;
    }
    let factor = (1.0 - (theta_deg / config.reset_angle_deg).sqrt()).max(0.0);
    // The product is in [0, counter]; the cast truncates like the reference's `int()`.
    (counter as f64 * factor).floor() as u64
}

/// What [`AdaptiveLr::on_keyframe`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LrAdjustment {
    /// Rotation since the previous keyframe, degrees.
    pub theta_deg: f64,
    /// The lr counter before.
    pub counter_before: u64,
    /// The lr counter after.
    pub counter_after: u64,
    /// The position rate after.
    pub position_lr: f64,
}

/// The mapper's position-lr state: the schedule, its counter and the monotonic iteration count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveLr {
    config: AdaptiveLrConfig,
    schedule: ExponLr,
    lr_step: u64,
    iteration: u64,
}

impl AdaptiveLr {
    /// Replaces the schedule (a new gauge's position rates), keeping both counters.
    pub fn set_schedule(&mut self, schedule: ExponLr) {
        self.schedule = schedule;
    }

    /// Starts both counters at 0.
    ///
    /// # Errors
    /// The config's validation errors.
    pub fn new(schedule: ExponLr, config: AdaptiveLrConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            schedule,
            lr_step: 0,
            iteration: 0,
        })
    }

    /// The configuration.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn config(&self) -> &AdaptiveLrConfig {
        &self.config
    }

    /// Advances both counters by one mapping iteration.
    pub fn step(&mut self) {
        self.lr_step = self.lr_step.saturating_add(1);
        self.iteration = self.iteration.saturating_add(1);
    }

    /// The counter the schedule is evaluated at (`N_iter`).
    pub fn lr_step(&self) -> u64 {
        self.lr_step
    }

    /// Mapping iterations run so far (never moved back; for densification schedules).
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// The current position learning rate, `schedule(N_iter)`.
    pub fn position_lr(&self) -> f64 {
        self.schedule.lr_f64(self.lr_step)
    }

    /// Applies eq. 10 for a new keyframe with rotation `r_new` after the previous keyframe's
    /// `r_previous`.
    pub fn on_keyframe(&mut self, r_previous: &So3, r_new: &So3) -> LrAdjustment {
        let theta_deg = rotation_angle_deg(r_previous, r_new);
        let counter_before = self.lr_step;
        self.lr_step = adjusted_counter(counter_before, theta_deg, &self.config);
        if self.lr_step != counter_before {
            tracing::debug!(
                theta_deg,
                counter_before,
                counter_after = self.lr_step,
                "adaptive lr: position-lr counter moved back"
            );
        }
        LrAdjustment {
            theta_deg,
            counter_before,
            counter_after: self.lr_step,
            position_lr: self.position_lr(),
        }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::gaussians::SceneScale;

    fn rot_deg(axis: Vector3<f64>, deg: f64) -> So3 {
        So3::exp(&(axis.normalize() * deg.to_radians()))
    }

    #[test]
    fn angles_are_accurate_everywhere() {
        let base = So3::exp(&Vector3::new(0.3, -0.7, 0.2));
        let axis = Vector3::new(1.0, 2.0, -0.5);
        for deg in [0.0, 1e-6, 0.01, 1.9, 2.1, 10.0, 90.0, 120.0, 179.9, 180.0] {
            let r1 = base * rot_deg(axis, deg);
            let got = rotation_angle_deg(&base, &r1);
            assert!((got - deg).abs() < 1e-7, "{deg}: {got}");
            // Same angle from the inverses (world-from-camera rotations).
            let got_inv = rotation_angle_deg(&base.inverse(), &r1.inverse());
            assert!((got_inv - deg).abs() < 1e-7, "{deg}: {got_inv}");
        }
    }

    /// The documented counters for N_iter = 1000: floor(1000 (1 - sqrt(theta / 90))) above 2
    /// degrees, unchanged at or below, 0 from 90 degrees on.
    #[test]
    fn documented_counters() {
        let c = AdaptiveLrConfig::default();
        let expected = [
            (0.0, 1000),
            (1.9, 1000),
            (2.0, 1000),
            (2.1, 847),  // 1 - sqrt(2.1/90) = 0.84725
            (10.0, 666), // 1 - 1/3 = 0.6667
            (90.0, 0),
            (120.0, 0), // the reference: 1000 (1 - 1.1547) = -154
        ];
        let base = So3::exp(&Vector3::new(0.1, 0.2, 0.3));
        for (deg, counter) in expected {
            assert_eq!(adjusted_counter(1000, deg, &c), counter, "{deg} deg");
            if deg == 2.0 {
                // Exactly at the threshold; a rotation round trip may land either side of it.
                continue;
            }
            // Through the rotation, as the mapper uses it.
            let mut lr =
                AdaptiveLr::new(ExponLr::for_positions(&SceneScale::monocular()), c).unwrap();
            for _ in 0..1000 {
                lr.step();
            }
            let adj = lr.on_keyframe(&base, &(base * rot_deg(Vector3::new(0.0, 1.0, 0.0), deg)));
            assert_eq!(adj.counter_after, counter, "{deg} deg via rotations");
            assert_eq!(lr.iteration(), 1000, "the iteration count never moves back");
            assert!(adj.position_lr > 0.0);
        }
        assert_eq!(adjusted_counter(1000, f64::NAN, &c), 1000);
        let off = AdaptiveLrConfig {
            enabled: false,
            ..c
        };
        assert_eq!(adjusted_counter(1000, 45.0, &off), 1000);
    }

    #[test]
    fn a_turn_raises_the_position_rate() {
        let schedule = ExponLr::for_positions(&SceneScale::monocular());
        let mut lr = AdaptiveLr::new(schedule, AdaptiveLrConfig::default()).unwrap();
        for _ in 0..3000 {
            lr.step();
        }
        let before = lr.position_lr();
        let adj = lr.on_keyframe(&So3::identity(), &rot_deg(Vector3::z(), 30.0));
        assert!(adj.position_lr > before);
        assert_eq!(adj.position_lr, schedule.lr_f64(adj.counter_after));
        // Past 90 degrees the rate is the schedule's start, never 0.
        let adj = lr.on_keyframe(&So3::identity(), &rot_deg(Vector3::x(), 150.0));
        assert_eq!(adj.counter_after, 0);
        assert!((adj.position_lr - schedule.lr_init()).abs() < 1e-15);
    }

    #[test]
    fn invalid_configs_name_their_field() {
        let c = AdaptiveLrConfig {
            min_angle_deg: -1.0,
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("min_angle_deg")
        );
        let c = AdaptiveLrConfig {
            reset_angle_deg: 1.0,
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("reset_angle_deg")
        );
    }
}
