//! `SceneScale`: the map's unit of length and the one place every length-like constant comes from.
//!
//! Monocular SLAM has no metric scale. The map is therefore normalised at initialisation so that
//! the first keyframe's median depth is 1 map unit ([`SceneScale::monocular`]), or kept metric when
//! external poses give the scale ([`SceneScale::metric`]). Either way the scene scale records
//! `reference_depth`: the first keyframe's median depth *in map units* (1 when normalised, e.g.
//! 9.3 for a metric KITTI map).
//!
//! # Where the reference values come from and how they are carried over
//! The reference code (OpenGS-SLAM = MonoGS: the hyperparameters of its
//! `configs/mono/waymo/base_config.yaml` and its mapping's culling, splitting and pruning
//! thresholds) uses absolute numbers in whatever units DUSt3R's normalisation of the first
//! (identical) pair produced. DUSt3R normalises its pointmaps to a unit mean distance, so in that
//! scene the first frame's median depth is of order one: we take [`REFERENCE_MEDIAN_DEPTH`] = 1 as the
//! calibration point (an estimate; it is one constant to change if a measurement says otherwise).
//! Every length below is then `reference value x k` with `k = reference_depth /
//! REFERENCE_MEDIAN_DEPTH`; quantities that are not lengths (angles, opacities, pixel sizes,
//! log-scale steps, fractions of the live median depth) do not change with `k`.
//!
//! | accessor | reference | origin |
//! |---|---|---|
//! | [`scene_extent`](SceneScale::scene_extent), [`spatial_lr_scale`](SceneScale::spatial_lr_scale) | 6.0 | MonoGS fixes `cameras_extent` = 6.0 and uses it as `spatial_lr_scale` |
//! | [`position_lr_init`](SceneScale::position_lr_init) / [`_final`](SceneScale::position_lr_final) | 0.0016 / 1.6e-6 x 6.0 = 0.0096 / 9.6e-6 | `opt_params.position_lr_*` x `spatial_lr_scale` |
//! | [`densify_extents`](SceneScale::densify_extents) | extent 6.0 (x `gaussian_extent` 1.0) mapping, 180 (x `init_gaussian_extent` 30) at init; clone/split boundary `percent_dense` 0.01 x extent = 0.06; prune if max scale > 0.1 x extent = 0.6 | `Training.gaussian_extent`, `opt_params.percent_dense`, 3DGS `densify_and_prune` |
//! | [`near_plane`](SceneScale::near_plane) | 0.2 | the rasterizer culls view-space z <= 0.2; this is the effective near plane |
//! | [`projection_near`](SceneScale::projection_near) / [`projection_far`](SceneScale::projection_far) | 0.01 / 100 | the projection matrix's znear/zfar; they shape NDC depth only and cull nothing in 3DGS's rasterizer |
//! | [`camera_translation_lr`](SceneScale::camera_translation_lr) | 0.001 | `Training.lr.cam_trans_delta` (x 0.5 in BA) |
//! | [`tracking_convergence_translation`](SceneScale::tracking_convergence_translation) | 1e-4 | the tracker stops at |tau| < 1e-4; split into its rho part (a length) and its theta part (an angle, [`TRACKING_CONVERGENCE_ROTATION_RAD`]) |
//! | [`isotropic_weight`](SceneScale::isotropic_weight) | 10 / k | `10 * mean|s - mean(s)|` has units of length (s = exp(log-scale)); dividing by k keeps its pull on the log-scales, relative to the photometric loss, unchanged |
//! | [`kf_translation_threshold`](SceneScale::kf_translation_threshold) / [`kf_min_translation_threshold`](SceneScale::kf_min_translation_threshold) | 0.08 / 0.05 x median depth | `Training.kf_translation` / `kf_min_translation`; fractions of the *live* rendered median depth, so already scale free; `reference_depth` is the fallback when no depth was rendered |
//! | [`log_scale_lr`](SceneScale::log_scale_lr) | 0.001 x 6.0 = 0.006, constant | MonoGS multiplies `scaling_lr` by `spatial_lr_scale`; with that fixed at 6.0 the product is a fixed step in log-scale, which is dimensionless: rescaling the scene shifts every log-scale by ln k and leaves its gradient unchanged, so the step must not follow k |
//!
//! Pixel thresholds (the 20 px screen-size prune, the 0.3 px dilation), opacity thresholds, angle
//! thresholds and the other learning rates are not lengths and live with their users.

use super::map::GaussianMap;
use crate::error::{Error, Result};

/// The first keyframe's median depth in the reference code's units, the calibration point of every
/// reference value below (an estimate; see the module docs).
pub const REFERENCE_MEDIAN_DEPTH: f32 = 1.0;
/// MonoGS's fixed `cameras_extent`, also its `spatial_lr_scale`.
pub const REFERENCE_CAMERAS_EXTENT: f32 = 6.0;
/// `Training.gaussian_extent`: extent multiplier while mapping.
pub const REFERENCE_MAPPING_EXTENT_MULT: f32 = 1.0;
/// `Training.init_gaussian_extent`: extent multiplier while fitting the initial map.
pub const REFERENCE_INIT_EXTENT_MULT: f32 = 30.0;
/// `opt_params.percent_dense`: clone/split boundary as a fraction of the extent.
pub const REFERENCE_PERCENT_DENSE: f32 = 0.01;
/// 3DGS prunes Gaussians whose largest scale exceeds this fraction of the extent.
pub const REFERENCE_PRUNE_WORLD_FRACTION: f32 = 0.1;
/// `opt_params.position_lr_init`, before `spatial_lr_scale`.
pub const REFERENCE_POSITION_LR_INIT: f32 = 0.0016;
/// `opt_params.position_lr_final`, before `spatial_lr_scale`.
pub const REFERENCE_POSITION_LR_FINAL: f32 = 1.6e-6;
/// `opt_params.scaling_lr`, before the (fixed) `spatial_lr_scale`.
pub const REFERENCE_SCALING_LR: f32 = 0.001;
/// View-space depth at or below which the reference rasterizer culls a Gaussian.
pub const REFERENCE_NEAR_CULL: f32 = 0.2;
/// The reference projection matrix's znear.
pub const REFERENCE_PROJECTION_NEAR: f32 = 0.01;
/// The reference projection matrix's zfar.
pub const REFERENCE_PROJECTION_FAR: f32 = 100.0;
/// `Training.lr.cam_trans_delta` (tracking; the mapper uses half).
pub const REFERENCE_CAMERA_TRANSLATION_LR: f32 = 0.001;
/// The tracker's convergence threshold on |tau|.
pub const REFERENCE_TRACKING_CONVERGENCE: f32 = 1e-4;
/// Rotation part of the tracker's convergence threshold (radians; not scaled).
pub const TRACKING_CONVERGENCE_ROTATION_RAD: f32 = 1e-4;
/// The isotropic regulariser's weight (hard-coded 10 in the reference).
pub const REFERENCE_ISOTROPIC_WEIGHT: f32 = 10.0;
/// `Training.kf_translation`: keyframe if the translation exceeds this x median depth.
pub const KF_TRANSLATION_FRACTION: f32 = 0.08;
/// `Training.kf_min_translation`: keyframe if covisibility is low and the translation exceeds this
/// x median depth.
pub const KF_MIN_TRANSLATION_FRACTION: f32 = 0.05;

/// Which phase's densification extent to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DensifyPhase {
    /// Local-window mapping (extent x 1).
    Mapping,
    /// Fitting the initial map (extent x 30, as the reference).
    Initialisation,
}

/// Length thresholds of densification and pruning, in map units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensifyExtents {
    /// The scene extent of this phase.
    pub extent: f32,
    /// Clone a high-gradient Gaussian whose largest scale is at most this; split it when larger.
    pub split_scale_boundary: f32,
    /// Prune a Gaussian whose largest scale exceeds this.
    pub prune_world_scale: f32,
}

/// The map's unit of length; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneScale {
    reference_depth: f32,
    metres_per_unit: Option<f64>,
}

impl SceneScale {
    /// A monocular map normalised so that the first keyframe's median depth is 1; metric scale
    /// unknown. Multiply the initial points by [`SceneScale::normalising_factor`] to get there.
    pub fn monocular() -> Self {
        Self {
            reference_depth: 1.0,
            metres_per_unit: None,
        }
    }

    /// A metric map (1 unit = 1 m, e.g. external poses give the scale) whose first keyframe has
    /// median depth `first_median_depth_m`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless the depth is finite and positive.
    pub fn metric(first_median_depth_m: f32) -> Result<Self> {
        Self::new(first_median_depth_m, Some(1.0))
    }

    /// A scale whose first keyframe has median depth `reference_depth` map units, one unit being
    /// `metres_per_unit` metres when known.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless both are finite and positive.
    pub fn new(reference_depth: f32, metres_per_unit: Option<f64>) -> Result<Self> {
        if !(reference_depth.is_finite() && reference_depth > 0.0) {
            return Err(Error::invalid(
                "SceneScale reference_depth",
                format!("must be finite and > 0, got {reference_depth}"),
            ));
        }
        if let Some(m) = metres_per_unit
            && !(m.is_finite() && m > 0.0)
        {
            return Err(Error::invalid(
                "SceneScale metres_per_unit",
                format!("must be finite and > 0, got {m}"),
            ));
        }
        Ok(Self {
            reference_depth,
            metres_per_unit,
        })
    }

    /// The factor that normalises a first keyframe of median depth `median_depth` (any units) to
    /// median depth 1: `1 / median_depth`.
    ///
    /// # Errors
    /// [`Error::Degenerate`] unless the depth is finite and positive (e.g. no valid depth).
    pub fn normalising_factor(median_depth: f32) -> Result<f32> {
        if !(median_depth.is_finite() && median_depth > 0.0) {
            return Err(Error::degenerate(
                "monocular scale normalisation",
                format!("first keyframe median depth must be finite and > 0, got {median_depth}"),
            ));
        }
        Ok(1.0 / median_depth)
    }

    /// The same scene after every coordinate is multiplied by `factor` (see
    /// [`GaussianMap::rescale`]): the reference depth grows by `factor`, a unit shrinks by it.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless `factor` is finite and positive and the result is finite.
    pub fn rescaled(&self, factor: f32) -> Result<Self> {
        check_factor(factor)?;
        Self::new(
            self.reference_depth * factor,
            self.metres_per_unit.map(|m| m / f64::from(factor)),
        )
    }

    /// The first keyframe's median depth in map units.
    pub fn reference_depth(&self) -> f32 {
        self.reference_depth
    }

    /// Metres per map unit, when the scale is known.
    pub fn metres_per_unit(&self) -> Option<f64> {
        self.metres_per_unit
    }

    /// A length in map units converted to metres, when the scale is known.
    pub fn to_metres(&self, length: f32) -> Option<f64> {
        self.metres_per_unit.map(|m| f64::from(length) * m)
    }

    /// `k`: how much larger this map's lengths are than the reference code's.
    pub fn unit_factor(&self) -> f32 {
        self.reference_depth / REFERENCE_MEDIAN_DEPTH
    }

    /// The scene extent (`cameras_extent`), 6 reference units.
    pub fn scene_extent(&self) -> f32 {
        REFERENCE_CAMERAS_EXTENT * self.unit_factor()
    }

    /// The factor the reference applies to the position learning rate (= the scene extent).
    pub fn spatial_lr_scale(&self) -> f32 {
        self.scene_extent()
    }

    /// Initial position learning rate of the log-linear schedule (0.0096 reference units).
    pub fn position_lr_init(&self) -> f32 {
        REFERENCE_POSITION_LR_INIT * self.spatial_lr_scale()
    }

    /// Final position learning rate of the log-linear schedule (9.6e-6 reference units).
    pub fn position_lr_final(&self) -> f32 {
        REFERENCE_POSITION_LR_FINAL * self.spatial_lr_scale()
    }

    /// Log-scale learning rate, 0.006 whatever the scale (module docs explain why it is constant).
    pub fn log_scale_lr(&self) -> f32 {
        REFERENCE_SCALING_LR * REFERENCE_CAMERAS_EXTENT
    }

    /// Densification and pruning extents for `phase`.
    pub fn densify_extents(&self, phase: DensifyPhase) -> DensifyExtents {
        let mult = match phase {
            DensifyPhase::Mapping => REFERENCE_MAPPING_EXTENT_MULT,
            DensifyPhase::Initialisation => REFERENCE_INIT_EXTENT_MULT,
        };
        let extent = self.scene_extent() * mult;
        DensifyExtents {
            extent,
            split_scale_boundary: REFERENCE_PERCENT_DENSE * extent,
            prune_world_scale: REFERENCE_PRUNE_WORLD_FRACTION * extent,
        }
    }

    /// The rasterizer's near plane: Gaussians at view-space depth <= this are culled (0.2
    /// reference units, the reference rasterizer's effective near plane).
    pub fn near_plane(&self) -> f32 {
        REFERENCE_NEAR_CULL * self.unit_factor()
    }

    /// The projection's znear (0.01 reference units); culls nothing (module docs).
    pub fn projection_near(&self) -> f32 {
        REFERENCE_PROJECTION_NEAR * self.unit_factor()
    }

    /// The projection's zfar (100 reference units).
    pub fn projection_far(&self) -> f32 {
        REFERENCE_PROJECTION_FAR * self.unit_factor()
    }

    /// Tracking learning rate of the pose twist's translation part rho (0.001 reference units;
    /// the mapper uses half). The rotation part's 0.003 rad is an angle and does not scale.
    pub fn camera_translation_lr(&self) -> f32 {
        REFERENCE_CAMERA_TRANSLATION_LR * self.unit_factor()
    }

    /// Tracking stops when the step's |rho| is below this (and |theta| below
    /// `TRACKING_CONVERGENCE_ROTATION_RAD`).
    pub fn tracking_convergence_translation(&self) -> f32 {
        REFERENCE_TRACKING_CONVERGENCE * self.unit_factor()
    }

    /// Weight of the isotropic regulariser `mean|s - mean(s)|` with s in map units: 10 / k.
    pub fn isotropic_weight(&self) -> f32 {
        REFERENCE_ISOTROPIC_WEIGHT / self.unit_factor()
    }

    /// Keyframe if the translation since the last keyframe exceeds this: 0.08 x the live median
    /// rendered depth, or x [`SceneScale::reference_depth`] when none is available (None, or not
    /// finite and positive).
    pub fn kf_translation_threshold(&self, median_depth: Option<f32>) -> f32 {
        KF_TRANSLATION_FRACTION * self.depth_or_reference(median_depth)
    }

    /// Keyframe if covisibility is low and the translation exceeds this: 0.05 x median depth
    /// (fallback as [`SceneScale::kf_translation_threshold`]).
    pub fn kf_min_translation_threshold(&self, median_depth: Option<f32>) -> f32 {
        KF_MIN_TRANSLATION_FRACTION * self.depth_or_reference(median_depth)
    }

    fn depth_or_reference(&self, median_depth: Option<f32>) -> f32 {
        match median_depth {
            Some(d) if d.is_finite() && d > 0.0 => d,
            _ => self.reference_depth,
        }
    }
}

impl Default for SceneScale {
    fn default() -> Self {
        Self::monocular()
    }
}

impl GaussianMap {
    /// Multiplies every world coordinate by `factor`: means scale by it, log-scales shift by
    /// `ln factor`; rotations, opacities and colours are unchanged. Pair with
    /// [`SceneScale::rescaled`].
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless `factor` is finite and positive; the map is unchanged.
    pub fn rescale(&mut self, factor: f32) -> Result<()> {
        check_factor(factor)?;
        let ln = factor.ln();
        for m in self.means.as_flattened_mut() {
            *m *= factor;
        }
        for s in self.log_scales.as_flattened_mut() {
            *s += ln;
        }
        Ok(())
    }
}

fn check_factor(factor: f32) -> Result<()> {
    if factor.is_finite() && factor > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            "scene rescale factor",
            format!("must be finite and > 0, got {factor}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussians::Gaussian;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() <= 1e-6 * a.abs().max(b.abs())
    }

    /// Every length-like accessor, by name.
    fn lengths(s: &SceneScale) -> Vec<(&'static str, f32)> {
        let m = s.densify_extents(DensifyPhase::Mapping);
        let i = s.densify_extents(DensifyPhase::Initialisation);
        vec![
            ("reference_depth", s.reference_depth()),
            ("scene_extent", s.scene_extent()),
            ("spatial_lr_scale", s.spatial_lr_scale()),
            ("position_lr_init", s.position_lr_init()),
            ("position_lr_final", s.position_lr_final()),
            ("mapping extent", m.extent),
            ("mapping split", m.split_scale_boundary),
            ("mapping prune", m.prune_world_scale),
            ("init extent", i.extent),
            ("init split", i.split_scale_boundary),
            ("init prune", i.prune_world_scale),
            ("near_plane", s.near_plane()),
            ("projection_near", s.projection_near()),
            ("projection_far", s.projection_far()),
            ("camera_translation_lr", s.camera_translation_lr()),
            ("tracking_convergence", s.tracking_convergence_translation()),
            ("kf_translation fallback", s.kf_translation_threshold(None)),
            (
                "kf_min_translation fallback",
                s.kf_min_translation_threshold(None),
            ),
        ]
    }

    #[test]
    fn monocular_scale_reproduces_the_reference_values() {
        let s = SceneScale::monocular();
        assert_eq!(s.metres_per_unit(), None);
        assert!(close(s.scene_extent(), 6.0));
        assert!(close(s.position_lr_init(), 0.0096));
        assert!(close(s.position_lr_final(), 9.6e-6));
        assert!(close(s.log_scale_lr(), 0.006));
        let m = s.densify_extents(DensifyPhase::Mapping);
        assert!(close(m.split_scale_boundary, 0.06));
        assert!(close(m.prune_world_scale, 0.6));
        let i = s.densify_extents(DensifyPhase::Initialisation);
        assert!(close(i.extent, 180.0));
        assert!(close(s.near_plane(), 0.2));
        assert!(close(s.projection_near(), 0.01));
        assert!(close(s.projection_far(), 100.0));
        assert!(close(s.camera_translation_lr(), 0.001));
        assert!(close(s.isotropic_weight(), 10.0));
        assert!(close(s.kf_translation_threshold(Some(2.5)), 0.2));
        assert!(close(s.kf_min_translation_threshold(Some(2.0)), 0.1));
        assert!(close(s.kf_translation_threshold(Some(f32::NAN)), 0.08));
    }

    #[test]
    fn scaling_the_scene_scales_every_length_and_nothing_else() {
        let base = SceneScale::new(1.7, Some(2.0)).unwrap();
        for k in [1e-3_f32, 0.25, 3.0, 41.0] {
            let s = base.rescaled(k).unwrap();
            for ((name, a), (_, b)) in lengths(&base).into_iter().zip(lengths(&s)) {
                assert!(close(b, k * a), "{name}: {b} != {k} x {a}");
            }
            // Dimensionless quantities do not move.
            assert_eq!(s.log_scale_lr(), base.log_scale_lr());
            assert_eq!(
                s.kf_translation_threshold(Some(3.0)),
                base.kf_translation_threshold(Some(3.0))
            );
            // The isotropic weight is per unit length.
            assert!(close(s.isotropic_weight() * k, base.isotropic_weight()));
            // Metres stay metres.
            let a = base.to_metres(1.0).unwrap();
            let b = s.to_metres(k).unwrap();
            assert!((a - b).abs() <= 1e-6 * a);
        }
    }

    #[test]
    fn metric_and_normalised_maps_agree_in_metres() {
        let median_m = 9.3_f32;
        let metric = SceneScale::metric(median_m).unwrap();
        let factor = SceneScale::normalising_factor(median_m).unwrap();
        let normalised = metric.rescaled(factor).unwrap();
        assert!(close(normalised.reference_depth(), 1.0));
        assert!(close(
            normalised.near_plane(),
            SceneScale::monocular().near_plane()
        ));
        // A near plane of 0.2 median depths is the same physical distance in both.
        let a = metric.to_metres(metric.near_plane()).unwrap();
        let b = normalised.to_metres(normalised.near_plane()).unwrap();
        assert!((a - b).abs() < 1e-5 * a, "{a} vs {b}");
        assert!((a - 0.2 * 9.3).abs() < 1e-5);
    }

    #[test]
    fn bad_inputs_are_errors() {
        for d in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert!(SceneScale::metric(d).is_err());
            assert!(SceneScale::normalising_factor(d).is_err());
            assert!(SceneScale::monocular().rescaled(d).is_err());
        }
        assert!(SceneScale::new(1.0, Some(0.0)).is_err());
        assert!(SceneScale::new(1.0, Some(f64::NAN)).is_err());
        // Overflow to infinity is caught by the constructor.
        assert!(SceneScale::new(1e30, None).unwrap().rescaled(1e10).is_err());
    }

    #[test]
    fn map_rescale_scales_geometry_only() {
        let g = Gaussian {
            mean: [1.0, -2.0, 4.0],
            rotation_wxyz: [0.9, 0.1, 0.2, 0.3],
            log_scale: [-2.0, -1.0, 0.5],
            opacity_logit: 0.3,
            color: [0.2, 0.4, 0.6],
        };
        let mut map = GaussianMap::new();
        map.push(g, 0).unwrap();
        map.rescale(2.5).unwrap();
        let r = map.get(0).unwrap();
        assert_eq!(r.mean, [2.5, -5.0, 10.0]);
        for (a, b) in r.log_scale.iter().zip(g.log_scale) {
            assert!((a.exp() - 2.5 * b.exp()).abs() < 1e-5 * a.exp());
        }
        assert_eq!(
            (r.rotation_wxyz, r.opacity_logit, r.color),
            (g.rotation_wxyz, g.opacity_logit, g.color)
        );
        let before = map.clone();
        assert!(map.rescale(-1.0).is_err());
        assert_eq!(map, before);
    }
}
