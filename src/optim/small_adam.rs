//! Adam over a small fixed-size vector in f64: the pose twist `tau = [rho; theta]` and the
//! exposure `(a, b)` of the affine brightness model `exp(a) I + b`, each component with its own
//! learning rate.
//!
//! The reference (MonoGS/OpenGS tracking, `tracking` in `utils/slam_frontend.py` and `update_pose`
//! in `utils/pose_utils.py`)
//! optimises zero-initialised deltas with torch's default Adam (eps 1e-8) and, after every step,
//! applies `T_cw <- Exp(tau) T_cw` and zeroes `tau` while the Adam moments persist; the exposure
//! is a persistent parameter. [`SmallAdam::step`] returns the increment for that use;
//! [`SmallAdam::step_params`] adds it to persistent parameters. The state lives on the stack:
//! no allocation.

use std::ops::Range;

use super::adam::{AdamHyper, check_lr};
use crate::error::{Error, Result};
use crate::gaussians::SceneScale;

/// Components of the pose twist's translation `rho` in a pose(+exposure) vector.
#[allow(dead_code, reason = "only the unit tests use it")]
pub const POSE_RHO: Range<usize> = 0..3;
/// Components of the pose twist's rotation `theta`.
#[allow(dead_code, reason = "only the unit tests use it")]
pub const POSE_THETA: Range<usize> = 3..6;
/// The exposure gain's log `a` in a pose + exposure vector.
pub const EXPOSURE_A: usize = 6;
/// The exposure offset `b` in a pose + exposure vector.
pub const EXPOSURE_B: usize = 7;

/// Reference tracking rate of `theta` (`Training.lr.cam_rot_delta`, radians; x 0.5 in BA).
pub const REFERENCE_CAMERA_ROTATION_LR: f64 = 0.003;
/// Reference rate of the exposure `a` and `b` (hard-coded 0.01).
pub const REFERENCE_EXPOSURE_LR: f64 = 0.01;

/// Adam over `[rho(3), theta(3), a, b]`.
pub type PoseExposureAdam = SmallAdam<8>;

/// The reference tracking rates for `[rho, theta, a, b]`: rho follows the scene scale
/// ([`SceneScale::camera_translation_lr`]), the rest do not. The mapper uses
/// [`SmallAdam::scale_lrs`]`(0.5)` on the pose part.
pub fn reference_pose_exposure_lrs(scale: &SceneScale) -> [f64; 8] {
    let t = f64::from(scale.camera_translation_lr());
    let r = REFERENCE_CAMERA_ROTATION_LR;
    let e = REFERENCE_EXPOSURE_LR;
    [t, t, t, r, r, r, e, e]
}

/// Adam over `N` f64 components with one learning rate each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmallAdam<const N: usize> {
    lrs: [f64; N],
    hyper: AdamHyper,
    m: [f64; N],
    v: [f64; N],
    t: u32,
}

impl<const N: usize> SmallAdam<N> {
    /// Zero state with per-component learning rates `lrs`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a negative or non-finite rate or invalid hyperparameters.
    pub fn new(lrs: [f64; N], hyper: AdamHyper) -> Result<Self> {
        hyper.validate()?;
        for (i, &lr) in lrs.iter().enumerate() {
            check_lr(&format!("SmallAdam lr[{i}]"), lr)?;
        }
        Ok(Self {
            lrs,
            hyper,
            m: [0.0; N],
            v: [0.0; N],
            t: 0,
        })
    }

    /// The learning rates.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn lrs(&self) -> &[f64; N] {
        &self.lrs
    }

    /// Sets component `i`'s rate.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for `i >= N` or an invalid rate.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn set_lr(&mut self, i: usize, lr: f64) -> Result<()> {
        check_lr(&format!("SmallAdam lr[{i}]"), lr)?;
        let slot = self
            .lrs
            .get_mut(i)
            .ok_or_else(|| Error::invalid("SmallAdam component", format!("{i} >= {N}")))?;
        *slot = lr;
        Ok(())
    }

    /// Multiplies the rates of `components` by `factor` (e.g. the mapper's 0.5 on the pose).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a range past `N` or a result that is not a valid rate; nothing
    /// changes then.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn scale_lrs(&mut self, components: Range<usize>, factor: f64) -> Result<()> {
        let mut lrs = self.lrs;
        let slice = lrs.get_mut(components.clone()).ok_or_else(|| {
            Error::invalid(
                "SmallAdam components",
                format!("{components:?} exceeds {N}"),
            )
        })?;
        for (k, lr) in slice.iter_mut().enumerate() {
            *lr *= factor;
            check_lr(&format!("SmallAdam lr[{}]", components.start + k), *lr)?;
        }
        self.lrs = lrs;
        Ok(())
    }

    /// Number of steps taken since creation or [`SmallAdam::reset`].
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn step_count(&self) -> u32 {
        self.t
    }

    /// Clears the moments and the step count (a new frame to track).
    pub fn reset(&mut self) {
        self.m = [0.0; N];
        self.v = [0.0; N];
        self.t = 0;
    }

    /// One Adam step on gradient `grad`; returns the increment to add to the parameters.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite gradient; the state is unchanged.
    pub fn step(&mut self, grad: &[f64; N]) -> Result<[f64; N]> {
        if let Some(i) = grad.iter().position(|g| !g.is_finite()) {
            return Err(Error::invalid(
                format!("SmallAdam gradient[{i}]"),
                format!("not finite ({})", grad[i]),
            ));
        }
        self.t = self.t.saturating_add(1);
        let (inv_bc1, bc2_sqrt) = self.hyper.bias_corrections(self.t);
        let (b1, b2, eps) = (self.hyper.beta1, self.hyper.beta2, self.hyper.eps);
        let mut delta = [0.0; N];
        for i in 0..N {
            let g = grad[i];
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            delta[i] = -self.lrs[i] * inv_bc1 * self.m[i] / (self.v[i].sqrt() / bc2_sqrt + eps);
        }
        Ok(delta)
    }

    /// One Adam step that adds the increment to `params`.
    ///
    /// # Errors
    /// As [`SmallAdam::step`]; `params` is unchanged then.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn step_params(&mut self, params: &mut [f64; N], grad: &[f64; N]) -> Result<()> {
        let delta = self.step(grad)?;
        for (p, d) in params.iter_mut().zip(delta) {
            *p += d;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_is_minus_lr_sign_per_component() {
        let lrs = [1e-3, 2e-3, 3e-3, 4e-3];
        let mut adam = SmallAdam::new(lrs, AdamHyper::TORCH_DEFAULT).unwrap();
        let d = adam.step(&[2.0, -0.5, 1e-3, -7.0]).unwrap();
        let expected = [-1e-3, 2e-3, -3e-3, 4e-3];
        for (a, b) in d.iter().zip(expected) {
            // |g| / (|g| + eps) differs from 1 by eps / |g| <= 1e-5.
            assert!((a - b).abs() <= 1e-5 * b.abs(), "{a} vs {b}");
        }
        assert_eq!(adam.step_count(), 1);
    }

    #[test]
    fn converges_on_an_ill_conditioned_quadratic() {
        // f(x) = 1/2 sum c_i (x_i - x*_i)^2 with curvatures over six decades, as (rho, theta, a, b)
        // see; Adam is invariant to the per-component curvature.
        let c = [1e-3, 1e-1, 1.0, 10.0, 1e2, 1e3, 0.5, 3.0];
        let target = [0.3, -0.2, 0.05, 0.01, -0.02, 0.03, 0.4, -0.1];
        let mut x = [0.0; 8];
        let mut adam = PoseExposureAdam::new(
            reference_pose_exposure_lrs(&SceneScale::monocular()),
            AdamHyper::TORCH_DEFAULT,
        )
        .unwrap();
        adam.scale_lrs(0..8, 10.0).unwrap();
        let schedule = crate::optim::ExponLr::new(1.0, 1e-3, 3000).unwrap();
        let base = *adam.lrs();
        for step in 0..3000 {
            let f = schedule.lr_f64(step);
            for (i, lr) in base.iter().enumerate() {
                adam.set_lr(i, lr * f).unwrap();
            }
            let grad: [f64; 8] = std::array::from_fn(|i| c[i] * (x[i] - target[i]));
            adam.step_params(&mut x, &grad).unwrap();
        }
        for i in 0..8 {
            assert!(
                (x[i] - target[i]).abs() < 1e-4,
                "component {i}: {} vs {}",
                x[i],
                target[i]
            );
        }
    }

    #[test]
    fn reference_rates_layout() {
        let lrs = reference_pose_exposure_lrs(&SceneScale::monocular().rescaled(4.0).unwrap());
        for i in POSE_RHO {
            assert!((lrs[i] - 0.004).abs() < 1e-9);
        }
        for i in POSE_THETA {
            assert_eq!(lrs[i], 0.003);
        }
        assert_eq!((lrs[EXPOSURE_A], lrs[EXPOSURE_B]), (0.01, 0.01));
    }

    #[test]
    fn bad_input_and_reset() {
        let mut adam = SmallAdam::new([0.1, 0.1], AdamHyper::TORCH_DEFAULT).unwrap();
        adam.step(&[1.0, 1.0]).unwrap();
        let before = adam;
        assert!(adam.step(&[f64::NAN, 1.0]).is_err());
        assert_eq!(adam, before);
        let mut p = [1.0, 2.0];
        assert!(adam.step_params(&mut p, &[1.0, f64::INFINITY]).is_err());
        assert_eq!(p, [1.0, 2.0]);
        assert!(adam.set_lr(2, 0.1).is_err());
        assert!(adam.set_lr(0, -0.1).is_err());
        assert!(adam.scale_lrs(1..3, 0.5).is_err());
        assert!(adam.scale_lrs(0..2, f64::NAN).is_err());
        assert_eq!(adam, before);
        adam.scale_lrs(0..1, 0.5).unwrap();
        assert_eq!(adam.lrs(), &[0.05, 0.1]);
        adam.reset();
        assert_eq!(adam.step_count(), 0);
        assert!(SmallAdam::new([f64::NAN], AdamHyper::TORCH_DEFAULT).is_err());
    }
}
