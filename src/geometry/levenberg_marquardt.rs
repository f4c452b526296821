//! A small Levenberg-Marquardt driver for pose-like problems of fixed dimension.
//!
//! The caller supplies the true cost, the Gauss-Newton normal equations `(J^T J, J^T r)` at a
//! state, and how a step moves the state (a left SE(3) update, a step on a manifold of
//! relative poses, ...). Damping is Marquardt's: `H + lambda diag(H)`, so it is invariant to the
//! scaling of each tangent coordinate. A step is taken only if the true cost drops; lambda shrinks
//! 10x after a success and grows 10x after a failure or a singular system.

use nalgebra::{SMatrix, SVector};

/// Settings of [`minimise`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmSettings {
    /// Maximum number of iterations (normal-equation evaluations).
    pub iterations: usize,
    /// Initial damping.
    pub initial_lambda: f64,
    /// Stop once a step's norm falls below this.
    pub min_step_norm: f64,
}

/// Minimises `cost` from `state`; returns the best state found (never worse than the start).
///
/// `normal_equations(state)` returns `(J^T J, J^T r)` of the residuals whose squared sum is `cost`;
/// `apply(state, step)` applies a tangent step. A non-finite cost at a candidate rejects it.
pub fn minimise<S: Clone, const D: usize>(
    mut state: S,
    settings: &LmSettings,
    cost: impl Fn(&S) -> f64,
    normal_equations: impl Fn(&S) -> (SMatrix<f64, D, D>, SVector<f64, D>),
    apply: impl Fn(&S, &SVector<f64, D>) -> S,
) -> S {
    let mut current_cost = cost(&state);
    let mut lambda = settings.initial_lambda;
    for _ in 0..settings.iterations {
        let (h, g) = normal_equations(&state);
        let mut damped = h;
        for d in 0..D {
            damped[(d, d)] += lambda * h[(d, d)].max(1e-12);
        }
        let Some(chol) = damped.cholesky() else {
            lambda *= 10.0;
            continue;
        };
        let step = -chol.solve(&g);
        let candidate = apply(&state, &step);
        let candidate_cost = cost(&candidate);
        if candidate_cost < current_cost {
            state = candidate;
            current_cost = candidate_cost;
            lambda = (lambda * 0.1).max(1e-12);
        } else {
            lambda *= 10.0;
        }
        if step.norm() < settings.min_step_norm {
            break;
        }
    }
    state
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2, Vector2};

    /// Rosenbrock as least squares: r = (10 (y - x^2), 1 - x); minimum at (1, 1).
    #[test]
    fn solves_rosenbrock_and_never_gets_worse() {
        let residual = |p: &Vector2<f64>| Vector2::new(10.0 * (p.y - p.x * p.x), 1.0 - p.x);
        let jacobian = |p: &Vector2<f64>| Matrix2::new(-20.0 * p.x, 10.0, -1.0, 0.0);
        let cost = |p: &Vector2<f64>| residual(p).norm_squared();
        let settings = LmSettings {
            iterations: 200,
            initial_lambda: 1e-3,
            min_step_norm: 1e-14,
        };
        let start = Vector2::new(-1.2, 1.0);
        let end = minimise(
            start,
            &settings,
            cost,
            |p| {
                let j = jacobian(p);
                (j.transpose() * j, j.transpose() * residual(p))
            },
            |p, s| p + s,
        );
        assert!((end - Vector2::new(1.0, 1.0)).norm() < 1e-8, "{end}");
        // A cost that is infinite everywhere but the start: the start comes back unchanged.
        let stuck = minimise(
            start,
            &settings,
            |p: &Vector2<f64>| if *p == start { 1.0 } else { f64::INFINITY },
            |p| {
                let j = jacobian(p);
                (j.transpose() * j, j.transpose() * residual(p))
            },
            |p, s| p + s,
        );
        assert_eq!(stuck, start);
    }
}
