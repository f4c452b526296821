//! The tracker's [`PairScale`] for the system: [`MapPairScale`] hands the tracker the mapping
//! layer's per-pair scale estimator ([`crate::mapping::scale`]: `fit`, `chained` or `fixed`,
//! [`PointmapScaleMode`]). The estimator lives with the map because scale belongs to the map;
//! the trait lives with the tracker because the tracker only asks for a scale. This adapter is
//! the one place the two meet, so neither layer imports the other.

use crate::error::Result;
use crate::mapping::scale::PairScaleEstimator;
use crate::pointmap::PairPointmap;
use crate::render::RenderOutput;
use crate::tracking::PairScale;

pub use crate::mapping::scale::{PairScaleReport, PointmapScaleMode};

/// The [`PairScale`] of the system: the mapping layer's estimator in one mode.
#[derive(Debug, Clone)]
pub struct MapPairScale {
    estimator: PairScaleEstimator,
}

impl MapPairScale {
    /// A provider in `mode`; `seed` seeds the chained mapper's pair sampling.
    ///
    /// # Errors
    /// Invalid estimator settings (none with the built-in values).
    pub fn new(mode: PointmapScaleMode, seed: u64) -> Result<Self> {
        Ok(Self {
            estimator: PairScaleEstimator::new(mode, seed)?,
        })
    }

    /// The mode.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn mode(&self) -> PointmapScaleMode {
        self.estimator.mode()
    }

    /// The last pair's estimate, `None` before the first pair.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn last(&self) -> Option<&PairScaleReport> {
        self.estimator.last()
    }

    /// The map's lengths were multiplied by `factor` ([`PairScaleEstimator::change_gauge`]).
    pub fn change_gauge(&mut self, factor: f64) {
        self.estimator.change_gauge(factor);
    }

    /// Breaks the chain: the next pair does not follow the previous one (the tracker was
    /// re-seeded, restored or placed).
    pub fn reset(&mut self) {
        self.estimator.reset();
    }
}

impl PairScale for MapPairScale {
    fn needs_render(&self) -> bool {
        self.estimator.needs_render()
    }

    fn scale_for(
        &mut self,
        pair: &PairPointmap,
        render_a: Option<&RenderOutput>,
    ) -> Result<Option<f64>> {
        self.estimator.scale_for(pair, render_a)
    }
}
