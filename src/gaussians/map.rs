//! The Gaussian map: structure-of-arrays storage of N 3D Gaussians.
//!
//! Parameters are stored in their *optimised* (unconstrained) form, as 3DGS does:
//! - `means`: world position (scene units, see `SceneScale`);
//! - `rotations`: quaternion, Hamilton, (w, x, y, z); normalised when used, not when stored;
//! - `log_scales`: natural log of the three standard deviations (scene units);
//! - `opacity_logits`: `opacity = sigmoid(logit)`;
//! - `colors`: linear RGB in [0, 1] (not the SH DC coefficient; no spherical harmonics, as the
//!   paper). The forward pass clamps rgb >= 0 as 3DGS does. Learning rates quoted for the DC
//!   coefficient `f_dc` scale by 0.2821 (rgb = 0.2821 f_dc + 0.5).
//!
//! Bookkeeping the mapper needs: the keyframe that created each Gaussian and how many keyframes
//! observe it.

/// One Gaussian, in the map's storage parameterisation (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian {
    /// World position.
    pub mean: [f32; 3],
    /// Quaternion (w, x, y, z), not necessarily normalised.
    pub rotation_wxyz: [f32; 4],
    /// Log standard deviations.
    pub log_scale: [f32; 3],
    /// Opacity logit.
    pub opacity_logit: f32,
    /// Linear RGB.
    pub color: [f32; 3],
}

/// Structure-of-arrays Gaussian storage. All vectors have the same length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianMap {
    /// World positions.
    pub means: Vec<[f32; 3]>,
    /// Quaternions (w, x, y, z).
    pub rotations: Vec<[f32; 4]>,
    /// Log standard deviations.
    pub log_scales: Vec<[f32; 3]>,
    /// Opacity logits.
    pub opacity_logits: Vec<f32>,
    /// Linear RGB.
    pub colors: Vec<[f32; 3]>,
    /// Id of the keyframe that created each Gaussian.
    pub created_by_keyframe: Vec<u32>,
    /// Number of keyframes that observe each Gaussian (maintained by the mapper).
    pub observation_count: Vec<u32>,
}

impl GaussianMap {
    /// An empty map.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// Whether the map holds no Gaussian.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// The i-th Gaussian's parameters.
    pub fn get(&self, i: usize) -> Option<Gaussian> {
        Some(Gaussian {
            mean: *self.means.get(i)?,
            rotation_wxyz: *self.rotations.get(i)?,
            log_scale: *self.log_scales.get(i)?,
            opacity_logit: *self.opacity_logits.get(i)?,
            color: *self.colors.get(i)?,
        })
    }
}
