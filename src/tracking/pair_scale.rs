//! Where the scale of the pointmap prior comes from.
//!
//! In [`PriorMode::Pointmap`](super::PriorMode::Pointmap) (the paper's prior) the 3D points of the
//! PnP come from the pair's pointmap, whose lengths have an arbitrary scale per pair
//! (`crate::pointmap` module docs). Scale belongs to the map, so the tracker does not estimate it:
//! the owner of the map's scale supplies it per pair through [`PairScale`] (the system wires the
//! mapping layer's estimators to it: a robust per-pair fit against the map's rendered depth, or the
//! paper's chained scale mapper, eq. 9-10). [`FixedScale`] is a constant, for tests and for sources
//! whose scale is known.

use crate::error::Result;
use crate::pointmap::PairPointmap;
use crate::render::RenderOutput;

/// Map units per unit of a pair's points, supplied per pair (module docs).
pub trait PairScale {
    /// Whether [`PairScale::scale_for`] wants the map rendered at frame a's pose (the tracker
    /// renders it once and shares it with nothing else in this mode).
    fn needs_render(&self) -> bool;

    /// The scale for `pair` (frame a is the tracker's previous frame, frame b the new one);
    /// `render_a` is the map rendered at frame a's pose when [`PairScale::needs_render`] says so.
    /// `Ok(None)` means there is no trustworthy scale for this pair: the tracker then has no
    /// pointmap prior for the frame (it falls back as on a failed PnP). A returned value must be
    /// finite and positive; anything else is refused as an error by the tracker.
    ///
    /// # Errors
    /// The implementation's own (e.g. a render of the wrong size).
    fn scale_for(
        &mut self,
        pair: &PairPointmap,
        render_a: Option<&RenderOutput>,
    ) -> Result<Option<f64>>;
}

/// A constant scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedScale(pub f64);

impl PairScale for FixedScale {
    fn needs_render(&self) -> bool {
        false
    }

    fn scale_for(&mut self, _: &PairPointmap, _: Option<&RenderOutput>) -> Result<Option<f64>> {
        Ok(Some(self.0))
    }
}
