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
//! - Pixels: the centre of the top-left pixel is (0, 0) (see [`intrinsics`]); lens distortion acts
//!   on normalised coordinates `(x/z, y/z)` (see [`distortion`]).

pub(crate) mod distortion;
pub(crate) mod essential;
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
pub use intrinsics::Intrinsics;
pub use se3::Se3;
pub use sim3::Sim3;
pub use so3::So3;
pub use umeyama::{SimilarityTransform, align_se3, align_sim3};

/// Test-only helpers shared by the geometry tests: a seeded generator (no `rand` dependency) and an
/// independent matrix exponential to check the closed-form Lie-group maps against.
#[cfg(test)]
pub(crate) mod test_support {
    use nalgebra::{SMatrix, Vector3};

    /// SplitMix64: small, seeded, good enough for test inputs.
    pub struct Rng(u64);

    impl Rng {
        pub fn new(seed: u64) -> Self {
            Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03)
        }
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        /// Uniform in [0, 1).
        pub fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Uniform in [lo, hi).
        pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.uniform()
        }
        /// Uniform in the cube [-1, 1)^3.
        pub fn cube3(&mut self) -> Vector3<f64> {
            Vector3::new(
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            )
        }
        /// Uniform on the unit sphere (rejection sampling in the cube).
        pub fn unit3(&mut self) -> Vector3<f64> {
            loop {
                let v = self.cube3();
                let n = v.norm();
                if n > 0.1 && n <= 1.0 {
                    return v / n;
                }
            }
        }
    }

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
