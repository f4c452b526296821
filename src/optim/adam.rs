//! Adam's hyperparameters and its per-element update, shared by the map optimiser
//! ([`GaussianAdam`](super::GaussianAdam)) and the small-vector one ([`SmallAdam`](super::SmallAdam)).
//!
//! The update is torch's `Adam` (Kingma & Ba, Algorithm 1, with the bias corrections folded into
//! the step size, as torch's non-fused implementation does), for step count `t >= 1`:
//! ```text
//! m <- beta1 m + (1 - beta1) g
//! v <- beta2 v + (1 - beta2) g^2
//! p <- p - (lr / (1 - beta1^t)) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
//! ```
//! The bias-correction factors are computed in f64 from the integer `t` and rounded once, so every
//! caller that has the same `t` gets bit-identical factors.

use crate::error::{Error, Result};

/// Adam's decay rates and epsilon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamHyper {
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// Added to the bias-corrected RMS.
    pub eps: f64,
}

impl AdamHyper {
    /// 3DGS's Gaussian optimiser: betas (0.9, 0.999), eps 1e-15.
    pub const GAUSSIANS: AdamHyper = AdamHyper {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-15,
    };

    /// torch's defaults, which MonoGS/OpenGS use for the pose and exposure: eps 1e-8.
    pub const TORCH_DEFAULT: AdamHyper = AdamHyper {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };

    /// Checks `0 <= beta < 1` and `eps` finite and positive.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] naming the field.
    pub fn validate(&self) -> Result<()> {
        for (what, b) in [("adam.beta1", self.beta1), ("adam.beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(Error::invalid(what, format!("must be in [0, 1), got {b}")));
            }
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::invalid(
                "adam.eps",
                format!("must be finite and > 0, got {}", self.eps),
            ));
        }
        Ok(())
    }

    /// `(1 / (1 - beta1^t), sqrt(1 - beta2^t))` for step count `t >= 1`, in f64.
    pub fn bias_corrections(&self, t: u32) -> (f64, f64) {
        let t = i32::try_from(t).unwrap_or(i32::MAX);
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        (1.0 / bc1, bc2.sqrt())
    }
}

impl Default for AdamHyper {
    fn default() -> Self {
        Self::GAUSSIANS
    }
}

/// Checks a learning rate: finite and `>= 0` (0 freezes a group: its moments advance, the
/// parameters do not move).
pub(crate) fn check_lr(what: &str, lr: f64) -> Result<()> {
    if lr.is_finite() && lr >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            what,
            format!("learning rate must be finite and >= 0, got {lr}"),
        ))
    }
}

/// The f32 constants of one Adam update at one step count.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepF32 {
    pub beta1: f32,
    pub one_minus_beta1: f32,
    pub beta2: f32,
    pub one_minus_beta2: f32,
    pub eps: f32,
    /// `lr / (1 - beta1^t)`.
    pub step_size: f32,
    /// `sqrt(1 - beta2^t)`.
    pub bc2_sqrt: f32,
}

impl StepF32 {
    pub fn new(h: &AdamHyper, lr: f32, t: u32) -> Self {
        let (inv_bc1, bc2_sqrt) = h.bias_corrections(t);
        Self {
            beta1: h.beta1 as f32,
            one_minus_beta1: (1.0 - h.beta1) as f32,
            beta2: h.beta2 as f32,
            one_minus_beta2: (1.0 - h.beta2) as f32,
            eps: h.eps as f32,
            step_size: (f64::from(lr) * inv_bc1) as f32,
            bc2_sqrt: bc2_sqrt as f32,
        }
    }

    /// One element's update. Dense and visible-only paths both call this, so they agree bit for
    /// bit.
    #[inline(always)]
    pub fn update(&self, p: &mut f32, m: &mut f32, v: &mut f32, g: f32) {
        *m = self.beta1 * *m + self.one_minus_beta1 * g;
        *v = self.beta2 * *v + self.one_minus_beta2 * (g * g);
        let denom = v.sqrt() / self.bc2_sqrt + self.eps;
        *p -= self.step_size * (*m / denom);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hyper_validation() {
        AdamHyper::GAUSSIANS.validate().unwrap();
        AdamHyper::TORCH_DEFAULT.validate().unwrap();
        for h in [
            AdamHyper {
                beta1: 1.0,
                ..AdamHyper::GAUSSIANS
            },
            AdamHyper {
                beta2: -0.1,
                ..AdamHyper::GAUSSIANS
            },
            AdamHyper {
                eps: 0.0,
                ..AdamHyper::GAUSSIANS
            },
            AdamHyper {
                eps: f64::NAN,
                ..AdamHyper::GAUSSIANS
            },
        ] {
            assert!(h.validate().is_err(), "{h:?}");
        }
        assert!(check_lr("x", -1e-3).is_err());
        assert!(check_lr("x", f64::INFINITY).is_err());
        check_lr("x", 0.0).unwrap();
    }

    #[test]
    fn bias_corrections_closed_form() {
        let h = AdamHyper::GAUSSIANS;
        let (a, b) = h.bias_corrections(1);
        assert!((a - 10.0).abs() < 1e-12);
        assert!((b - 0.001f64.sqrt()).abs() < 1e-15);
        let (a, b) = h.bias_corrections(u32::MAX);
        assert_eq!((a, b), (1.0, 1.0));
    }

    /// An independent scalar f64 Adam, written from Kingma & Ba's Algorithm 1 with explicit
    /// bias-corrected moments.
    #[test]
    fn update_matches_textbook_adam_in_f64() {
        let h = AdamHyper {
            eps: 1e-8,
            ..AdamHyper::GAUSSIANS
        };
        let lr = 0.01;
        let grads = [0.3, -1.2, 0.05, 2.0, -0.7];
        let (mut p32, mut m32, mut v32) = (1.0f32, 0.0f32, 0.0f32);
        let (mut p, mut m, mut v) = (1.0f64, 0.0f64, 0.0f64);
        for (t, &g) in grads.iter().enumerate() {
            let t = t as i32 + 1;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            let m_hat = m / (1.0 - 0.9f64.powi(t));
            let v_hat = v / (1.0 - 0.999f64.powi(t));
            p -= lr * m_hat / (v_hat.sqrt() + 1e-8);
            StepF32::new(&h, lr as f32, t as u32).update(&mut p32, &mut m32, &mut v32, g as f32);
            assert!((f64::from(p32) - p).abs() < 1e-6, "t={t}: {p32} vs {p}");
        }
    }
}
