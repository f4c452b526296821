//! The per-pixel compositing rule, in one place: what it reads of a projected Gaussian
//! ([`RasterParams`], written by `projection`), its constants ([`Rule`]), a splat's value at a
//! pixel ([`splat_at`], shared by the forward and backward row loops so their decisions cannot
//! drift apart), and the [`footprint`] outside which a splat never passes the alpha threshold
//! (the row loops only visit its pixels). [`eval`] states the rule for one pixel in plain
//! scalar form; the tests check the vectorised forward against it bit for bit.

use super::float::Float;
use crate::render::{ALPHA_MAX, ALPHA_MIN, TOUCHED_TRANSMITTANCE, TRANSMITTANCE_MIN};

/// Margin (in the exponent) between the footprint's threshold and the exact alpha test.
const FOOTPRINT_MARGIN: f64 = 1e-3;

/// Where a splat can pass the alpha threshold: every pixel where it does lies within
/// `|dx| <= extent[0]`, `|dy| <= extent[1]` of the mean (negative extents: nowhere).
///
/// Alpha passes only where the exponent reaches `ln(1/255) - ln(opacity)`; with a margin
/// (`FOOTPRINT_MARGIN`, far above the rounding of `o exp(p)`) call that `skip_below`. The
/// ellipse `d^T Q d <= -2 skip_below` has half-extents `sqrt(-2 skip_below (Q^-1)_xx)` and
/// `sqrt(-2 skip_below (Q^-1)_yy)`, evaluated in `f64` (the products of `f32` conic entries are
/// exact there). They are widened for the rounding of the exponent in the working type, whose
/// error grows with the conic's condition number `kappa` (a thin diagonal ellipse sums large
/// terms of opposite sign): by `1e-3 + 16 eps kappa` relative, plus `1e-3` px; where that bound
/// would exceed a quarter (kappa > ~1e5 in `f32`) there is no restriction at all. So the
/// footprint only drops pixels whose alpha fails anyway; it is a pure speed-up (a test probes
/// it with conics of condition number up to 1e6).
pub(crate) fn footprint<F: Float>(conic: [F; 3], opacity: F) -> [F; 2] {
    let skip_below = F::from_f32(ALPHA_MIN).ln() - opacity.ln() - F::from_f64(FOOTPRINT_MARGIN);
    let s = skip_below.to_f64();
    // `o < 1/255` (or o = 0, where ln gives -inf and `skip_below` +inf): alpha never passes.
    if !(s < 0.0) {
        return [-F::ONE, -F::ONE];
    }
    let unbounded = [F::from_f64(f64::INFINITY); 2];
    let [a, b, c] = conic.map(|v| v.to_f64());
    let det = a * c - b * b;
    if !(det > 0.0 && det.is_finite()) {
        return unbounded;
    }
    let mid = 0.5 * (a + c);
    let lmax = mid + (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let kappa = lmax * lmax / det;
    let slack = 16.0 * F::EPSILON.to_f64() * kappa;
    if !(slack < 0.25) {
        return unbounded;
    }
    let grow = 1.0 + 1e-3 + slack;
    let r2 = -2.0 * s;
    let ext_x = (r2 * c / det).sqrt() * grow + 1e-3;
    let ext_y = (r2 * a / det).sqrt() * grow + 1e-3;
    [F::from_f64(ext_x), F::from_f64(ext_y)]
}

/// The half-extents a Gaussian is binned by: per axis the larger of [`footprint`]'s `extent` and
/// the GPU backend's footprint (shaders/project.wgsl, 4x the margins, from the covariance
/// `(a, b, c)`, its determinant and larger eigenvalue `lmax`), mirrored operation for operation
/// in the working type. Being at least `extent`, it keeps every tile where compositing visits a
/// pixel; being the GPU's, both backends bin a Gaussian to the same tiles (up to the rounding
/// of `f32` transcendentals on the GPU).
pub(crate) fn binning_extent<F: Float>(
    cov: [F; 3],
    det: F,
    lmax: F,
    opacity: F,
    extent: [F; 2],
) -> [F; 2] {
    let f = F::from_f64;
    let skip_below = F::from_f32(ALPHA_MIN).ln() - opacity.ln() - f(1e-3);
    let gpu = if skip_below < F::ZERO {
        let kappa = lmax * lmax / det;
        let slack = f(64.0 * 1.1920929e-7) * kappa;
        if slack < f(0.25) && kappa.is_finite() {
            let grow = f(1.0 + 4e-3) + slack;
            let r2 = f(-2.0) * skip_below;
            [
                (r2 * cov[0]).sqrt() * grow + f(4e-3),
                (r2 * cov[2]).sqrt() * grow + f(4e-3),
            ]
        } else {
            [f(f64::INFINITY); 2]
        }
    } else {
        [-F::ONE; 2]
    };
    // `max` keeps `extent` where the other is NaN (it cannot be: all inputs are finite).
    [extent[0].max(gpu[0]), extent[1].max(gpu[1])]
}

/// What compositing needs of a visible Gaussian (gathered per tile).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct RasterParams<F> {
    /// Pixel coordinates of the projected mean.
    pub mean: [F; 2],
    /// Inverse 2D covariance `(A, B, C)` for `[[A, B], [B, C]]`.
    pub conic: [F; 3],
    /// `sigmoid(logit)`.
    pub opacity: F,
    /// Half-extents of the pixels where alpha can pass (see [`footprint`]).
    pub extent: [F; 2],
    /// Camera-space `z` of the mean.
    pub depth: F,
    /// rgb clamped at 0.
    pub color: [F; 3],
}

/// A Gaussian as gathered into a tile's list.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TileEntry<F> {
    pub mean: [F; 2],
    pub conic: [F; 3],
    pub opacity: F,
    /// See [`footprint`].
    pub extent: [F; 2],
    pub depth: F,
    pub color: [F; 3],
}

impl<F: Float> TileEntry<F> {
    /// From the projected parameters.
    #[inline]
    pub fn new(r: &RasterParams<F>) -> Self {
        Self {
            mean: r.mean,
            conic: r.conic,
            opacity: r.opacity,
            extent: r.extent,
            depth: r.depth,
            color: r.color,
        }
    }

    /// The pixels `[x0, x1) x [y0, y1)` of the window `[xb, xe) x [yb, ye)` inside the
    /// footprint (empty ranges when none).
    #[inline]
    pub fn window(&self, xb: usize, xe: usize, yb: usize, ye: usize) -> [usize; 4] {
        let clip = |lo: F, hi: F, b: usize, e: usize| -> (usize, usize) {
            let (bf, ef) = (F::from_f64(b as f64), F::from_f64(e as f64));
            // `!(lo < ef)` also catches NaN.
            if !(lo < ef) || !(hi >= bf) || hi < lo {
                return (b, b);
            }
            let lo = lo.ceil().max(bf).to_f64() as usize;
            // hi >= b here, and at most e - 1 after the clamp (it may be +inf before).
            let hi = hi.floor().min(ef - F::ONE).to_f64() as usize + 1;
            (lo, hi.max(lo))
        };
        let (x0, x1) = clip(
            self.mean[0] - self.extent[0],
            self.mean[0] + self.extent[0],
            xb,
            xe,
        );
        let (y0, y1) = clip(
            self.mean[1] - self.extent[1],
            self.mean[1] + self.extent[1],
            yb,
            ye,
        );
        [x0, x1, y0, y1]
    }
}

/// Lanes of the backward's fixed-order partial sums (pixel `j` of a row segment goes to lane
/// `j % LANES`).
pub(crate) const LANES: usize = 4;

/// Pixels per row segment: windows are widened to multiples of this within the 16-pixel tile
/// row (the extra pixels lie outside the footprint, where the alpha test fails, or outside the
/// image, where the scratch is inert: they change no bit of any result). 8 = one AVX2 vector
/// of `f32` (two NEON or SSE2 ones): with segments of 4, every other one ran in the scalar
/// remainder of the vectorised loops. A multiple of [`LANES`].
pub(crate) const SEGMENT: usize = 8;
const _: () = assert!(
    SEGMENT.is_multiple_of(LANES) && (crate::render::TILE_SIZE as usize).is_multiple_of(SEGMENT)
);

/// `[x0, x1)` widened to multiples of [`SEGMENT`] measured from the tile's first column `xb`.
#[inline]
pub(crate) fn lane_aligned(x0: usize, x1: usize, xb: usize) -> (usize, usize) {
    if x0 >= x1 {
        return (x0, x0);
    }
    let lo = xb + ((x0 - xb) / SEGMENT) * SEGMENT;
    let hi = xb + (x1 - xb).div_ceil(SEGMENT) * SEGMENT;
    (lo, hi)
}

/// Scalar constants of the rule in the working type.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rule<F> {
    pub alpha_max: F,
    pub alpha_min: F,
    pub t_min: F,
    pub t_touch: F,
    pub half: F,
}

impl<F: Float> Rule<F> {
    pub fn new() -> Self {
        Self {
            alpha_max: F::from_f32(ALPHA_MAX),
            alpha_min: F::from_f32(ALPHA_MIN),
            t_min: F::from_f32(TRANSMITTANCE_MIN),
            t_touch: F::from_f32(TOUCHED_TRANSMITTANCE),
            half: F::from_f64(0.5),
        }
    }
}

/// A splat at a pixel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SplatAt<F> {
    /// `G = exp(power)`.
    pub g: F,
    /// `min(0.99, o G)`.
    pub alpha: F,
    /// `o G < 0.99`: alpha depends on the parameters (it is constant where clamped).
    pub unclamped: bool,
    /// The splat passes the rule's tests here: `power <= 0` (a positive exponent is impossible
    /// for a positive definite conic but may appear by rounding; 3DGS skips it, and so do we and
    /// the GPU backend) and `alpha >= 1/255`.
    pub passes: bool,
}

/// Entry `e` at offset `(dx, dy)` = mean - pixel, with the row constant `cyy = C dy dy`.
/// Branch-free (selects only), so the row loops that call it vectorise.
#[inline(always)]
pub(crate) fn splat_at<F: Float>(
    rule: &Rule<F>,
    e: &TileEntry<F>,
    dx: F,
    dy: F,
    cyy: F,
) -> SplatAt<F> {
    let power = -rule.half * (e.conic[0] * dx * dx + cyy) - e.conic[1] * dx * dy;
    let g = power.exp_splat();
    let og = e.opacity * g;
    let unclamped = og < rule.alpha_max;
    let alpha = if unclamped { og } else { rule.alpha_max };
    let passes = !(power > F::ZERO) & !(alpha < rule.alpha_min);
    SplatAt {
        g,
        alpha,
        unclamped,
        passes,
    }
}

/// The rule at one pixel centre `(px, py)` in plain form: `None` when the splat is skipped
/// there, else `(alpha, clamped)`. The tests' reference compositing and structure checks.
#[cfg(test)]
pub(crate) fn eval<F: Float>(rule: &Rule<F>, e: &TileEntry<F>, px: F, py: F) -> Option<(F, bool)> {
    let dx = e.mean[0] - px;
    let dy = e.mean[1] - py;
    let s = splat_at(rule, e, dx, dy, e.conic[2] * dy * dy);
    s.passes.then_some((s.alpha, !s.unclamped))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pixel where `eval` passes lies in the footprint window, for well- and
    /// ill-conditioned conics alike (`f32`, the production type): probed uniformly over a box
    /// around the threshold ellipse and densely near its boundary.
    #[test]
    fn footprint_contains_every_pixel_that_passes() {
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut uniform = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let rule = Rule::<f32>::new();
        let (mut passing, mut bounded) = (0usize, 0usize);
        for case in 0..600 {
            // Covariance eigenvalues 0.3 .. 30 and up to 10^6 times that, at a random angle.
            let l1 = 0.3 + 30.0 * uniform();
            let l2 = l1 * 10f64.powf(6.0 * uniform());
            let th = std::f64::consts::PI * uniform();
            let (c, s) = (th.cos(), th.sin());
            let a = c * c * l1 + s * s * l2;
            let b = c * s * (l1 - l2);
            let cc = s * s * l1 + c * c * l2;
            let det = a * cc - b * b;
            let conic = [(cc / det) as f32, (-b / det) as f32, (a / det) as f32];
            let opacity = (0.004 + 0.996 * uniform()) as f32;
            let extent = footprint(conic, opacity);
            let centre = 1e5;
            let mean = [
                (centre + 10.0 * uniform()) as f32,
                (centre + 10.0 * uniform()) as f32,
            ];
            let e = TileEntry {
                mean,
                conic,
                opacity,
                extent,
                depth: 1.0,
                color: [1.0; 3],
            };
            let big = 200_000;
            let [x0, x1, y0, y1] = e.window(0, big, 0, big);
            if x1 - x0 < big {
                bounded += 1;
            }
            // Exact threshold ellipse: d^T Q d = r2, with half-extents sqrt(r2 a), sqrt(r2 cc).
            let r2 = 2.0 * (255.0 * f64::from(opacity)).ln();
            if r2 <= 0.0 {
                continue;
            }
            let (hx, hy) = ((r2 * a).sqrt(), (r2 * cc).sqrt());
            let mut probe = |px: f64, py: f64| {
                let (px, py) = (px.round(), py.round());
                if eval(&rule, &e, px as f32, py as f32).is_some() {
                    passing += 1;
                    let (px, py) = (px as usize, py as usize);
                    assert!(
                        (x0..x1).contains(&px) && (y0..y1).contains(&py),
                        "case {case}: pixel ({px}, {py}) passes outside {:?}",
                        [x0, x1, y0, y1]
                    );
                }
            };
            let (mx, my) = (f64::from(mean[0]), f64::from(mean[1]));
            for _ in 0..400 {
                probe(
                    mx + hx * (2.2 * uniform() - 1.1),
                    my + hy * (2.2 * uniform() - 1.1),
                );
            }
            // Near the boundary: d = rho R(th) (sqrt(r2 l1) cos phi, sqrt(r2 l2) sin phi).
            for _ in 0..400 {
                let phi = std::f64::consts::TAU * uniform();
                let rho = 0.97 + 0.06 * uniform();
                let (u, v) = ((r2 * l1).sqrt() * phi.cos(), (r2 * l2).sqrt() * phi.sin());
                probe(mx + rho * (c * u - s * v), my + rho * (s * u + c * v));
            }
        }
        assert!(passing > 50_000, "only {passing} passing pixels probed");
        assert!(bounded > 300, "only {bounded} footprints bounded");
    }
}
