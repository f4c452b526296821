//! SO(3): rotations as orthonormal 3x3 matrices, with exp/log maps.
//!
//! `exp` is Rodrigues' formula with a Taylor branch for small angles; `log` is stable over the
//! whole range, including angles near pi, where the usual `(R - R^T) / (2 sin theta)` formula
//! loses all precision (there the axis is taken from the symmetric part `R + R^T`).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// Angles below this use Taylor expansions (in radians).
pub(crate) const SMALL_ANGLE: f64 = 1e-5;

/// The skew-symmetric ("hat") matrix of `v`: `hat(v) * w = v x w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The inverse of [`hat`]: the vector of a skew-symmetric matrix (its antisymmetric part).
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    ) * 0.5
}

/// A 3D rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct So3 {
    matrix: Matrix3<f64>,
}

impl Default for So3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl So3 {
    /// The identity rotation.
    pub fn identity() -> Self {
        Self {
            matrix: Matrix3::identity(),
        }
    }

    /// Wraps a rotation matrix, re-orthonormalising it (via the nearest unit quaternion).
    ///
    /// Errors if the matrix is not finite or is far from a rotation (|det - 1| > 1e-3 or
    /// `R^T R` off identity by more than 1e-3), since silently "fixing" a reflection or a scaled
    /// matrix would hide a caller's convention bug.
    pub fn from_matrix(m: &Matrix3<f64>) -> Result<Self> {
        if !m.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid(
                "rotation matrix",
                "contains NaN or infinity",
            ));
        }
        let det = m.determinant();
        let ortho_err = (m.transpose() * m - Matrix3::identity()).abs().max();
        if (det - 1.0).abs() > 1e-3 || ortho_err > 1e-3 {
            return Err(Error::invalid(
                "rotation matrix",
                format!("not a rotation (det {det:.6}, |R^T R - I| {ortho_err:.2e})"),
            ));
        }
        Ok(Self::from_matrix_unchecked(m))
    }

    /// Wraps a matrix known to be (close to) a rotation, projecting it onto SO(3).
    pub fn from_matrix_unchecked(m: &Matrix3<f64>) -> Self {
        let rot = nalgebra::Rotation3::from_matrix_unchecked(*m);
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        Self {
            matrix: q.to_rotation_matrix().into_inner(),
        }
    }

    /// From a Hamilton quaternion in (w, x, y, z) order; it is normalised. Errors on a zero or
    /// non-finite quaternion.
    pub fn from_quaternion_wxyz(q: [f64; 4]) -> Result<Self> {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        if !n.is_finite() || n < 1e-12 {
            return Err(Error::invalid(
                "quaternion",
                format!("degenerate (norm {n})"),
            ));
        }
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        Ok(Self {
            matrix: uq.to_rotation_matrix().into_inner(),
        })
    }

    /// The Hamilton quaternion in (w, x, y, z) order, with w >= 0.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let rot = nalgebra::Rotation3::from_matrix_unchecked(self.matrix);
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// The rotation matrix.
    pub fn matrix(&self) -> &Matrix3<f64> {
        &self.matrix
    }

    /// Exponential map: rotation by `|omega|` radians about `omega / |omega|` (Rodrigues).
    pub fn exp(omega: &Vector3<f64>) -> Self {
        let theta2 = omega.norm_squared();
        let theta = theta2.sqrt();
        let k = hat(omega);
        let (a, b) = if theta < SMALL_ANGLE {
            // sin(t)/t and (1 - cos t)/t^2 to second order.
            (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
        } else {
            (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
        };
        Self {
            matrix: Matrix3::identity() + k * a + k * k * b,
        }
    }

    /// Logarithm map: the rotation vector `omega` with `|omega|` in [0, pi].
    pub fn log(&self) -> Vector3<f64> {
        let r = &self.matrix;
        let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
        let axis_sin = vee(r); // = sin(theta) * axis
        let sin_theta = axis_sin.norm();
        let theta = sin_theta.atan2(cos_theta);
        if theta < SMALL_ANGLE {
            // theta / sin(theta) ~ 1 + theta^2 / 6
            return axis_sin * (1.0 + theta * theta / 6.0);
        }
        if cos_theta > -0.7 {
            return axis_sin * (theta / sin_theta);
        }
        // Near pi: R + R^T = 2 cos(t) I + 2 (1 - cos t) a a^T. Take the best-conditioned column
        // of a a^T for the axis, then fix the sign from the antisymmetric part.
        let sym = (r + r.transpose()) * 0.5 - Matrix3::identity() * cos_theta;
        let denom = 1.0 - cos_theta;
        let diag = Vector3::new(sym[(0, 0)], sym[(1, 1)], sym[(2, 2)]);
        let i = diag.imax();
        let mut axis = Vector3::new(sym[(0, i)], sym[(1, i)], sym[(2, i)]) / denom;
        axis /= axis.norm();
        if axis.dot(&axis_sin) < 0.0 {
            axis = -axis;
        }
        axis * theta
    }

    /// The inverse rotation.
    pub fn inverse(&self) -> Self {
        Self {
            matrix: self.matrix.transpose(),
        }
    }

    /// Rotates a vector.
    pub fn act(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.matrix * v
    }

    /// Rotation angle in radians, in [0, pi], computed stably from the quaternion
    /// (`2 atan2(|v|, |w|)`), not from `acos` of the trace.
    pub fn angle(&self) -> f64 {
        let q = self.quaternion_wxyz();
        let v = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        2.0 * v.atan2(q[0].abs())
    }
}

impl std::ops::Mul for So3 {
    type Output = So3;
    fn mul(self, rhs: So3) -> So3 {
        So3 {
            matrix: self.matrix * rhs.matrix,
        }
    }
}

/// The left Jacobian of SO(3), `J_l(omega)`: `Exp(omega + d) ~ Exp(J_l(omega) d) Exp(omega)`.
/// It is also the `V` matrix of the SE(3) exponential.
pub fn left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let (b, c) = if theta < SMALL_ANGLE {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    Matrix3::identity() + k * b + k * k * c
}

/// The inverse of [`left_jacobian`].
pub fn left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let c = if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let half = 0.5 * theta;
        (1.0 - half * half.cos() / half.sin()) / theta2
    };
    Matrix3::identity() - k * 0.5 + k * k * c
}
