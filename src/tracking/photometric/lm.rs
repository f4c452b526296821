//! The Levenberg-Marquardt level solver of [`super::Solver::LevenbergMarquardt`] (parent module
//! docs, "Solvers"): iteratively reweighted Gauss-Newton on the 6-DoF pose with the rasterizer's
//! normal equations, the exposure refitted in closed form (or held) at every evaluated pose.

use std::time::Instant;

use nalgebra::Matrix6;

use super::{
    ExposureMode, LevelData, PhotometricConfig, SolverOutcome, huber_weight, past, step_small,
};
use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::GaussianMap;
use crate::geometry::Se3;
use crate::render::{GradientRequest, OutputGradients, OutputWeights, Rasterizer};

/// Renders at `t_cw`, fits the exposure when configured, returns `(cost, exposure)`.
fn lm_evaluate(
    data: &mut LevelData<'_>,
    map: &GaussianMap,
    raster: &mut dyn Rasterizer,
    config: &PhotometricConfig,
    t_cw: &Se3,
    exposure: Exposure,
) -> Result<(f64, Exposure)> {
    data.render(raster, map, t_cw, &config.render)?;
    let exposure = match config.lm.exposure {
        ExposureMode::Fixed => Exposure::IDENTITY,
        ExposureMode::ClosedForm => data
            .fit_exposure(config.lm.huber_delta, exposure.log_gain, exposure.bias)
            .unwrap_or(exposure),
    };
    Ok((data.cost(exposure.log_gain, exposure.bias), exposure))
}

/// Levenberg-Marquardt on one level (module docs); `t_cw` and `exposure` are updated in place.
pub(super) fn lm_level(
    data: &mut LevelData<'_>,
    map: &GaussianMap,
    raster: &mut dyn Rasterizer,
    config: &PhotometricConfig,
    t_cw: &mut Se3,
    exposure: &mut Exposure,
    deadline: Option<Instant>,
) -> Result<SolverOutcome> {
    let c = &config.lm;
    let (mut cost, e) = lm_evaluate(data, map, raster, config, t_cw, *exposure)?;
    *exposure = e;
    let initial_cost = cost;
    let mut lambda = c.initial_lambda;
    let mut iterations = 0;
    let mut converged = false;
    let mut budget_exhausted = false;
    'outer: while iterations < c.max_iterations {
        if past(deadline) {
            budget_exhausted = true;
            break;
        }
        iterations += 1;
        // The latest forward is at `t_cw` (either the first evaluation or the accepted candidate).
        let s = exposure.log_gain.exp() as f32;
        let b = exposure.bias as f32;
        let m = data.mask.data();
        let o = data.out.opacity.data();
        for ch in 0..3 {
            let img = data.out.color.plane(ch);
            let obs = data.observed.plane(ch);
            let (gc, wc) = (
                data.upstream_color.plane_mut(ch),
                data.weights.plane_mut(ch),
            );
            for i in 0..m.len() {
                let res = s * img[i] + b - obs[i];
                let w = m[i] * o[i] * huber_weight(f64::from(res), c.huber_delta) as f32;
                wc[i] = w * s * s;
                gc[i] = w * s * res;
            }
        }
        let up = OutputGradients {
            color: Some(&data.upstream_color),
            ..Default::default()
        };
        let weights = OutputWeights {
            color: Some(&data.weights),
            ..Default::default()
        };
        raster.backward(
            &up,
            GradientRequest::PoseNormalEquations(weights),
            &mut data.grads,
        )?;
        let Some(h) = data.grads.pose_hessian else {
            return Err(Error::InvalidState(format!(
                "rasterizer '{}' returned no pose normal equations",
                raster.name()
            )));
        };
        let g = data.grads.pose;
        if h.trace() <= 0.0 || !g.iter().all(|v| v.is_finite()) {
            tracing::debug!("photometric LM: no information at this level");
            break;
        }
        let diag = Matrix6::from_diagonal(&h.diagonal().map(|d| d.max(1e-12 * h.trace())));
        let mut rejections = 0;
        loop {
            let Some(step) = (h + diag * lambda).cholesky().map(|ch| -ch.solve(&g)) else {
                lambda *= 10.0;
                rejections += 1;
                if rejections > c.max_rejections {
                    break 'outer;
                }
                continue;
            };
            let candidate = t_cw.left_update(&step);
            let (new_cost, new_exposure) =
                lm_evaluate(data, map, raster, config, &candidate, *exposure)?;
            if new_cost < cost {
                *t_cw = candidate;
                *exposure = new_exposure;
                cost = new_cost;
                lambda = (lambda / 3.0).max(1e-9);
                if step_small(&step, c.convergence_rho, c.convergence_theta) {
                    converged = true;
                    break 'outer;
                }
                break;
            }
            lambda *= 4.0;
            rejections += 1;
            if rejections > c.max_rejections
                || step_small(&step, c.convergence_rho, c.convergence_theta)
            {
                // No descent even for tiny steps: at a minimum of the true cost (or stuck).
                converged = step_small(&step, c.convergence_rho, c.convergence_theta);
                // The latest forward is the rejected candidate's; the caller re-renders.
                break 'outer;
            }
        }
    }
    Ok(SolverOutcome {
        iterations,
        initial_cost,
        final_cost: cost,
        converged,
        budget_exhausted,
    })
}
