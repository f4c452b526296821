//! 3DGS's log-linear learning-rate schedule (originally from mip-NeRF's `learning_rate_decay`).
//!
//! ```text
//! lr(t) = delay(t) * exp((1 - s) ln lr_init + s ln lr_final),   s = clamp(t / max_steps, 0, 1)
//! delay(t) = delay_mult + (1 - delay_mult) sin(pi/2 clamp(t / delay_steps, 0, 1))  if delay_steps > 0
//!          = 1                                                                    otherwise
//! ```
//! The reference (`opt_params` in OpenGS-SLAM's `configs/mono/waymo/base_config.yaml`)
//! drives only the means' rate with it: 0.0096 -> 9.6e-6 over 30000 steps, no delay
//! (`lr_delay_steps` = 0; its `delay_mult` 0.01 is therefore unused). The step is the mapper's
//! iteration counter, which the adaptive learning rate (eq. 10 of the paper) may move back; it is
//! unsigned here, so the reference's negative counter (its `iteration_count * (1 - sqrt(theta/90))`
//! goes below zero for a rotation over 90 degrees) cannot be expressed.

use crate::error::{Error, Result};
use crate::gaussians::SceneScale;

/// `opt_params.position_lr_max_steps`.
pub const REFERENCE_POSITION_LR_MAX_STEPS: u64 = 30_000;
/// `opt_params.position_lr_delay_mult` (unused by the reference since its delay is 0 steps).
pub const REFERENCE_POSITION_LR_DELAY_MULT: f64 = 0.01;

/// A log-linear decay from `lr_init` to `lr_final` over `max_steps`, with an optional
/// sine-shaped warm-up; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExponLr {
    lr_init: f64,
    lr_final: f64,
    max_steps: u64,
    delay_steps: u64,
    delay_mult: f64,
}

impl ExponLr {
    /// A schedule without warm-up. Both rates positive, or both zero (a schedule that is always 0).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite or negative rate, exactly one zero rate (its log
    /// is undefined), or `max_steps == 0`.
    pub fn new(lr_init: f64, lr_final: f64, max_steps: u64) -> Result<Self> {
        for (what, v) in [("lr_init", lr_init), ("lr_final", lr_final)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    format!("ExponLr.{what}"),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if (lr_init == 0.0) != (lr_final == 0.0) {
            return Err(Error::invalid(
                "ExponLr",
                format!("lr_init {lr_init} and lr_final {lr_final} must both be > 0 or both 0"),
            ));
        }
        if max_steps == 0 {
            return Err(Error::invalid("ExponLr.max_steps", "must be > 0"));
        }
        Ok(Self {
            lr_init,
            lr_final,
            max_steps,
            delay_steps: 0,
            delay_mult: 1.0,
        })
    }

    /// Adds a warm-up: the rate starts at `delay_mult x` the log-linear value and reaches it
    /// after `delay_steps` along a quarter sine.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless `delay_mult` is in [0, 1].
    pub fn with_delay(mut self, delay_steps: u64, delay_mult: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&delay_mult) {
            return Err(Error::invalid(
                "ExponLr.delay_mult",
                format!("must be in [0, 1], got {delay_mult}"),
            ));
        }
        self.delay_steps = delay_steps;
        self.delay_mult = delay_mult;
        Ok(self)
    }

    /// The reference position schedule in this map's units:
    /// `scale.position_lr_init()` -> `scale.position_lr_final()` over 30000 steps, no delay.
    pub fn for_positions(scale: &SceneScale) -> Self {
        Self {
            lr_init: f64::from(scale.position_lr_init()),
            lr_final: f64::from(scale.position_lr_final()),
            max_steps: REFERENCE_POSITION_LR_MAX_STEPS,
            delay_steps: 0,
            delay_mult: REFERENCE_POSITION_LR_DELAY_MULT,
        }
    }

    /// The rate at `step`, in f64.
    pub fn lr_f64(&self, step: u64) -> f64 {
        if self.lr_init == 0.0 {
            return 0.0;
        }
        let delay = if self.delay_steps > 0 {
            let s = (step as f64 / self.delay_steps as f64).clamp(0.0, 1.0);
            self.delay_mult + (1.0 - self.delay_mult) * (0.5 * std::f64::consts::PI * s).sin()
        } else {
            1.0
        };
        let s = (step as f64 / self.max_steps as f64).clamp(0.0, 1.0);
        delay * ((1.0 - s) * self.lr_init.ln() + s * self.lr_final.ln()).exp()
    }

    /// The rate at `step`, for the f32 optimiser.
    pub fn lr(&self, step: u64) -> f32 {
        self.lr_f64(step) as f32
    }

    /// The initial rate.
    pub fn lr_init(&self) -> f64 {
        self.lr_init
    }

    /// The final rate.
    pub fn lr_final(&self) -> f64 {
        self.lr_final
    }

    /// Steps to reach the final rate.
    pub fn max_steps(&self) -> u64 {
        self.max_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn reference_position_schedule_matches_the_closed_form() {
        let s = ExponLr::for_positions(&SceneScale::monocular());
        // lr(t) = 0.0096 * (1e-3)^(t / 30000).
        for (t, expected) in [
            (0u64, 0.0096),
            (1500, 0.0096 * 10f64.powf(-0.15)),
            (10_000, 0.00096),
            (30_000, 9.6e-6),
            (60_000, 9.6e-6),
        ] {
            assert!(
                rel(s.lr_f64(t), expected) < 1e-6,
                "t={t}: {} vs {expected}",
                s.lr_f64(t)
            );
        }
        // The notes' rounded figures.
        assert!((s.lr_f64(1500) - 0.0068).abs() < 5e-5);
        assert!((s.lr_f64(10_000) - 0.00096).abs() < 1e-8);
        assert!(rel(f64::from(s.lr(1500)), s.lr_f64(1500)) < 1e-7);
    }

    #[test]
    fn schedule_follows_the_scene_scale() {
        let k = 7.5;
        let a = ExponLr::for_positions(&SceneScale::monocular());
        let b = ExponLr::for_positions(&SceneScale::monocular().rescaled(k as f32).unwrap());
        for t in [0, 777, 29_999] {
            assert!(rel(b.lr_f64(t), k * a.lr_f64(t)) < 1e-6);
        }
    }

    #[test]
    fn delay_warms_up_along_a_quarter_sine() {
        let s = ExponLr::new(1.0, 1.0, 100)
            .unwrap()
            .with_delay(10, 0.01)
            .unwrap();
        assert!((s.lr_f64(0) - 0.01).abs() < 1e-12);
        let half = 0.01 + 0.99 * (0.25 * std::f64::consts::PI).sin();
        assert!((s.lr_f64(5) - half).abs() < 1e-12);
        assert_eq!(s.lr_f64(10), 1.0);
        assert_eq!(s.lr_f64(50), 1.0);
    }

    #[test]
    fn invalid_schedules_are_errors() {
        assert!(ExponLr::new(0.0, 1e-3, 10).is_err());
        assert!(ExponLr::new(-1.0, 1e-3, 10).is_err());
        assert!(ExponLr::new(1.0, f64::NAN, 10).is_err());
        assert!(ExponLr::new(1.0, 1e-3, 0).is_err());
        assert!(
            ExponLr::new(1.0, 1.0, 1)
                .unwrap()
                .with_delay(5, 1.5)
                .is_err()
        );
        let zero = ExponLr::new(0.0, 0.0, 10).unwrap();
        assert_eq!(zero.lr(3), 0.0);
    }
}
