//! The persistent feature-track store of the geometric source: which features are alive in the
//! last frame seen, under which ids, and that frame's pyramid.
//!
//! One step of the store is `ensure_at(a)` (reuse the cached frame when it is `a`, else start
//! afresh on `a`), `track_to(b)` (pyramidal KLT with the forward-backward check, tentatively), and
//! `commit(b, survivors)` (the tracks the caller kept move to `b`, lost ones are dropped for good,
//! and new corners fill the cells where tracks have become sparse). Ids are never reused, so an id
//! seen in two pairs is the same scene point, which lets mapping triangulate a track over many
//! views with map-scale poses.
//!
//! Prediction: a track that moved by `d` pixels in its last step is searched for at `p + d` first
//! (constant image velocity, which is what carries KLT through the large flow near the border of
//! forward-moving frames); a track that fails from the prediction is retried from `p`.

use nalgebra::Vector2;

use crate::error::Result;
use crate::imgproc::ImageF32;
use crate::imgproc::corners::{CornerConfig, detect_corners};
use crate::imgproc::klt::{KltConfig, TrackStatus, track_features};
use crate::imgproc::pyramid::Pyramid;

/// A live feature track, positioned in the store's current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveTrack {
    /// Persistent id (unique over the store's lifetime).
    pub id: u64,
    /// Pixel position in the current frame.
    pub position: Vector2<f32>,
    /// Frames in which the track has been observed (1 when just detected).
    pub observations: u32,
    /// Image displacement of its last step (`None` for a new track).
    pub last_flow: Option<Vector2<f32>>,
}

/// A track followed from the current frame into the next one (not yet committed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackMatch {
    /// Index into [`TrackStore::tracks`].
    pub index: usize,
    /// The track's id.
    pub id: u64,
    /// Position in the current frame (a).
    pub from: Vector2<f32>,
    /// Position in the next frame (b).
    pub to: Vector2<f32>,
}

/// The store: tracks alive in the current frame, and the pyramids of the current frame and of the
/// frame being tracked into (kept to rebuild without allocating).
#[derive(Debug, Clone, Default)]
pub struct TrackStore {
    current: Option<(u64, Pyramid)>,
    next: Option<Pyramid>,
    tracks: Vec<ActiveTrack>,
    next_id: u64,
}

impl TrackStore {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Id of the frame the tracks are positioned in, if any.
    pub fn frame_id(&self) -> Option<u64> {
        self.current.as_ref().map(|(id, _)| *id)
    }

    /// The live tracks, in the current frame.
    pub fn tracks(&self) -> &[ActiveTrack] {
        &self.tracks
    }

    /// Makes `grey` (frame `id`) the current frame: kept as is when the store is already at `id`
    /// with an image of that size, otherwise the old tracks are dropped and fresh corners are
    /// detected. Returns true when the cached frame was reused.
    pub fn ensure_at(
        &mut self,
        id: u64,
        grey: &ImageF32,
        levels: usize,
        corners: &CornerConfig,
    ) -> Result<bool> {
        if let Some((cur, pyr)) = &self.current
            && *cur == id
            && pyr
                .level(0)
                .is_some_and(|l| l.width() == grey.width() && l.height() == grey.height())
        {
            return Ok(true);
        }
        if self.current.is_some() {
            tracing::debug!(
                frame = id,
                cached = self.frame_id(),
                "pointmap tracks: frame a is not the last frame seen; restarting the tracks"
            );
        }
        let mut pyr = match self.current.take() {
            Some((_, p)) => p,
            None => self
                .next
                .take()
                .map_or_else(|| Pyramid::new(grey, levels), Ok)?,
        };
        pyr.rebuild(grey, levels)?;
        self.current = Some((id, pyr));
        self.tracks.clear();
        self.replenish(grey, corners)?;
        Ok(false)
    }

    /// Tracks every live track into `grey` (the next frame) with KLT; returns those that passed
    /// every check. Nothing changes until [`TrackStore::commit`]. Errors when there is no current
    /// frame or the images do not fit KLT (size, channels).
    pub fn track_to(
        &mut self,
        grey: &ImageF32,
        levels: usize,
        klt: &KltConfig,
    ) -> Result<Vec<TrackMatch>> {
        let Some((_, prev)) = &self.current else {
            return Err(crate::Error::InvalidState(
                "pointmap tracks: track_to before ensure_at".into(),
            ));
        };
        let next = match self.next.as_mut() {
            Some(p) => {
                p.rebuild(grey, levels)?;
                p
            }
            None => self.next.insert(Pyramid::new(grey, levels)?),
        };
        let points: Vec<Vector2<f32>> = self.tracks.iter().map(|t| t.position).collect();
        let guesses: Vec<Vector2<f32>> = self
            .tracks
            .iter()
            .map(|t| t.position + t.last_flow.unwrap_or_else(Vector2::zeros))
            .collect();
        let mut result = track_features(prev, next, &points, Some(&guesses), klt)?;
        // Retry from zero motion the predicted tracks that failed (the prediction may be wrong
        // after a change of stride or speed).
        let retry: Vec<usize> = (0..points.len())
            .filter(|&i| {
                result[i].status != TrackStatus::Tracked && self.tracks[i].last_flow.is_some()
            })
            .collect();
        if !retry.is_empty() {
            let pts: Vec<Vector2<f32>> = retry.iter().map(|&i| points[i]).collect();
            let again = track_features(prev, next, &pts, None, klt)?;
            for (&i, t) in retry.iter().zip(again) {
                result[i] = t;
            }
        }
        Ok(result
            .iter()
            .enumerate()
            .filter(|(_, t)| t.status == TrackStatus::Tracked)
            .map(|(i, t)| TrackMatch {
                index: i,
                id: self.tracks[i].id,
                from: points[i],
                to: t.position,
            })
            .collect())
    }

    /// Moves the store to the frame last passed to [`TrackStore::track_to`] (`grey`, id `id`):
    /// the `kept` matches survive with their new positions, every other track is dropped, and new
    /// corners fill the sparse cells. Errors when `track_to` was not called first.
    pub fn commit(
        &mut self,
        id: u64,
        grey: &ImageF32,
        kept: &[TrackMatch],
        corners: &CornerConfig,
    ) -> Result<()> {
        let Some(next) = self.next.take() else {
            return Err(crate::Error::InvalidState(
                "pointmap tracks: commit before track_to".into(),
            ));
        };
        let mut survivors = Vec::with_capacity(kept.len());
        for m in kept {
            if let Some(t) = self.tracks.get(m.index).filter(|t| t.id == m.id) {
                survivors.push(ActiveTrack {
                    id: t.id,
                    position: m.to,
                    observations: t.observations.saturating_add(1),
                    last_flow: Some(m.to - m.from),
                });
            }
        }
        self.tracks = survivors;
        self.next = self.current.take().map(|(_, p)| p);
        self.current = Some((id, next));
        self.replenish(grey, corners)
    }

    /// Detects corners in `grey` (the current frame) away from the live tracks and adds them as
    /// new tracks.
    fn replenish(&mut self, grey: &ImageF32, corners: &CornerConfig) -> Result<()> {
        let existing: Vec<Vector2<f32>> = self.tracks.iter().map(|t| t.position).collect();
        let found = detect_corners(grey, corners, &existing)?;
        for c in found {
            self.tracks.push(ActiveTrack {
                id: self.next_id,
                position: c.position,
                observations: 1,
                last_flow: None,
            });
            self.next_id += 1;
        }
        Ok(())
    }
}
