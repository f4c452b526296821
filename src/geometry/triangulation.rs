//! Triangulation of a 3D point from two or more views with known poses, and the quality figures a
//! consumer filters on: reprojection error, parallax angle, cheirality.
//!
//! Observations are normalised image coordinates `x_n = ((u - cx) / fx, (v - cy) / fy)` with the
//! pose `T_cw` of their view, so views may come from different cameras. Two methods:
//! - [`TriangulationMethod::Dlt`]: the linear homogeneous method (Hartley & Zisserman, sec. 12.2):
//!   each view gives `x P3 - P1 = 0`, `y P3 - P2 = 0`; the point is the right null vector of the
//!   stacked rows (each row scaled to unit norm so no view dominates by accident of scale).
//! - [`TriangulationMethod::Midpoint`]: the point nearest, in the least-squares sense, to all rays
//!   (`sum_i (I - d_i d_i^T) (X - c_i) = 0`); unlike the DLT it degrades gracefully at low
//!   parallax, but it minimises a 3D rather than an image error.
//!
//! [`refine_point`] then minimises the normalised-image reprojection error with Gauss-Newton.

use nalgebra::{Matrix3, Matrix4, Vector2, Vector3, Vector4};

use super::{Intrinsics, Se3};
use crate::error::{Error, Result};

/// The linear triangulation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TriangulationMethod {
    /// Linear homogeneous DLT (the default).
    #[default]
    Dlt,
    /// N-view midpoint: the point closest to all rays.
    #[allow(dead_code, reason = "only the unit tests use it")]
    Midpoint,
}

/// Triangulates one point, in world coordinates, from `poses_cw[i]` and `normalised[i]`.
///
/// Errors: mismatched lengths (`size_mismatch`); fewer than two views, rays that are parallel
/// (zero baseline or zero parallax) or a point at infinity (`degenerate`); non-finite input
/// (`invalid`). The point is returned even if it lies behind a camera: check with [`depth_in`].
pub fn triangulate(
    poses_cw: &[Se3],
    normalised: &[Vector2<f64>],
    method: TriangulationMethod,
) -> Result<Vector3<f64>> {
    validate(poses_cw, normalised)?;
    match method {
        TriangulationMethod::Dlt => dlt(poses_cw, normalised),
        TriangulationMethod::Midpoint => midpoint(poses_cw, normalised),
    }
}

/// Two-view convenience: the point in frame 1's camera coordinates from the relative pose `t_21`
/// (`p_2 = T_21 p_1`) and the normalised observations in frames 1 and 2.
pub fn triangulate_two_view(
    t_21: &Se3,
    x1: &Vector2<f64>,
    x2: &Vector2<f64>,
    method: TriangulationMethod,
) -> Result<Vector3<f64>> {
    triangulate(&[Se3::identity(), *t_21], &[*x1, *x2], method)
}

fn validate(poses_cw: &[Se3], normalised: &[Vector2<f64>]) -> Result<()> {
    if poses_cw.len() != normalised.len() {
        return Err(Error::size_mismatch(
            "triangulation observations (one per pose)",
            poses_cw.len(),
            normalised.len(),
        ));
    }
    if poses_cw.len() < 2 {
        return Err(Error::degenerate(
            "triangulation",
            format!("{} views, at least 2 needed", poses_cw.len()),
        ));
    }
    if let Some(i) = normalised
        .iter()
        .position(|x| !x.iter().all(|v| v.is_finite()))
    {
        return Err(Error::invalid(
            format!("triangulation observation {i}"),
            "not finite",
        ));
    }
    if let Some(i) = poses_cw.iter().position(|t| {
        !(t.translation.iter().all(|v| v.is_finite())
            && t.rotation.matrix().iter().all(|v| v.is_finite()))
    }) {
        return Err(Error::invalid(
            format!("triangulation pose {i}"),
            "not finite",
        ));
    }
    Ok(())
}

fn dlt(poses_cw: &[Se3], normalised: &[Vector2<f64>]) -> Result<Vector3<f64>> {
    // Accumulating A^T A (4x4) keeps this allocation-free for any number of views; in normalised
    // coordinates with unit rows its conditioning is ample for f64.
    let mut ata = Matrix4::<f64>::zeros();
    for (t, x) in poses_cw.iter().zip(normalised) {
        let r = t.rotation.matrix();
        let p = |i: usize| Vector4::new(r[(i, 0)], r[(i, 1)], r[(i, 2)], t.translation[i]);
        for row in [p(2) * x.x - p(0), p(2) * x.y - p(1)] {
            let n = row.norm();
            if n > 0.0 {
                let row = row / n;
                ata += row * row.transpose();
            }
        }
    }
    let eig = ata.symmetric_eigen();
    let imin = eig.eigenvalues.imin();
    let mut sorted = [
        eig.eigenvalues[0],
        eig.eigenvalues[1],
        eig.eigenvalues[2],
        eig.eigenvalues[3],
    ];
    sorted.sort_by(f64::total_cmp);
    // A second (near-)zero eigenvalue means a one-parameter family of solutions: the rays coincide.
    if sorted[1] <= 1e-14 * sorted[3] {
        return Err(Error::degenerate(
            "triangulation",
            "rays are parallel (no baseline or no parallax)",
        ));
    }
    let v = eig.eigenvectors.column(imin);
    let w = v[3];
    let xyz = Vector3::new(v[0], v[1], v[2]);
    if w.abs() <= 1e-12 * xyz.norm() {
        return Err(Error::degenerate("triangulation", "point at infinity"));
    }
    Ok(xyz / w)
}

fn midpoint(poses_cw: &[Se3], normalised: &[Vector2<f64>]) -> Result<Vector3<f64>> {
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::<f64>::zeros();
    for (t, x) in poses_cw.iter().zip(normalised) {
        let r_wc = t.rotation.inverse();
        let centre = -r_wc.act(&t.translation);
        let d = r_wc.act(&Vector3::new(x.x, x.y, 1.0)).normalize();
        let proj = Matrix3::identity() - d * d.transpose();
        a += proj;
        b += proj * centre;
    }
    let eig = a.symmetric_eigenvalues();
    let (lo, hi) = (eig.min(), eig.max());
    if lo <= 1e-12 * hi {
        return Err(Error::degenerate(
            "triangulation",
            "rays are parallel (no baseline or no parallax)",
        ));
    }
    let Some(chol) = a.cholesky() else {
        return Err(Error::degenerate(
            "triangulation",
            "singular midpoint system",
        ));
    };
    Ok(chol.solve(&b))
}

/// Gauss-Newton on the summed squared normalised reprojection error, from `point_w`.
///
/// Returns the start point unchanged when a view sees it behind the camera (the error is not
/// defined there). Errors as [`triangulate`].
pub fn refine_point(
    poses_cw: &[Se3],
    normalised: &[Vector2<f64>],
    point_w: &Vector3<f64>,
    iterations: usize,
) -> Result<Vector3<f64>> {
    validate(poses_cw, normalised)?;
    let cost_of = |p: &Vector3<f64>| -> Option<f64> {
        let mut c = 0.0;
        for (t, x) in poses_cw.iter().zip(normalised) {
            let q = t.transform_point(p);
            if q.z <= 0.0 {
                return None;
            }
            c += (Vector2::new(q.x / q.z, q.y / q.z) - x).norm_squared();
        }
        Some(c)
    };
    let mut p = *point_w;
    let Some(mut cost) = cost_of(&p) else {
        return Ok(p);
    };
    for _ in 0..iterations {
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for (t, x) in poses_cw.iter().zip(normalised) {
            let q = t.transform_point(&p);
            let iz = 1.0 / q.z;
            let r = Vector2::new(q.x * iz - x.x, q.y * iz - x.y);
            let jq = nalgebra::Matrix2x3::new(iz, 0.0, -q.x * iz * iz, 0.0, iz, -q.y * iz * iz);
            let j = jq * t.rotation.matrix();
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let Some(chol) = h.cholesky() else { break };
        let step = -chol.solve(&g);
        let candidate = p + step;
        match cost_of(&candidate) {
            Some(c) if c < cost => {
                p = candidate;
                cost = c;
            }
            _ => break,
        }
        if step.norm() <= 1e-12 * (1.0 + p.norm()) {
            break;
        }
    }
    Ok(p)
}

/// Depth (`z` in the camera frame) of `point_w` seen from `t_cw`; positive in front.
pub fn depth_in(t_cw: &Se3, point_w: &Vector3<f64>) -> f64 {
    t_cw.transform_point(point_w).z
}

/// True when the point is in front of every camera (cheirality).
pub fn in_front_of_all(poses_cw: &[Se3], point_w: &Vector3<f64>) -> bool {
    poses_cw.iter().all(|t| depth_in(t, point_w) > 0.0)
}

/// Pixel reprojection error of `point_w` observed at `pixel` by camera `k` at `t_cw`;
/// `None` when the point is behind the camera.
pub fn reprojection_error_px(
    k: &Intrinsics,
    t_cw: &Se3,
    point_w: &Vector3<f64>,
    pixel: &Vector2<f64>,
) -> Option<f64> {
    k.project(&t_cw.transform_point(point_w))
        .map(|uv| (uv - pixel).norm())
}

/// The largest angle, in radians, between the rays from the camera centres to `point_w`: the
/// parallax that decides how well the depth is determined.
pub fn parallax_angle(poses_cw: &[Se3], point_w: &Vector3<f64>) -> f64 {
    let mut best = 0.0f64;
    for (i, a) in poses_cw.iter().enumerate() {
        let ra = point_w - a.inverse().translation;
        for b in &poses_cw[i + 1..] {
            let rb = point_w - b.inverse().translation;
            // atan2 of |a x b| and a . b is accurate at small angles, unlike acos.
            let ang = ra.cross(&rb).norm().atan2(ra.dot(&rb));
            best = best.max(ang);
        }
    }
    best
}

/// A triangulated point with the figures to judge it by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulatedPoint {
    /// The point in world coordinates.
    pub point_w: Vector3<f64>,
    /// Largest pixel reprojection error over the views (infinite if behind a camera).
    pub max_reprojection_error_px: f64,
    /// Largest angle between two views' rays, in radians.
    pub parallax_rad: f64,
    /// In front of every camera.
    pub in_front: bool,
}

/// Triangulates from pixels of one camera `k` seen at `poses_cw`, refines the point by
/// Gauss-Newton (`refine_iterations`, 0 for the linear estimate alone) and reports its quality.
///
/// Errors as [`triangulate`], and `invalid` for invalid intrinsics.
pub fn triangulate_pixels(
    k: &Intrinsics,
    poses_cw: &[Se3],
    pixels: &[Vector2<f64>],
    method: TriangulationMethod,
    refine_iterations: usize,
) -> Result<TriangulatedPoint> {
    k.validate()?;
    const MAX_VIEWS_ON_STACK: usize = 16;
    let mut buf = [Vector2::zeros(); MAX_VIEWS_ON_STACK];
    let heap: Vec<Vector2<f64>>;
    let normalised: &[Vector2<f64>] = if pixels.len() <= MAX_VIEWS_ON_STACK {
        for (b, p) in buf.iter_mut().zip(pixels) {
            *b = Vector2::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy);
        }
        &buf[..pixels.len()]
    } else {
        heap = pixels
            .iter()
            .map(|p| Vector2::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy))
            .collect();
        &heap
    };
    let mut point_w = triangulate(poses_cw, normalised, method)?;
    if refine_iterations > 0 {
        point_w = refine_point(poses_cw, normalised, &point_w, refine_iterations)?;
    }
    let max_err = poses_cw
        .iter()
        .zip(pixels)
        .map(|(t, px)| reprojection_error_px(k, t, &point_w, px).unwrap_or(f64::INFINITY))
        .fold(0.0, f64::max);
    Ok(TriangulatedPoint {
        point_w,
        max_reprojection_error_px: max_err,
        parallax_rad: parallax_angle(poses_cw, &point_w),
        in_front: in_front_of_all(poses_cw, &point_w),
    })
}

#[cfg(test)]
mod tests {
    use super::super::So3;
    use super::*;
    use crate::rng::Pcg32;

    fn kitti() -> Intrinsics {
        Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).expect("k")
    }

    fn project_n(t: &Se3, p: &Vector3<f64>) -> Vector2<f64> {
        let q = t.transform_point(p);
        Vector2::new(q.x / q.z, q.y / q.z)
    }

    fn views(rng: &mut Pcg32, n: usize) -> Vec<Se3> {
        (0..n)
            .map(|i| {
                let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05;
                let c = Vector3::new(0.7 * i as f64, 0.1 * rng.normal(), 0.5 * i as f64);
                let r = So3::exp(&w);
                Se3::new(r, -r.act(&c))
            })
            .collect()
    }

    #[test]
    fn noise_free_points_are_recovered_exactly_by_both_methods() {
        let mut rng = Pcg32::new(1);
        for n in [2usize, 3, 6] {
            let poses = views(&mut rng, n);
            let p = Vector3::new(1.0, -0.5, 12.0);
            let obs: Vec<_> = poses.iter().map(|t| project_n(t, &p)).collect();
            for m in [TriangulationMethod::Dlt, TriangulationMethod::Midpoint] {
                let q = triangulate(&poses, &obs, m).expect("triangulate");
                assert!((q - p).norm() < 1e-9, "{m:?} {n} views: {q:?}");
            }
        }
    }

    #[test]
    fn two_view_helper_is_in_frame_one() {
        let t_21 = Se3::new(
            So3::exp(&Vector3::new(0.0, 0.1, 0.0)),
            Vector3::new(-1.0, 0.0, 0.0),
        );
        let p1 = Vector3::new(0.3, 0.2, 7.0);
        let x1 = Vector2::new(p1.x / p1.z, p1.y / p1.z);
        let x2 = project_n(&t_21, &p1);
        let q = triangulate_two_view(&t_21, &x1, &x2, TriangulationMethod::Dlt).expect("tri");
        assert!((q - p1).norm() < 1e-10);
    }

    #[test]
    fn noisy_refinement_does_not_increase_the_error() {
        let k = kitti();
        let mut rng = Pcg32::new(4);
        let mut sum_lin = 0.0;
        let mut sum_ref = 0.0;
        for _ in 0..200 {
            let poses = views(&mut rng, 3);
            let p = Vector3::new(
                4.0 * rng.normal(),
                rng.normal(),
                10.0 + 5.0 * rng.next_f64(),
            );
            let px: Vec<_> = poses
                .iter()
                .map(|t| {
                    k.project(&t.transform_point(&p)).expect("front")
                        + Vector2::new(rng.normal(), rng.normal()) * 0.5
                })
                .collect();
            let lin =
                triangulate_pixels(&k, &poses, &px, TriangulationMethod::Dlt, 0).expect("lin");
            let refd =
                triangulate_pixels(&k, &poses, &px, TriangulationMethod::Dlt, 10).expect("ref");
            assert!(refd.in_front && lin.in_front);
            // Gauss-Newton minimises the (normalised) reprojection error, so it never ends worse.
            let rms = |t: &TriangulatedPoint| -> f64 {
                poses
                    .iter()
                    .zip(&px)
                    .map(|(pose, x)| {
                        reprojection_error_px(&k, pose, &t.point_w, x)
                            .expect("f")
                            .powi(2)
                    })
                    .sum()
            };
            assert!(rms(&refd) <= rms(&lin) + 1e-12);
            sum_lin += (lin.point_w - p).norm() / p.z;
            sum_ref += (refd.point_w - p).norm() / p.z;
        }
        println!(
            "mean relative 3D error over 200 points: DLT {:.4}%, refined {:.4}%",
            sum_lin / 2.0,
            sum_ref / 2.0
        );
        assert!(sum_ref / 200.0 < 0.01);
    }

    #[test]
    fn quality_figures_match_closed_forms() {
        // Two cameras 2 m apart looking along z at a point 10 m ahead midway: the parallax is
        // 2 atan(1 / 10), the reprojection error of the exact point zero, both in front.
        let k = kitti();
        let left = Se3::identity();
        let right = Se3::new(So3::identity(), Vector3::new(-2.0, 0.0, 0.0));
        let p = Vector3::new(1.0, 0.0, 10.0);
        let px: Vec<_> = [left, right]
            .iter()
            .map(|t| k.project(&t.transform_point(&p)).expect("front"))
            .collect();
        let t = triangulate_pixels(&k, &[left, right], &px, TriangulationMethod::Midpoint, 5)
            .expect("tri");
        assert!((t.parallax_rad - 2.0 * (0.1f64).atan()).abs() < 1e-12);
        assert!(t.max_reprojection_error_px < 1e-9);
        assert!(t.in_front);
        // Mirror the observations through the centre of projection: the same rays meet behind.
        let behind = Vector3::new(-1.0, 0.0, -10.0);
        assert!(!in_front_of_all(&[left, right], &behind));
        assert!(reprojection_error_px(&k, &left, &behind, &px[0]).is_none());
        assert!((depth_in(&right, &p) - 10.0).abs() < 1e-12);
    }

    #[test]
    fn degenerate_input_is_an_error() {
        let t = Se3::identity();
        let x = Vector2::new(0.1, 0.2);
        for m in [TriangulationMethod::Dlt, TriangulationMethod::Midpoint] {
            // One view, mismatched lengths, zero baseline, non-finite.
            assert!(matches!(
                triangulate(&[t], &[x], m),
                Err(Error::Degenerate { .. })
            ));
            assert!(matches!(
                triangulate(&[t, t], &[x], m),
                Err(Error::SizeMismatch { .. })
            ));
            assert!(matches!(
                triangulate(&[t, t], &[x, x], m),
                Err(Error::Degenerate { .. })
            ));
            assert!(matches!(
                triangulate(&[t, t], &[x, Vector2::new(f64::NAN, 0.0)], m),
                Err(Error::InvalidInput { .. })
            ));
            // A baseline along the ray: the rays coincide, depth undetermined.
            let along = Se3::new(So3::identity(), -Vector3::new(0.1, 0.2, 1.0));
            assert!(matches!(
                triangulate(&[t, along], &[x, x], m),
                Err(Error::Degenerate { .. })
            ));
        }
    }
}
