//! SE(3): rigid transforms. Stored as (R, t) acting as `x' = R x + t`.
//!
//! Tangent vectors are `tau = [rho; theta]` (translation part first), and the crate's pose update
//! is the left update `T <- Exp(tau) * T`.

use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector6};

use super::so3::{So3, hat, left_jacobian, left_jacobian_inverse};
use crate::error::{Error, Result};

/// A rigid transform. As a camera pose the crate stores `T_cw` (camera-from-world).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se3 {
    /// Rotation part.
    pub rotation: So3,
    /// Translation part.
    pub translation: Vector3<f64>,
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: So3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// From a rotation and translation.
    pub fn new(rotation: So3, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// Exponential map of `tau = [rho; theta]`: `R = Exp(theta)`, `t = J_l(theta) rho`.
    pub fn exp(tau: &Vector6<f64>) -> Self {
        let rho = Vector3::new(tau[0], tau[1], tau[2]);
        let theta = Vector3::new(tau[3], tau[4], tau[5]);
        Self {
            rotation: So3::exp(&theta),
            translation: left_jacobian(&theta) * rho,
        }
    }

    /// Logarithm map: `tau = [rho; theta]` with `|theta|` in [0, pi].
    pub fn log(&self) -> Vector6<f64> {
        let theta = self.rotation.log();
        let rho = left_jacobian_inverse(&theta) * self.translation;
        Vector6::new(rho.x, rho.y, rho.z, theta.x, theta.y, theta.z)
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self {
            rotation: r_inv,
            translation: -(r_inv.act(&self.translation)),
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.act(p) + self.translation
    }

    /// The homogeneous 4x4 matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// From a homogeneous 4x4 matrix; errors when the last row is not (0 0 0 1) or the rotation
    /// block is not a rotation.
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self> {
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if last
            .iter()
            .zip([0.0, 0.0, 0.0, 1.0])
            .any(|(a, b)| (a - b).abs() > 1e-9)
        {
            return Err(Error::invalid(
                "4x4 transform",
                format!("last row is {last:?}"),
            ));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        if !t.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid("4x4 transform", "translation is not finite"));
        }
        Ok(Self {
            rotation: So3::from_matrix(&r)?,
            translation: t,
        })
    }

    /// From the 12 numbers of a row-major 3x4 matrix `[R | t]` (the KITTI pose-file layout).
    pub fn from_rows_3x4(v: &[f64; 12]) -> Result<Self> {
        let m = Matrix4::new(
            v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0,
            0.0, 1.0,
        );
        Self::from_matrix(&m)
    }

    /// The 12 numbers of the row-major 3x4 matrix `[R | t]`.
    pub fn to_rows_3x4(&self) -> [f64; 12] {
        let m = self.matrix();
        let mut out = [0.0; 12];
        for r in 0..3 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)];
            }
        }
        out
    }

    /// The adjoint `Ad_T` acting on `[rho; theta]`: `T Exp(tau) T^-1 = Exp(Ad_T tau)`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let r = self.rotation.matrix();
        let mut ad = Matrix6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
        ad.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hat(&self.translation) * r));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
        ad
    }

    /// The left update used everywhere in the crate: `Exp(tau) * self`.
    pub fn left_update(&self, tau: &Vector6<f64>) -> Self {
        Se3::exp(tau) * *self
    }
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.act(&rhs.translation) + self.translation,
        }
    }
}
