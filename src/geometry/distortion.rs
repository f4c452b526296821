//! Radial-tangential lens distortion (OpenCV's five-coefficient model, also KITTI's and Waymo's).
//!
//! The model acts on normalised image coordinates `(x, y) = (X/Z, Y/Z)` of the undistorted
//! (pinhole) camera, so it is independent of the image resolution:
//!
//! ```text
//! r^2 = x^2 + y^2,   radial = 1 + k1 r^2 + k2 r^4 + k3 r^6
//! x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)
//! y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y
//! ```
//!
//! Distortion is explicit; undistortion has no closed form and is solved by Newton's method with
//! a backtracking line search and a convergence check, so it either returns the point to
//! ~1e-15 or an error. Its valid region is where the model is locally invertible (Jacobian
//! determinant > 0, radial factor > 0): outside, polynomial models fold back on themselves (with
//! `k2 < 0` the radius `r * radial(r)` peaks and then decreases) and a distorted point has no
//! preimage, or one that is not the physical ray.

use nalgebra::{Matrix2, Vector2};

use super::intrinsics::Intrinsics;
use crate::error::{Error, Result};

/// Newton iterations before undistortion gives up (convergence takes 3-6 for real lenses).
const MAX_ITERATIONS: usize = 50;

/// Residual (in normalised units, relative to `max(1, |p_d|)`) at which undistortion has
/// converged: a few ulps of the distortion's evaluation.
const TOLERANCE: f64 = 1e-14;

/// Residual still accepted when the line search can make no more progress: rounding in the
/// polynomial grows with its terms, so for far-out points the floor can lie above [`TOLERANCE`].
const STALL_TOLERANCE: f64 = 1e-11;

/// OpenCV's radial-tangential distortion coefficients, in OpenCV's order `(k1, k2, p1, p2, k3)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RadialTangential {
    /// Radial, `r^2` term.
    pub k1: f64,
    /// Radial, `r^4` term.
    pub k2: f64,
    /// Tangential (decentering), first.
    pub p1: f64,
    /// Tangential (decentering), second.
    pub p2: f64,
    /// Radial, `r^6` term.
    pub k3: f64,
}

impl RadialTangential {
    /// No distortion.
    pub fn none() -> Self {
        Self::default()
    }

    /// Validated constructor (every coefficient finite).
    pub fn new(k1: f64, k2: f64, p1: f64, p2: f64, k3: f64) -> Result<Self> {
        let d = Self { k1, k2, p1, p2, k3 };
        d.validate()?;
        Ok(d)
    }

    /// From the coefficients in OpenCV's `distCoeffs` order `[k1, k2, p1, p2, k3]` (the order of
    /// `intrinsics.txt`).
    pub fn from_opencv(c: [f64; 5]) -> Result<Self> {
        Self::new(c[0], c[1], c[2], c[3], c[4])
    }

    /// The coefficients in OpenCV's order `[k1, k2, p1, p2, k3]`.
    pub fn to_opencv(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Errors when a coefficient is not finite.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("k1", self.k1),
            ("k2", self.k2),
            ("p1", self.p1),
            ("p2", self.p2),
            ("k3", self.k3),
        ] {
            if !v.is_finite() {
                return Err(Error::invalid(
                    format!("distortion.{name}"),
                    format!("{v} is not finite"),
                ));
            }
        }
        Ok(())
    }

    /// True when every coefficient is exactly zero (undistortion is then the identity, and the
    /// frame preparation can skip resampling).
    pub fn is_identity(&self) -> bool {
        self.to_opencv().iter().all(|&c| c == 0.0)
    }

    /// `radial(r^2)` and its derivative with respect to `r^2`.
    fn radial(&self, r2: f64) -> (f64, f64) {
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let d_radial = self.k1 + r2 * (2.0 * self.k2 + r2 * 3.0 * self.k3);
        (radial, d_radial)
    }

    /// Distorts normalised coordinates: the model of the module docs.
    pub fn distort(&self, xn: f64, yn: f64) -> Vector2<f64> {
        let r2 = xn * xn + yn * yn;
        let (radial, _) = self.radial(r2);
        let xy = xn * yn;
        Vector2::new(
            xn * radial + 2.0 * self.p1 * xy + self.p2 * (r2 + 2.0 * xn * xn),
            yn * radial + self.p1 * (r2 + 2.0 * yn * yn) + 2.0 * self.p2 * xy,
        )
    }

    /// The Jacobian `d(x_d, y_d) / d(x, y)` of [`RadialTangential::distort`] (it is symmetric).
    pub fn distort_jacobian(&self, xn: f64, yn: f64) -> Matrix2<f64> {
        let r2 = xn * xn + yn * yn;
        let (radial, g) = self.radial(r2);
        let off = 2.0 * xn * yn * g + 2.0 * self.p1 * xn + 2.0 * self.p2 * yn;
        Matrix2::new(
            radial + 2.0 * xn * xn * g + 2.0 * self.p1 * yn + 6.0 * self.p2 * xn,
            off,
            off,
            radial + 2.0 * yn * yn * g + 6.0 * self.p1 * yn + 2.0 * self.p2 * xn,
        )
    }

    /// Whether the model is locally invertible and orientation-preserving at the normalised
    /// point `(xn, yn)`: radial factor > 0 and Jacobian determinant > 0. Points where this fails
    /// lie beyond the fold of the polynomial and are not physically imaged.
    pub fn is_invertible_at(&self, xn: f64, yn: f64) -> bool {
        let (radial, _) = self.radial(xn * xn + yn * yn);
        radial > 0.0 && self.distort_jacobian(xn, yn).determinant() > 0.0
    }

    /// Undistorts: the normalised point `(x, y)` with `distort(x, y) = (xd, yd)`, by Newton's
    /// method from `(xd, yd)`.
    ///
    /// Errors when the input is not finite, when an iterate leaves the valid region (see
    /// [`RadialTangential::is_invertible_at`]; typically a point outside the image the lens can
    /// produce), or when the iteration does not converge.
    pub fn undistort(&self, xd: f64, yd: f64) -> Result<Vector2<f64>> {
        if !(xd.is_finite() && yd.is_finite()) {
            return Err(Error::invalid(
                "distorted point",
                format!("({xd}, {yd}) is not finite"),
            ));
        }
        let target = Vector2::new(xd, yd);
        if self.is_identity() {
            return Ok(target);
        }
        let scale = target.norm().max(1.0);
        let outside = |x: &Vector2<f64>| {
            Error::degenerate(
                "lens undistortion",
                format!(
                    "({xd}, {yd}) is outside the region where the distortion is invertible \
                     (iterate ({}, {}))",
                    x.x, x.y
                ),
            )
        };
        let mut x = target;
        let mut residual = (self.distort(x.x, x.y) - target).norm();
        for _ in 0..MAX_ITERATIONS {
            if residual <= TOLERANCE * scale {
                return if self.is_invertible_at(x.x, x.y) {
                    Ok(x)
                } else {
                    Err(outside(&x))
                };
            }
            if !self.is_invertible_at(x.x, x.y) {
                return Err(outside(&x));
            }
            let f = self.distort(x.x, x.y) - target;
            let j = self.distort_jacobian(x.x, x.y);
            let det = j.determinant();
            // Cramer's rule for the 2x2 system J step = f (det > 0 checked above).
            let step = Vector2::new(
                (j[(1, 1)] * f.x - j[(0, 1)] * f.y) / det,
                (j[(0, 0)] * f.y - j[(1, 0)] * f.x) / det,
            );
            // Backtracking: a full Newton step is taken whenever it reduces the residual (always,
            // near the solution); halving keeps a far start from jumping across the fold.
            let mut lambda = 1.0;
            loop {
                let candidate = x - step * lambda;
                let r = (self.distort(candidate.x, candidate.y) - target).norm();
                if r < residual {
                    x = candidate;
                    residual = r;
                    break;
                }
                lambda *= 0.5;
                if lambda < 1e-6 {
                    // No descent left: converged to the rounding floor, or stuck.
                    return if residual <= STALL_TOLERANCE * scale && self.is_invertible_at(x.x, x.y)
                    {
                        Ok(x)
                    } else {
                        Err(Error::degenerate(
                            "lens undistortion",
                            format!("({xd}, {yd}): Newton stalled at residual {residual:.3e}"),
                        ))
                    };
                }
            }
        }
        Err(Error::degenerate(
            "lens undistortion",
            format!(
                "({xd}, {yd}): no convergence in {MAX_ITERATIONS} iterations \
                 (residual {residual:.3e})"
            ),
        ))
    }

    /// Distorts a pixel of the undistorted camera `k`: the pixel where the real lens images it.
    pub fn distort_pixel(&self, k: &Intrinsics, uv: &Vector2<f64>) -> Vector2<f64> {
        let n = k.to_normalized(uv);
        k.from_normalized(&self.distort(n.x, n.y))
    }

    /// Undistorts a pixel of the real (distorted) image to the pinhole camera `k`; errors as
    /// [`RadialTangential::undistort`].
    pub fn undistort_pixel(&self, k: &Intrinsics, uv: &Vector2<f64>) -> Result<Vector2<f64>> {
        let n = k.to_normalized(uv);
        let u = self.undistort(n.x, n.y)?;
        Ok(k.from_normalized(&u))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The brief's KITTI-/Waymo-like coefficients.
    fn lens() -> RadialTangential {
        RadialTangential::new(0.04, -0.3, 1e-3, -5e-4, 0.0).unwrap()
    }

    fn kitti_like() -> Intrinsics {
        Intrinsics::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap()
    }

    fn waymo_like() -> Intrinsics {
        Intrinsics::new(2055.6, 2055.6, 939.7, 641.1, 1920, 1280).unwrap()
    }

    /// Every `step`-th pixel of the image plus its last row and column.
    fn pixels(k: &Intrinsics, step: u32) -> Vec<Vector2<f64>> {
        let xs: Vec<u32> = (0..k.width)
            .step_by(step as usize)
            .chain([k.width - 1])
            .collect();
        let ys: Vec<u32> = (0..k.height)
            .step_by(step as usize)
            .chain([k.height - 1])
            .collect();
        ys.iter()
            .flat_map(|&y| {
                xs.iter()
                    .map(move |&x| Vector2::new(f64::from(x), f64::from(y)))
            })
            .collect()
    }

    #[test]
    fn distort_matches_the_formula_by_hand() {
        let d = RadialTangential::new(0.1, 0.01, 0.002, 0.003, 0.001).unwrap();
        let (x, y) = (0.3, -0.2);
        let r2: f64 = 0.13;
        let radial = 1.0 + 0.1 * r2 + 0.01 * r2 * r2 + 0.001 * r2.powi(3);
        let xd = x * radial + 2.0 * 0.002 * x * y + 0.003 * (r2 + 2.0 * x * x);
        let yd = y * radial + 0.002 * (r2 + 2.0 * y * y) + 2.0 * 0.003 * x * y;
        let got = d.distort(x, y);
        assert!(
            (got.x - xd).abs() < 1e-16 && (got.y - yd).abs() < 1e-16,
            "{got}"
        );
    }

    #[test]
    fn jacobian_by_finite_differences() {
        let d = RadialTangential::new(0.04, -0.3, 1e-3, -5e-4, 0.02).unwrap();
        let h = 1e-6;
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.7, 0.25), (0.5, 0.5)] {
            let mut fd = Matrix2::zeros();
            for i in 0..2 {
                let (dx, dy) = if i == 0 { (h, 0.0) } else { (0.0, h) };
                let col = (d.distort(x + dx, y + dy) - d.distort(x - dx, y - dy)) / (2.0 * h);
                fd.set_column(i, &col);
            }
            let err = (fd - d.distort_jacobian(x, y)).abs().max();
            assert!(err < 1e-9, "({x}, {y}): {err:e}");
        }
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let d = lens();
        for k in [kitti_like(), waymo_like()] {
            let mut worst = 0.0f64;
            for uv in pixels(&k, 7) {
                let n = k.to_normalized(&uv);
                let p = d.distort(n.x, n.y);
                let back = d.undistort(p.x, p.y).unwrap();
                worst = worst.max((back - n).norm());
            }
            eprintln!(
                "{}x{}: worst |undistort(distort(p)) - p| = {worst:.2e}",
                k.width, k.height
            );
            assert!(worst < 1e-10, "{worst:e}");
        }
    }

    #[test]
    fn distort_inverts_undistort_where_the_lens_images() {
        // Over the distorted image: corners of the KITTI-like image lie beyond the largest radius
        // this lens can produce (r_d max ~ 0.754 at r ~ 0.926), so some pixels must fail, with an
        // error, and the others round-trip.
        let d = lens();
        let k = kitti_like();
        let (mut ok, mut failed, mut worst) = (0, 0, 0.0f64);
        for uv in pixels(&k, 5) {
            match d.undistort_pixel(&k, &uv) {
                Ok(u) => {
                    ok += 1;
                    worst = worst.max((d.distort_pixel(&k, &u) - uv).norm());
                }
                Err(Error::Degenerate { .. }) => {
                    failed += 1;
                    let n = k.to_normalized(&uv);
                    assert!(
                        n.norm() > 0.7,
                        "failed well inside the valid region at {uv}"
                    );
                }
                Err(e) => panic!("unexpected error {e}"),
            }
        }
        eprintln!("distorted KITTI-like image: {ok} ok, {failed} outside, worst {worst:.2e} px");
        assert!(failed > 0 && ok > 4 * failed);
        assert!(worst < 1e-9, "{worst:e} px");
    }

    #[test]
    fn undistort_errors_outside_the_model() {
        let d = lens();
        assert!(d.undistort(0.9, 0.0).is_err(), "beyond the fold radius");
        assert!(d.undistort(5.0, 5.0).is_err());
        assert!(d.undistort(f64::NAN, 0.0).is_err());
        assert!(d.undistort(0.0, f64::INFINITY).is_err());
        // The fold itself: radius 0.926 in undistorted space is (close to) where det J = 0.
        assert!(d.is_invertible_at(0.9, 0.0));
        assert!(!d.is_invertible_at(0.95, 0.0));
    }

    #[test]
    fn identity_is_exact() {
        let d = RadialTangential::none();
        assert!(d.is_identity());
        assert!(!lens().is_identity());
        let p = d.undistort(0.123_456_789, -1.5).unwrap();
        assert_eq!((p.x, p.y), (0.123_456_789, -1.5));
        let q = d.distort(0.123_456_789, -1.5);
        assert_eq!((q.x, q.y), (0.123_456_789, -1.5));
    }

    #[test]
    fn constructors_validate_and_keep_opencv_order() {
        let c = [0.1, -0.2, 0.003, -0.004, 0.05];
        let d = RadialTangential::from_opencv(c).unwrap();
        assert_eq!(
            (d.k1, d.k2, d.p1, d.p2, d.k3),
            (0.1, -0.2, 0.003, -0.004, 0.05)
        );
        assert_eq!(d.to_opencv(), c);
        assert!(RadialTangential::new(f64::NAN, 0.0, 0.0, 0.0, 0.0).is_err());
        assert!(RadialTangential::from_opencv([0.0, 0.0, 0.0, 0.0, f64::INFINITY]).is_err());
    }
}
