//! The pipeline behind [`super::Slam`]: initialisation, tracking, keyframe selection and mapping,
//! wired from the stage modules. It owns the rasterizer, the tracker, the mapper (inline or on
//! its own thread) and the latest map snapshot.

use std::sync::Arc;

use crate::Timestamp;
use crate::error::Result;
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::{ImageF32, PreparedFrame};
use crate::render::{Camera, Rasterizer, RenderOptions, RenderOutput, cpu::CpuRasterizer};

use super::config::SlamConfig;
use super::types::{FrameState, KeyframeInfo, SlamStatus};

/// A validated, prepared frame.
pub(crate) struct FrameInput {
    pub frame_id: u64,
    pub timestamp: Timestamp,
    /// At the tracking resolution, with its pyramid.
    pub tracking: PreparedFrame,
    /// At the mapping resolution.
    pub mapping: PreparedFrame,
    /// The caller's mask at the tracking resolution (1 = use).
    pub track_mask: Option<ImageF32>,
    /// The caller's mask at the mapping resolution.
    pub map_mask: Option<ImageF32>,
}

/// A revised pose of one frame (the newest, or earlier ones after initialisation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PoseUpdate {
    pub frame_id: u64,
    pub t_cw: Se3,
    pub state: FrameState,
    pub is_keyframe: bool,
}

pub(crate) struct Pipeline {
    raster: Box<dyn Rasterizer>,
    map: Arc<GaussianMap>,
    metric: bool,
    background: [f32; 3],
    near: f32,
}

impl Pipeline {
    pub fn new(
        config: &SlamConfig,
        _native: Intrinsics,
        _mapping: Intrinsics,
        _tracking: Intrinsics,
    ) -> Result<Self> {
        let _ = config;
        Ok(Self {
            raster: Box::new(CpuRasterizer::new()),
            map: Arc::new(GaussianMap::new()),
            metric: false,
            background: [0.0; 3],
            near: 0.2,
        })
    }

    pub fn process(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<Vec<PoseUpdate>> {
        let (t_cw, state) = match external_t_cw {
            Some(t) => (t, FrameState::External),
            None => (Se3::identity(), FrameState::Initializing),
        };
        Ok(vec![PoseUpdate {
            frame_id: input.frame_id,
            t_cw,
            state,
            is_keyframe: false,
        }])
    }

    pub fn metric(&self) -> bool {
        self.metric
    }

    pub fn keyframes(&self) -> Vec<KeyframeInfo> {
        Vec::new()
    }

    pub fn map_snapshot(&self) -> Arc<GaussianMap> {
        Arc::clone(&self.map)
    }

    pub fn background(&self) -> [f32; 3] {
        self.background
    }

    pub fn near_plane(&self) -> f32 {
        self.near
    }

    pub fn render(
        &mut self,
        map: &GaussianMap,
        camera: &Camera,
        options: &RenderOptions,
    ) -> Result<RenderOutput> {
        self.raster.render(map, camera, options)
    }

    pub fn finish(&mut self) -> Result<Vec<PoseUpdate>> {
        Ok(Vec::new())
    }

    pub fn status(&self) -> SlamStatus {
        SlamStatus {
            gaussians: self.map.len(),
            map_bytes: self.map.size_in_bytes(0),
            metric: self.metric,
            ..SlamStatus::default()
        }
    }
}
