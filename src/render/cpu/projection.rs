//! Per-Gaussian projection (3D Gaussian -> screen-space splat) and its exact backward.
//!
//! Forward: `p_c = W p_w + t`, pinhole mean, `Sigma_2D = N N^T + 0.3 I` with `N = J W R S`
//! (`= J W Sigma_world W^T J^T + 0.3 I`, written as `N N^T` so that it is positive semidefinite
//! by construction), conic, radius and tile rectangle. The determinant is evaluated by
//! Cauchy-Binet as a sum of squared 2x2 minors of `N` plus the dilation terms, which is the same
//! number as `a c - b^2` in exact arithmetic but never cancels to zero or below in `f32`.
//!
//! Backward: given the gradient with respect to the splat (2D mean, conic, opacity, rgb, depth),
//! the chain rule back to the map's parameters and to the camera twist (paths: 2D mean and depth
//! through `p_c`; covariance through `J(p_c)` and through `W`).

use super::binning::{BinningRule, footprint_tiles};
use super::composite::{RasterParams, binning_extent, footprint};
use super::float::Float;
use super::source::GaussianParams;
use crate::render::{COV2D_DILATION, Camera, MIN_QUATERNION_NORM2, RenderOptions, TILE_SIZE};

/// The camera in the rasterizer's scalar type, with what projection needs precomputed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CameraF<F> {
    /// `R_cw`.
    pub w: [[F; 3]; 3],
    /// `t_cw`.
    pub t: [F; 3],
    pub fx: F,
    pub fy: F,
    pub cx: F,
    pub cy: F,
    /// Tangent range `[lo, hi]` that `x/z` is clamped to inside `J` (+-inf without clamp).
    pub lim_x: [F; 2],
    /// Same for `y/z`.
    pub lim_y: [F; 2],
    pub near: F,
    pub width: usize,
    pub height: usize,
    pub tiles_x: usize,
    pub tiles_y: usize,
    /// Which tiles a Gaussian is binned to.
    pub binning: BinningRule,
}

impl<F: Float> CameraF<F> {
    /// From a validated camera and options.
    pub fn new(camera: &Camera, options: &RenderOptions) -> Self {
        let k = &camera.intrinsics;
        let r = camera.t_cw.rotation.matrix();
        let t = camera.t_cw.translation;
        let f = F::from_f64;
        let mut w = [[F::ZERO; 3]; 3];
        for (i, row) in w.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = f(r[(i, j)]);
            }
        }
        let (wd, ht) = (f64::from(k.width), f64::from(k.height));
        let (lim_x, lim_y) = match options.fov_clamp_margin {
            Some(m) => {
                let mx = f64::from(m) * wd / (2.0 * k.fx);
                let my = f64::from(m) * ht / (2.0 * k.fy);
                (
                    [
                        f((-0.5 - k.cx) / k.fx - mx),
                        f((wd - 0.5 - k.cx) / k.fx + mx),
                    ],
                    [
                        f((-0.5 - k.cy) / k.fy - my),
                        f((ht - 0.5 - k.cy) / k.fy + my),
                    ],
                )
            }
            None => (
                [f(f64::NEG_INFINITY), f(f64::INFINITY)],
                [f(f64::NEG_INFINITY), f(f64::INFINITY)],
            ),
        };
        let tile = TILE_SIZE as usize;
        let (width, height) = (k.width as usize, k.height as usize);
        Self {
            w,
            t: [f(t.x), f(t.y), f(t.z)],
            fx: f(k.fx),
            fy: f(k.fy),
            cx: f(k.cx),
            cy: f(k.cy),
            lim_x,
            lim_y,
            near: F::from_f32(options.near),
            width,
            height,
            tiles_x: width.div_ceil(tile),
            tiles_y: height.div_ceil(tile),
            binning: BinningRule::default(),
        }
    }

    /// The same camera with another binning rule.
    pub fn with_binning(self, binning: BinningRule) -> Self {
        Self { binning, ..self }
    }

    /// `W p + t`.
    #[inline]
    pub fn cam_from_world(&self, p: &[F; 3]) -> [F; 3] {
        let w = &self.w;
        [
            w[0][0] * p[0] + w[0][1] * p[1] + w[0][2] * p[2] + self.t[0],
            w[1][0] * p[0] + w[1][1] * p[1] + w[1][2] * p[2] + self.t[1],
            w[2][0] * p[0] + w[2][1] * p[1] + w[2][2] * p[2] + self.t[2],
        ]
    }
}

/// A rectangle of tiles `[x0, x1) x [y0, y1)`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub(crate) struct Rect {
    pub x0: u16,
    pub x1: u16,
    pub y0: u16,
    pub y1: u16,
}

impl Rect {
    /// Number of tiles.
    #[inline]
    pub fn count(&self) -> u32 {
        u32::from(self.x1 - self.x0) * u32::from(self.y1 - self.y0)
    }

    /// Width in tiles.
    #[inline]
    pub fn width(&self) -> u32 {
        u32::from(self.x1 - self.x0)
    }
}

/// Bit of [`GeomParams::flags`]: `x/z` was clamped inside `J`.
pub(crate) const FLAG_CLAMP_X: u8 = 1;
/// Bit of [`GeomParams::flags`]: `y/z` was clamped inside `J`.
pub(crate) const FLAG_CLAMP_Y: u8 = 2;
/// Bit of [`GeomParams::flags`] for colour channel `c`: `FLAG_COLOR_CLAMPED << c`.
pub(crate) const FLAG_COLOR_CLAMPED: u8 = 4;

/// What the backward needs besides [`RasterParams`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct GeomParams<F> {
    pub p_c: [F; 3],
    /// The normalised quaternion (w, x, y, z).
    pub q: [F; 4],
    /// `1 / |q_stored|`.
    pub inv_norm: F,
    /// `exp(log_scale)`.
    pub scale: [F; 3],
    pub flags: u8,
}

/// The outcome of projecting one Gaussian.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Projected<F> {
    Visible {
        raster: RasterParams<F>,
        geom: GeomParams<F>,
        /// The tiles it is binned to (see [`BinningRule`]).
        rect: Rect,
        radius: u32,
    },
    /// Behind the near plane or off screen.
    Outside,
    /// Non-finite parameters or covariance, or a degenerate quaternion.
    Invalid,
}

/// Rotation matrix of a unit quaternion (w, x, y, z).
#[inline]
pub(crate) fn rotation_matrix<F: Float>(q: &[F; 4]) -> [[F; 3]; 3] {
    let [w, x, y, z] = *q;
    let two = F::from_f64(2.0);
    let one = F::ONE;
    [
        [
            one - two * (y * y + z * z),
            two * (x * y - w * z),
            two * (x * z + w * y),
        ],
        [
            two * (x * y + w * z),
            one - two * (x * x + z * z),
            two * (y * z - w * x),
        ],
        [
            two * (x * z - w * y),
            two * (y * z + w * x),
            one - two * (x * x + y * y),
        ],
    ]
}

/// The chain of matrices between a Gaussian's parameters and its 2D covariance, shared by the
/// forward and the backward so both evaluate the very same numbers.
struct Chain<F> {
    inv_z: F,
    /// Tangents as used inside `J` (after the clamp).
    tan: [F; 2],
    /// `J = [[j00, 0, j02], [0, j11, j12]]`.
    j00: F,
    j02: F,
    j11: F,
    j12: F,
    /// `T = J W`, 2x3.
    t: [[F; 3]; 2],
    /// `R` of the normalised quaternion.
    r: [[F; 3]; 3],
    /// `M = R S`.
    m: [[F; 3]; 3],
    /// `N = T M`, 2x3; `Sigma_2D = N N^T + 0.3 I`.
    n: [[F; 3]; 2],
}

#[inline]
fn chain<F: Float>(cam: &CameraF<F>, p_c: &[F; 3], q: &[F; 4], s: &[F; 3]) -> (Chain<F>, u8) {
    let [x, y, z] = *p_c;
    let inv_z = F::ONE / z;
    let rx = x * inv_z;
    let ry = y * inv_z;
    let mut flags = 0u8;
    if rx < cam.lim_x[0] || rx > cam.lim_x[1] {
        flags |= FLAG_CLAMP_X;
    }
    if ry < cam.lim_y[0] || ry > cam.lim_y[1] {
        flags |= FLAG_CLAMP_Y;
    }
    let tx = rx.max(cam.lim_x[0]).min(cam.lim_x[1]);
    let ty = ry.max(cam.lim_y[0]).min(cam.lim_y[1]);
    let j00 = cam.fx * inv_z;
    let j02 = -(cam.fx * tx) * inv_z;
    let j11 = cam.fy * inv_z;
    let j12 = -(cam.fy * ty) * inv_z;
    let w = &cam.w;
    let mut t = [[F::ZERO; 3]; 2];
    for j in 0..3 {
        t[0][j] = j00 * w[0][j] + j02 * w[2][j];
        t[1][j] = j11 * w[1][j] + j12 * w[2][j];
    }
    let r = rotation_matrix(q);
    let mut m = [[F::ZERO; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] * s[j];
        }
    }
    let mut n = [[F::ZERO; 3]; 2];
    for row in 0..2 {
        for j in 0..3 {
            n[row][j] = t[row][0] * m[0][j] + t[row][1] * m[1][j] + t[row][2] * m[2][j];
        }
    }
    (
        Chain {
            inv_z,
            tan: [tx, ty],
            j00,
            j02,
            j11,
            j12,
            t,
            r,
            m,
            n,
        },
        flags,
    )
}

/// Projects one Gaussian.
#[inline]
pub(crate) fn project<F: Float>(cam: &CameraF<F>, g: &GaussianParams<F>) -> Projected<F> {
    if !g.is_finite() {
        return Projected::Invalid;
    }
    let p_c = cam.cam_from_world(&g.mean);
    if !p_c.iter().all(|v| v.is_finite()) {
        return Projected::Invalid;
    }
    // `!(z > near)` rather than `z <= near`: a NaN can no longer get here, but be explicit.
    if !(p_c[2] > cam.near) {
        return Projected::Outside;
    }
    let q = g.rotation;
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if !(n2 > F::from_f32(MIN_QUATERNION_NORM2)) || !n2.is_finite() {
        return Projected::Invalid;
    }
    let inv_norm = F::ONE / n2.sqrt();
    let qn = [
        q[0] * inv_norm,
        q[1] * inv_norm,
        q[2] * inv_norm,
        q[3] * inv_norm,
    ];
    let scale = [
        g.log_scale[0].exp(),
        g.log_scale[1].exp(),
        g.log_scale[2].exp(),
    ];
    let (ch, mut flags) = chain(cam, &p_c, &qn, &scale);

    let n = &ch.n;
    let dil = F::from_f32(COV2D_DILATION);
    let a0 = n[0][0] * n[0][0] + n[0][1] * n[0][1] + n[0][2] * n[0][2];
    let b = n[0][0] * n[1][0] + n[0][1] * n[1][1] + n[0][2] * n[1][2];
    let c0 = n[1][0] * n[1][0] + n[1][1] * n[1][1] + n[1][2] * n[1][2];
    let m01 = n[0][0] * n[1][1] - n[0][1] * n[1][0];
    let m02 = n[0][0] * n[1][2] - n[0][2] * n[1][0];
    let m12 = n[0][1] * n[1][2] - n[0][2] * n[1][1];
    let a = a0 + dil;
    let c = c0 + dil;
    let det = (m01 * m01 + m02 * m02 + m12 * m12) + dil * (a0 + c0) + dil * dil;
    if !(a.is_finite() && b.is_finite() && c.is_finite() && det.is_finite() && det > F::ZERO) {
        return Projected::Invalid;
    }
    let inv_det = F::ONE / det;
    let conic = [c * inv_det, -b * inv_det, a * inv_det];
    if !conic.iter().all(|v| v.is_finite()) {
        return Projected::Invalid;
    }

    // 3DGS's radius: 3 sigma of the larger eigenvalue, the discriminant floored at 0.1. The
    // discriminant ((a - c)/2)^2 + b^2 equals mid^2 - det without its cancellation.
    let half = F::from_f64(0.5);
    let mid = half * (a + c);
    let hd = half * (a - c);
    let disc_raw = hd * hd + b * b;
    let disc = disc_raw.max(F::from_f64(0.1));
    let lambda = mid + disc.sqrt();
    let radius = (F::from_f64(3.0) * lambda.sqrt()).ceil();

    let u = cam.fx * p_c[0] * ch.inv_z + cam.cx;
    let v = cam.fy * p_c[1] * ch.inv_z + cam.cy;

    // 3DGS's getRect: [floor((u - r)/16), floor((u + r + 15)/16)) clamped to the grid.
    let tile = F::from_f64(f64::from(TILE_SIZE));
    let tile_m1 = F::from_f64(f64::from(TILE_SIZE - 1));
    let clamp_tiles = |val: F, max: usize| -> u16 {
        let m = F::from_f64(max as f64);
        // NaN cannot occur (u, v finite, radius finite or +inf), but max/min map it to 0.
        val.floor().max(F::ZERO).min(m).to_f64() as u16
    };
    let rect = Rect {
        x0: clamp_tiles((u - radius) / tile, cam.tiles_x),
        x1: clamp_tiles((u + radius + tile_m1) / tile, cam.tiles_x),
        y0: clamp_tiles((v - radius) / tile, cam.tiles_y),
        y1: clamp_tiles((v + radius + tile_m1) / tile, cam.tiles_y),
    };
    if rect.x0 >= rect.x1 || rect.y0 >= rect.y1 {
        return Projected::Outside;
    }

    let opacity = F::ONE / (F::ONE + (-g.opacity_logit).exp());
    let extent = footprint(conic, opacity);
    // Visibility and the radius stay the 3-sigma rectangle's; only the binned tiles shrink
    // (possibly to none: then the Gaussian is visible but composited nowhere, as before).
    let rect = match cam.binning {
        BinningRule::Footprint => {
            let lmax = mid + disc_raw.sqrt();
            let bins = binning_extent([a, b, c], det, lmax, opacity, extent);
            footprint_tiles(rect, [u, v], bins, [cam.width, cam.height])
        }
        BinningRule::ThreeSigma => rect,
    };
    let mut color = [F::ZERO; 3];
    for (ch_i, (dst, src)) in color.iter_mut().zip(g.color).enumerate() {
        if src < F::ZERO {
            flags |= FLAG_COLOR_CLAMPED << ch_i;
        } else {
            *dst = src;
        }
    }
    Projected::Visible {
        raster: RasterParams {
            mean: [u, v],
            conic,
            opacity,
            extent,
            depth: p_c[2],
            color,
        },
        geom: GeomParams {
            p_c,
            q: qn,
            inv_norm,
            scale,
            flags,
        },
        rect,
        radius: radius.to_f64().min(f64::from(u32::MAX)) as u32,
    }
}

/// Index of the splat-gradient vector ([`SplatGrad`]): `dL/du`.
pub(crate) const G_MEAN_X: usize = 0;
/// `dL/dv`.
pub(crate) const G_MEAN_Y: usize = 1;
/// `dL/dA`, `dL/dB`, `dL/dC` of the conic `(A, B, C)` start here (B counted once: the power
/// uses `2 B dx dy` as `B dx dy` twice).
pub(crate) const G_CONIC: usize = 2;
/// `dL/dopacity` (the sigmoid's output).
pub(crate) const G_OPACITY: usize = 5;
/// `dL/drgb` (of the clamped colour) start here.
pub(crate) const G_COLOR: usize = 6;
/// `dL/dz` through the depth output.
pub(crate) const G_DEPTH: usize = 9;
/// Length of [`SplatGrad`].
pub(crate) const SPLAT_GRAD_LEN: usize = 10;

/// The gradient of the loss with respect to one splat's screen-space parameters.
pub(crate) type SplatGrad<F> = [F; SPLAT_GRAD_LEN];

/// Per-Gaussian parameter gradients.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct ParamGrads<F> {
    pub mean: [F; 3],
    pub rotation: [F; 4],
    pub log_scale: [F; 3],
    pub opacity_logit: F,
    pub color: [F; 3],
    pub mean2d_ndc_norm: F,
}

/// Chain rule from a splat's screen-space gradient to the camera twist `[rho; theta]` and, when
/// `PARAMS`, to the Gaussian's parameters. `PARAMS = false` is the tracking path; the compiler
/// drops the parameter maths.
#[inline]
pub(crate) fn project_backward<F: Float, const PARAMS: bool>(
    cam: &CameraF<F>,
    raster: &RasterParams<F>,
    geom: &GeomParams<F>,
    g: &SplatGrad<F>,
) -> (ParamGrads<F>, [F; 6]) {
    let zero = F::ZERO;
    let two = F::from_f64(2.0);
    let half = F::from_f64(0.5);
    let (ch, _) = chain(cam, &geom.p_c, &geom.q, &geom.scale);
    let [x, y, _z] = geom.p_c;
    let inv_z = ch.inv_z;
    let inv_z2 = inv_z * inv_z;

    // Conic -> covariance: dL/dSigma = -Q G_Q Q, with G_Q the symmetric split of (gA, gB, gC).
    let [qa, qb, qc] = raster.conic;
    let ga = g[G_CONIC];
    let gb = half * g[G_CONIC + 1];
    let gc = g[G_CONIC + 2];
    // P = G_Q Q
    let p00 = ga * qa + gb * qb;
    let p01 = ga * qb + gb * qc;
    let p10 = gb * qa + gc * qb;
    let p11 = gb * qb + gc * qc;
    // S = -Q P (symmetric in exact arithmetic; take its symmetric part).
    let s00 = -(qa * p00 + qb * p10);
    let s11 = -(qb * p01 + qc * p11);
    let s01 = -half * ((qa * p01 + qb * p11) + (qb * p00 + qc * p10));

    // Sigma_2D = N N^T + 0.3 I: dL/dN = 2 S N.
    let n = &ch.n;
    let mut gn = [[zero; 3]; 2];
    for j in 0..3 {
        gn[0][j] = two * (s00 * n[0][j] + s01 * n[1][j]);
        gn[1][j] = two * (s01 * n[0][j] + s11 * n[1][j]);
    }
    // N = T M: dL/dT = G_N M^T.
    let m = &ch.m;
    let mut gt = [[zero; 3]; 2];
    for row in 0..2 {
        for k in 0..3 {
            gt[row][k] = gn[row][0] * m[k][0] + gn[row][1] * m[k][1] + gn[row][2] * m[k][2];
        }
    }
    // T = J W: dL/dJ = G_T W^T (only the four structural entries of J), dL/dW = J^T G_T.
    let w = &cam.w;
    let dot_w =
        |row: usize, k: usize| gt[row][0] * w[k][0] + gt[row][1] * w[k][1] + gt[row][2] * w[k][2];
    let gj00 = dot_w(0, 0);
    let gj02 = dot_w(0, 2);
    let gj11 = dot_w(1, 1);
    let gj12 = dot_w(1, 2);
    let mut gw = [[zero; 3]; 3];
    for j in 0..3 {
        gw[0][j] = ch.j00 * gt[0][j];
        gw[1][j] = ch.j11 * gt[1][j];
        gw[2][j] = ch.j02 * gt[0][j] + ch.j12 * gt[1][j];
    }

    // dL/dp_c: 2D mean, J(p_c) and depth paths. J02 = -fx tx(x/z)/z with tx the clamped tangent:
    // dJ02/dx = -fx tx'/z^2, dJ02/dz = fx (tx' x/z^3 + tx/z^2), tx' in {0, 1}.
    let gu = g[G_MEAN_X];
    let gv = g[G_MEAN_Y];
    let dx_on = if geom.flags & FLAG_CLAMP_X == 0 {
        F::ONE
    } else {
        zero
    };
    let dy_on = if geom.flags & FLAG_CLAMP_Y == 0 {
        F::ONE
    } else {
        zero
    };
    let (fx, fy) = (cam.fx, cam.fy);
    let dj02_dx = -fx * dx_on * inv_z2;
    let dj12_dy = -fy * dy_on * inv_z2;
    let dj02_dz = fx * (dx_on * x * inv_z + ch.tan[0]) * inv_z2;
    let dj12_dz = fy * (dy_on * y * inv_z + ch.tan[1]) * inv_z2;
    let gpx = gu * fx * inv_z + gj02 * dj02_dx;
    let gpy = gv * fy * inv_z + gj12 * dj12_dy;
    let gpz = -(gu * fx * x + gv * fy * y) * inv_z2 - gj00 * fx * inv_z2 - gj11 * fy * inv_z2
        + gj02 * dj02_dz
        + gj12 * dj12_dz
        + g[G_DEPTH];
    let gp = [gpx, gpy, gpz];

    // Twist: d p_c = rho + theta x p_c, d W = hat(theta) W.
    // <G_W, hat(theta) W> = theta . (A21 - A12, A02 - A20, A10 - A01) with A = G_W W^T.
    let a_ik = |i: usize, k: usize| gw[i][0] * w[k][0] + gw[i][1] * w[k][1] + gw[i][2] * w[k][2];
    let pc = &geom.p_c;
    let pose = [
        gp[0],
        gp[1],
        gp[2],
        pc[1] * gp[2] - pc[2] * gp[1] + (a_ik(2, 1) - a_ik(1, 2)),
        pc[2] * gp[0] - pc[0] * gp[2] + (a_ik(0, 2) - a_ik(2, 0)),
        pc[0] * gp[1] - pc[1] * gp[0] + (a_ik(1, 0) - a_ik(0, 1)),
    ];

    let mut out = ParamGrads::default();
    if PARAMS {
        // p_c = W p_w + t: dL/dp_w = W^T dL/dp_c.
        for k in 0..3 {
            out.mean[k] = w[0][k] * gp[0] + w[1][k] * gp[1] + w[2][k] * gp[2];
        }
        // N = T M: dL/dM = T^T G_N; M = R S: dL/dR_ij = G_M_ij s_j, dL/ds_j = sum_i G_M_ij R_ij.
        let t = &ch.t;
        let r = &ch.r;
        let mut gr = [[zero; 3]; 3];
        for k in 0..3 {
            for j in 0..3 {
                let gm = t[0][k] * gn[0][j] + t[1][k] * gn[1][j];
                gr[k][j] = gm * geom.scale[j];
                // d/dlog s_j = s_j d/ds_j
                out.log_scale[j] += gm * r[k][j] * geom.scale[j];
            }
        }
        // R(q) for the unit quaternion, then through q_hat = q / |q|.
        let [qw, qx, qy, qz] = geom.q;
        let dw = two
            * (-qz * gr[0][1] + qy * gr[0][2] + qz * gr[1][0] - qx * gr[1][2] - qy * gr[2][0]
                + qx * gr[2][1]);
        let dx = two
            * (qy * gr[0][1] + qz * gr[0][2] + qy * gr[1][0] - two * qx * gr[1][1] - qw * gr[1][2]
                + qz * gr[2][0]
                + qw * gr[2][1]
                - two * qx * gr[2][2]);
        let dy = two
            * (-two * qy * gr[0][0]
                + qx * gr[0][1]
                + qw * gr[0][2]
                + qx * gr[1][0]
                + qz * gr[1][2]
                - qw * gr[2][0]
                + qz * gr[2][1]
                - two * qy * gr[2][2]);
        let dz = two
            * (-two * qz * gr[0][0] - qw * gr[0][1] + qx * gr[0][2] + qw * gr[1][0]
                - two * qz * gr[1][1]
                + qy * gr[1][2]
                + qx * gr[2][0]
                + qy * gr[2][1]);
        let dq = [dw, dx, dy, dz];
        let proj = qw * dw + qx * dx + qy * dy + qz * dz;
        for k in 0..4 {
            out.rotation[k] = (dq[k] - geom.q[k] * proj) * geom.inv_norm;
        }
        let o = raster.opacity;
        out.opacity_logit = g[G_OPACITY] * o * (F::ONE - o);
        for c in 0..3 {
            out.color[c] = if geom.flags & (FLAG_COLOR_CLAMPED << c) == 0 {
                g[G_COLOR + c]
            } else {
                zero
            };
        }
        let nx = gu * F::from_f64(cam.width as f64) * half;
        let ny = gv * F::from_f64(cam.height as f64) * half;
        out.mean2d_ndc_norm = (nx * nx + ny * ny).sqrt();
    }
    (out, pose)
}
