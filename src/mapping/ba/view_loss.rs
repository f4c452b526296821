//! One view's share of a bundle-adjustment iteration (parent module docs, "Loss"): the masked
//! L1 of its render at its exposure plus the sky term, with the upstream gradients for the
//! rasterizer's backward, and the accumulation of that backward's per-Gaussian gradients.

use super::{BaView, LocalBundleAdjuster, ViewState};
use crate::error::{Error, Result};

impl LocalBundleAdjuster {
    /// The masked L1 (and sky term) of the latest render of `view` at `state`'s exposure; writes
    /// the upstream gradients and returns `(loss, dL/da, dL/db)`.
    pub(super) fn view_loss(
        &mut self,
        view: &BaView<'_>,
        state: &ViewState,
    ) -> Result<(f64, f64, f64)> {
        let s = &mut self.scratch;
        let (a, b) = (state.exposure.log_gain, state.exposure.bias);
        let gain = a.exp() as f32;
        let bf = b as f32;
        let obs = view.image;
        let npix = obs.width() * obs.height();
        let inv_n = 1.0 / (3 * npix) as f32;
        let thr = self.config.rgb_boundary_threshold;
        let w_sky = self.config.background.sky_opacity_weight / npix as f32;
        let (o0, o1, o2) = (obs.plane(0), obs.plane(1), obs.plane(2));
        let opacity = s.out.opacity.data();
        let (mut loss, mut ga, mut gb) = (0.0f64, 0.0f64, 0.0f64);
        let go = s.up_opacity.data_mut();
        let mask = s.loss_mask.data_mut();
        for p in 0..npix {
            let boundary = if o0[p] + o1[p] + o2[p] > thr {
                1.0
            } else {
                0.0
            };
            mask[p] = boundary * view.mask.map_or(1.0, |m| m.data()[p]);
            go[p] = match view.sky {
                Some(sky) => {
                    let g = w_sky * sky.data()[p];
                    loss += f64::from(g * opacity[p]);
                    g
                }
                None => 0.0,
            };
        }
        let mask = s.loss_mask.data();
        for c in 0..3 {
            let img = s.out.color.plane(c);
            let o = obs.plane(c);
            let gc = s.up_color.plane_mut(c);
            let (mut pl, mut pa, mut pb) = (0.0f32, 0.0f32, 0.0f32);
            for p in 0..npix {
                let m = mask[p];
                let r = gain * img[p] + bf - o[p];
                pl += m * r.abs();
                let d = inv_n * m * sign(r);
                gc[p] = d * gain;
                pa += d * gain * img[p];
                pb += d;
            }
            loss += f64::from(pl * inv_n);
            ga += f64::from(pa);
            gb += f64::from(pb);
        }
        Ok((loss, ga, gb))
    }

    /// Adds the latest backward's per-Gaussian gradients, radii and densification statistic.
    pub(super) fn accumulate(&mut self) -> Result<()> {
        self.accumulate_gradients()?;
        let s = &self.scratch;
        self.stats
            .accumulate(&s.grads.mean2d_ndc_norm, &s.out.radii)
    }

    /// Adds the latest backward's per-Gaussian gradients and radii (not the densification
    /// statistic: the final colour refinement never densifies).
    pub(super) fn accumulate_gradients(&mut self) -> Result<()> {
        let s = &mut self.scratch;
        let g = &s.grads;
        let parts: [&[f32]; 5] = [
            g.means.as_flattened(),
            g.rotations.as_flattened(),
            g.log_scales.as_flattened(),
            &g.opacity_logits,
            g.colors.as_flattened(),
        ];
        for (sum, part) in s.sums.iter_mut().zip(parts) {
            if sum.len() != part.len() {
                return Err(Error::size_mismatch(
                    "bundle adjustment gradient",
                    sum.len(),
                    part.len(),
                ));
            }
            for (a, b) in sum.iter_mut().zip(part) {
                *a += b;
            }
        }
        for (v, &r) in s.vis_radii.iter_mut().zip(&s.out.radii) {
            *v = (*v).max(r);
        }
        Ok(())
    }
}

/// The L1 subgradient: 0 at 0.
fn sign(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}
