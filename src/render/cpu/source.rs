//! Where the rasterizer reads Gaussian parameters from, in its scalar type.
//!
//! Production reads the `f32` [`GaussianMap`]; the tests read an `f64` map so finite differences
//! can perturb parameters by far less than an `f32` ulp.

use super::float::Float;
use crate::gaussians::GaussianMap;

/// One Gaussian's parameters in the storage parameterisation (see `gaussians::map`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GaussianParams<F> {
    pub mean: [F; 3],
    /// Quaternion (w, x, y, z), not necessarily normalised.
    pub rotation: [F; 4],
    pub log_scale: [F; 3],
    pub opacity_logit: F,
    /// Linear RGB, before the forward's clamp at 0.
    pub color: [F; 3],
}

impl<F: Float> GaussianParams<F> {
    /// Whether every parameter is finite.
    pub fn is_finite(&self) -> bool {
        self.mean.iter().all(|v| v.is_finite())
            && self.rotation.iter().all(|v| v.is_finite())
            && self.log_scale.iter().all(|v| v.is_finite())
            && self.opacity_logit.is_finite()
            && self.color.iter().all(|v| v.is_finite())
    }
}

/// Indexed read access to Gaussian parameters. `params(i)` is only called for `i < len()`.
pub(crate) trait GaussianSource<F>: Sync {
    /// Number of Gaussians.
    fn len(&self) -> usize;
    /// The i-th Gaussian.
    fn params(&self, i: usize) -> GaussianParams<F>;
}

impl<F: Float> GaussianSource<F> for GaussianMap {
    fn len(&self) -> usize {
        self.means.len()
    }

    #[inline]
    fn params(&self, i: usize) -> GaussianParams<F> {
        // Lengths were checked equal by `validate_map` before any call.
        let m = self.means[i];
        let q = self.rotations[i];
        let s = self.log_scales[i];
        let c = self.colors[i];
        let f = F::from_f32;
        GaussianParams {
            mean: [f(m[0]), f(m[1]), f(m[2])],
            rotation: [f(q[0]), f(q[1]), f(q[2]), f(q[3])],
            log_scale: [f(s[0]), f(s[1]), f(s[2])],
            opacity_logit: f(self.opacity_logits[i]),
            color: [f(c[0]), f(c[1]), f(c[2])],
        }
    }
}
