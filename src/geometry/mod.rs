//! Geometry: Lie groups, cameras, alignment. Pure maths: no I/O, no threads.
//!
//! # Conventions (the one place they are written)
//! - Poses are stored as camera-from-world `T_cw`: `p_c = T_cw * p_w`. Public APIs that give "where
//!   the camera is" name it `T_wc` (`t_wc`).
//! - Tangent vectors of SE(3) are `tau = [rho; theta]`, translation first (as MonoGS's code; the
//!   paper writes xi = (omega, nu)). Poses are updated on the left: `T_cw <- Exp(tau) * T_cw`.
//! - Quaternions are Hamilton, stored (w, x, y, z); every interface names its order.
//! - Camera axes are OpenCV's: x right, y down, z forward.
//! - Pixels: the centre of the top-left pixel is (0, 0) (see [`intrinsics`]).

pub mod essential;
pub mod intrinsics;
pub mod pnp;
mod poly;
pub mod ransac;
pub mod se3;
pub mod so3;
pub mod triangulation;

pub use intrinsics::Intrinsics;
pub use se3::Se3;
pub use so3::So3;
