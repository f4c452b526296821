//! Geometry: Lie groups, cameras, lens distortion. Pure maths: no I/O, no threads.
//!
//! # Conventions (the one place they are written)
//! - Poses are stored as camera-from-world `T_cw`: `p_c = T_cw * p_w`. Public APIs that give "where
//!   the camera is" name it `T_wc` (`t_wc`).
//! - Tangent vectors of SE(3) are `tau = [rho; theta]`, translation first (as MonoGS's code; the
//!   paper writes xi = (omega, nu)). Poses are updated on the left: `T_cw <- Exp(tau) * T_cw`.
//!   Sim(3) appends the log-scale: `[rho; theta; sigma]`, scale `= exp(sigma)`.
//! - Quaternions are Hamilton, stored (w, x, y, z); every interface names its order.
//! - Camera axes are OpenCV's: x right, y down, z forward.
//! - Pixels: the centre of the top-left pixel is (0, 0) (see `intrinsics`); lens distortion acts
//!   on normalised coordinates `(x/z, y/z)` (see `distortion`).

pub(crate) mod distortion;
pub(crate) mod essential;
pub(crate) mod gauge;
pub(crate) mod intrinsics;
pub(crate) mod levenberg_marquardt;
pub(crate) mod pnp;
mod poly;
pub(crate) mod ransac;
pub(crate) mod se3;
pub(crate) mod sim3;
pub(crate) mod so3;
pub(crate) mod triangulation;
pub(crate) mod umeyama;

pub use distortion::RadialTangential;
pub use gauge::GaugeChange;
pub use intrinsics::Intrinsics;
pub use se3::Se3;
pub use sim3::Sim3;
pub use so3::So3;
pub use umeyama::{SimilarityTransform, align_se3, align_sim3};

/// Test-only helper shared by the geometry tests: an independent matrix exponential to check the
/// closed-form Lie-group maps against (their seeded generator is `crate::rng::SplitMix64`).
#[cfg(test)]
pub(crate) mod test_support {
    use nalgebra::SMatrix;

    /// The matrix exponential by scaling and squaring of a 50-term Taylor series: slow and
    /// branch-free, hence an independent reference for the closed forms.
    pub fn expm<const N: usize>(a: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
        let norm = a.abs().max() * N as f64;
        let mut squarings = 0;
        let mut scaled = *a;
        while norm / f64::from(1u32 << squarings) > 2.0 {
            squarings += 1;
        }
        scaled /= f64::from(1u32 << squarings);
        let mut term = SMatrix::<f64, N, N>::identity();
        let mut sum = term;
        for n in 1..50 {
            term = term * scaled / n as f64;
            sum += term;
        }
        for _ in 0..squarings {
            sum = sum * sum;
        }
        sum
    }
}
