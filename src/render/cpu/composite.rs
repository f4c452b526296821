//! The per-pixel compositing rule, in one place: the forward, the backward and the tests'
//! structure checks all evaluate a Gaussian at a pixel through [`eval`], so their decisions
//! (skip, clamp, stop) cannot drift apart.

use super::float::Float;
use super::projection::RasterParams;
use crate::render::{ALPHA_MAX, ALPHA_MIN, TOUCHED_TRANSMITTANCE, TRANSMITTANCE_MIN};

/// Exponents this far below [`RasterParams::log_thresh`] are skipped without evaluating `exp`.
/// The margin dwarfs the rounding of `o exp(p)` (a few ulp), so the shortcut only skips what the
/// exact test `alpha < 1/255` would skip too: results are unchanged, bit for bit.
const SHORTCUT_MARGIN: f64 = 1e-3;

/// A Gaussian as gathered into a tile's list.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TileEntry<F> {
    pub mean: [F; 2],
    pub conic: [F; 3],
    pub opacity: F,
    /// `log_thresh - SHORTCUT_MARGIN`.
    pub skip_below: F,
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
            skip_below: r.log_thresh - F::from_f64(SHORTCUT_MARGIN),
            depth: r.depth,
            color: r.color,
        }
    }
}

/// A Gaussian that passes the alpha threshold at a pixel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hit<F> {
    /// `min(0.99, o G)`.
    pub alpha: F,
    /// `G = exp(power)`.
    pub g: F,
    /// `mean - pixel`.
    pub dx: F,
    pub dy: F,
    /// Whether `o G >= 0.99` (alpha is then constant in every parameter).
    pub clamped: bool,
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

/// Evaluates entry `e` at pixel centre `(px, py)`; `None` when it is skipped there.
#[inline(always)]
pub(crate) fn eval<F: Float>(rule: &Rule<F>, e: &TileEntry<F>, px: F, py: F) -> Option<Hit<F>> {
    let dx = e.mean[0] - px;
    let dy = e.mean[1] - py;
    let power = -rule.half * (e.conic[0] * dx * dx + e.conic[2] * dy * dy) - e.conic[1] * dx * dy;
    // `power > 0` is impossible for a positive definite conic but may appear by rounding; 3DGS
    // skips it, and so do we (and the GPU backend), so the decision is shared.
    if power > F::ZERO || power < e.skip_below {
        return None;
    }
    let g = power.exp();
    let og = e.opacity * g;
    let clamped = og >= rule.alpha_max;
    let alpha = if clamped { rule.alpha_max } else { og };
    if alpha < rule.alpha_min {
        return None;
    }
    Some(Hit {
        alpha,
        g,
        dx,
        dy,
        clamped,
    })
}
