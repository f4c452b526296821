//! Optimisers: Adam over the Gaussian map's parameter groups (dense or visible-only), Adam over
//! small vectors (pose twist and exposure), and 3DGS's log-linear learning-rate schedule.
//!
//! Typical mapping iteration:
//! ```text
//! adam.set_lr(ParamGroup::Means, schedule.lr(iteration));
//! adam.step(&mut map, &grads, &visible)?;          // visible: strictly increasing indices
//! // densify: map.extend_from_slice / BudgetGate::insert (n new)  -> adam.append(n)
//! // prune:   let keep = map.remove_indices(&idx)?  -> adam.retain(&keep)?
//! ```

pub mod adam;
pub mod gaussian_adam;
pub mod schedule;
pub mod small_adam;

pub use adam::AdamHyper;
#[cfg(test)]
pub(crate) use gaussian_adam::{AdamMode, GaussianLrs};
pub use gaussian_adam::{GaussianAdam, GaussianAdamConfig, GaussianGrads, visible_indices};
pub use schedule::ExponLr;
pub use small_adam::{PoseExposureAdam, SmallAdam, reference_pose_exposure_lrs};
