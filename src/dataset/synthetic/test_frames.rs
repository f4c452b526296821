//! A synthetic sequence shared by the tests of one scene, with a fixed set of its frames each
//! rendered once however many tests (running in parallel) ask for them: a full-size render
//! costs seconds, and several tests check different properties of the same frames.

use std::sync::OnceLock;

use super::{SyntheticFrame, SyntheticStreet};

pub(super) struct RenderedFrames {
    seq: SyntheticStreet,
    indices: &'static [usize],
    cache: Vec<OnceLock<SyntheticFrame>>,
}

impl RenderedFrames {
    /// `seq` with `indices` the frames [`RenderedFrames::frame`] may be asked for.
    pub(super) fn new(seq: SyntheticStreet, indices: &'static [usize]) -> Self {
        Self {
            seq,
            indices,
            cache: indices.iter().map(|_| OnceLock::new()).collect(),
        }
    }

    pub(super) fn seq(&self) -> &SyntheticStreet {
        &self.seq
    }

    /// Frame `i`, rendered on first use. Panics for a frame not listed at construction.
    pub(super) fn frame(&self, i: usize) -> &SyntheticFrame {
        let slot = self
            .indices
            .iter()
            .position(|&r| r == i)
            .expect("frame listed in the shared set");
        self.cache[slot].get_or_init(|| self.seq.render(i).expect("render"))
    }
}
