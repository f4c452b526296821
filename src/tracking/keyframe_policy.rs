//! The keyframe decision: a pure function of what the tracker measured on the current frame.
//!
//! # The reference rule (MonoGS `is_keyframe` and its caller, which OpenGS-SLAM keeps unchanged)
//! With `IoU` the intersection over union of the Gaussians visible (touched-pixel count > 0) in
//! the current frame and in the last keyframe, `t` the distance between their camera centres and
//! `D` the current frame's median rendered depth:
//! - window full: keyframe iff `(IoU < 0.9 and t > 0.05 D) or t > 0.08 D`;
//! - window still filling: keyframe iff `frames since the last keyframe >= 5 and IoU < 0.9`;
//! - never while the mapper is still busy with the previous keyframe (asynchronous mode).
//!
//! # Deviations (each switchable)
//! - [`KeyframePolicyConfig::filling_translation_override`] (on by default): while the window
//!   fills, `t > 0.08 D` also makes a keyframe before the 5-frame interval. The
//!   reference rule needs at least 35 frames to fill an 8-keyframe window, so a 25-frame replay
//!   would never leave the filling phase; a car at 10 m/s covers 0.08 D in one or two frames.
//!   [`KeyframePolicyConfig::reference`] turns it off.
//! - [`KeyframePolicyConfig::interval_when_full`] (off by default): the reference's single-thread
//!   mode also applies the 5-frame interval once the window is full.
//! - An empty union (neither view sees any Gaussian) has IoU 0, a covisibility that is as low as
//!   it gets; the reference computes 0/0 = NaN, which fails every `IoU < 0.9` test.
//!
//! The first keyframe is the initialiser's; this rule only runs when a last keyframe exists.

use crate::error::{Error, Result};
use crate::gaussians::SceneScale;
use crate::gaussians::scene_scale::{KF_MIN_TRANSLATION_FRACTION, KF_TRANSLATION_FRACTION};

/// Thresholds of [`decide_keyframe`]. Defaults are the reference's, with the filling-phase
/// translation override on (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframePolicyConfig {
    /// `Training.kf_overlap`: covisibility IoU below which the view is new enough (0.9).
    pub max_iou: f64,
    /// `Training.kf_translation`: keyframe when the translation exceeds this x median depth (0.08).
    pub translation_fraction: f64,
    /// `Training.kf_min_translation`: with low IoU, keyframe when the translation exceeds this x
    /// median depth (0.05).
    pub min_translation_fraction: f64,
    /// `Training.kf_interval`: frames between keyframes while the window fills (5).
    pub filling_interval: u64,
    /// Size of the local window: below it, the window is filling (8).
    pub window_size: usize,
    /// While filling, `t > translation_fraction x D` also makes a keyframe (deviation; true).
    pub filling_translation_override: bool,
    /// Apply `filling_interval` also once the window is full (reference single-thread mode; false).
    pub interval_when_full: bool,
}

impl Default for KeyframePolicyConfig {
    fn default() -> Self {
        Self {
            max_iou: 0.9,
            translation_fraction: f64::from(KF_TRANSLATION_FRACTION),
            min_translation_fraction: f64::from(KF_MIN_TRANSLATION_FRACTION),
            filling_interval: 5,
            window_size: 8,
            filling_translation_override: true,
            interval_when_full: false,
        }
    }
}

impl KeyframePolicyConfig {
    /// The reference rule exactly (asynchronous mode): the default without the filling override.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn reference() -> Self {
        Self {
            filling_translation_override: false,
            ..Self::default()
        }
    }

    /// Checks every field; errors name it (prefixed `tracking.keyframe.`).
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.max_iou) {
            return Err(Error::invalid(
                "tracking.keyframe.max_iou",
                format!("must be in [0, 1], got {}", self.max_iou),
            ));
        }
        for (name, v) in [
            (
                "tracking.keyframe.translation_fraction",
                self.translation_fraction,
            ),
            (
                "tracking.keyframe.min_translation_fraction",
                self.min_translation_fraction,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    name,
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if self.min_translation_fraction > self.translation_fraction {
            return Err(Error::invalid(
                "tracking.keyframe.min_translation_fraction",
                format!(
                    "{} exceeds translation_fraction {}: the low-overlap branch would never fire",
                    self.min_translation_fraction, self.translation_fraction
                ),
            ));
        }
        if self.window_size == 0 {
            return Err(Error::invalid(
                "tracking.keyframe.window_size",
                "must be at least 1",
            ));
        }
        Ok(())
    }
}

/// What the tracker measured, as [`decide_keyframe`] needs it.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeInputs<'a> {
    /// Per Gaussian: touched-pixel count in the current frame's render.
    pub touched_current: &'a [u32],
    /// Per Gaussian: touched-pixel count of the last keyframe (from the mapper's latest render of
    /// it, same map indexing). A shorter slice means the Gaussians past its end are not visible.
    pub touched_last_keyframe: &'a [u32],
    /// Distance between the current and the last keyframe's camera centres, map units
    /// (`|t(T_cw,cur T_wc,kf)|`, see [`centre_distance`]).
    pub translation: f64,
    /// Median rendered depth of the current frame, map units; `None` (or a value that is not
    /// finite and positive) falls back to the scene's reference depth.
    pub median_depth: Option<f64>,
    /// The map's scale (for the depth fallback).
    pub scene: SceneScale,
    /// Frames since the last keyframe (1 for the frame right after it).
    pub frames_since_keyframe: u64,
    /// Keyframes in the mapper's window.
    pub window_len: usize,
    /// The mapper is still working on the previous keyframe (asynchronous mode).
    pub mapper_busy: bool,
}

/// Why [`decide_keyframe`] decided as it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyframeReason {
    /// Keyframe: the translation exceeds `translation_fraction x D`.
    LargeTranslation,
    /// Keyframe: IoU below `max_iou` and translation above `min_translation_fraction x D`.
    LowOverlap,
    /// Keyframe while the window fills: the interval has passed and IoU is below `max_iou`.
    FillingInterval,
    /// Keyframe while the window fills, before the interval: large translation (the deviation).
    FillingTranslation,
    /// No keyframe: the mapper is busy.
    MapperBusy,
    /// No keyframe: the camera has not moved enough (or the view is not new enough).
    NotNovel,
    /// No keyframe while the window fills: the interval has not passed.
    FillingIntervalNotReached,
    /// No keyframe while the window fills: the interval has passed but IoU is at or above
    /// `max_iou`.
    FillingHighOverlap,
    /// No keyframe: `interval_when_full` is set and the interval has not passed.
    IntervalNotReached,
}

/// The decision and the figures it was made from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeDecision {
    /// Make the current frame a keyframe.
    pub is_keyframe: bool,
    /// Why.
    pub reason: KeyframeReason,
    /// Covisibility IoU between the current frame and the last keyframe.
    pub iou: f64,
    /// The translation, map units.
    pub translation: f64,
    /// `translation_fraction x D`, map units.
    pub translation_threshold: f64,
    /// `min_translation_fraction x D`, map units.
    pub min_translation_threshold: f64,
}

/// Distance between the camera centres of two camera-from-world poses (the norm of the
/// translation of `T_cw,a T_wc,b`).
pub fn centre_distance(t_cw_a: &crate::geometry::Se3, t_cw_b: &crate::geometry::Se3) -> f64 {
    (t_cw_a.camera_centre() - t_cw_b.camera_centre()).norm()
}

/// Intersection over union of the sets `{i : a[i] > 0}` and `{i : b[i] > 0}` (0 when both are
/// empty); indices past the end of the shorter slice count as not visible there.
pub fn covisibility_iou(a: &[u32], b: &[u32]) -> f64 {
    let n = a.len().max(b.len());
    let (mut inter, mut union) = (0usize, 0usize);
    for i in 0..n {
        let va = a.get(i).is_some_and(|&t| t > 0);
        let vb = b.get(i).is_some_and(|&t| t > 0);
        inter += usize::from(va && vb);
        union += usize::from(va || vb);
    }
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// The keyframe decision (module docs). Every comparison is written so that a NaN translation
/// fails it (no keyframe).
pub fn decide_keyframe(
    inputs: &KeyframeInputs<'_>,
    config: &KeyframePolicyConfig,
) -> KeyframeDecision {
    let depth = match inputs.median_depth {
        Some(d) if d.is_finite() && d > 0.0 => d,
        _ => f64::from(inputs.scene.reference_depth()),
    };
    let iou = covisibility_iou(inputs.touched_current, inputs.touched_last_keyframe);
    let translation_threshold = config.translation_fraction * depth;
    let min_translation_threshold = config.min_translation_fraction * depth;
    let large = inputs.translation > translation_threshold;
    let moved = inputs.translation > min_translation_threshold;
    let novel = iou < config.max_iou;
    let interval = inputs.frames_since_keyframe >= config.filling_interval;
    let filling = inputs.window_len < config.window_size;

    use KeyframeReason as R;
    let reason = if inputs.mapper_busy {
        R::MapperBusy
    } else if filling {
        if interval && novel {
            R::FillingInterval
        } else if config.filling_translation_override && large {
            R::FillingTranslation
        } else if interval {
            R::FillingHighOverlap
        } else {
            R::FillingIntervalNotReached
        }
    } else if config.interval_when_full && !interval {
        R::IntervalNotReached
    } else if large {
        R::LargeTranslation
    } else if novel && moved {
        R::LowOverlap
    } else {
        R::NotNovel
    };
    let is_keyframe = matches!(
        reason,
        R::LargeTranslation | R::LowOverlap | R::FillingInterval | R::FillingTranslation
    );
    KeyframeDecision {
        is_keyframe,
        reason,
        iou,
        translation: inputs.translation,
        translation_threshold,
        min_translation_threshold,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Se3, So3};
    use nalgebra::Vector3;

    /// Touched counts where Gaussians `lo..hi` of `n` are visible.
    fn touched(n: usize, lo: usize, hi: usize) -> Vec<u32> {
        (0..n)
            .map(|i| u32::from((lo..hi).contains(&i)) * 3)
            .collect()
    }

    fn inputs<'a>(
        cur: &'a [u32],
        kf: &'a [u32],
        t: f64,
        frames: u64,
        window: usize,
    ) -> KeyframeInputs<'a> {
        KeyframeInputs {
            touched_current: cur,
            touched_last_keyframe: kf,
            translation: t,
            median_depth: Some(10.0),
            scene: SceneScale::monocular(),
            frames_since_keyframe: frames,
            window_len: window,
            mapper_busy: false,
        }
    }

    #[test]
    fn iou_closed_form() {
        // 0..60 vs 40..100: intersection 20, union 100.
        assert!(
            (covisibility_iou(&touched(100, 0, 60), &touched(100, 40, 100)) - 0.2).abs() < 1e-12
        );
        // A shorter slice: its missing tail is invisible.
        assert!((covisibility_iou(&touched(50, 0, 50), &touched(100, 0, 100)) - 0.5).abs() < 1e-12);
        assert_eq!(covisibility_iou(&[0, 0], &[0]), 0.0);
        assert_eq!(covisibility_iou(&[1, 2], &[5, 1]), 1.0);
    }

    /// Scripted covisibility for a full window: median depth 10, so the thresholds are 0.8
    /// (large) and 0.5 (min); IoU 0.95 (not novel) or 0.5 (novel).
    #[test]
    fn full_window_rule() {
        let c = KeyframePolicyConfig::default();
        let kf = touched(100, 0, 100);
        let same = touched(100, 5, 100); // IoU 0.95
        let novel = touched(100, 50, 100); // IoU 0.5
        let cases = [
            (&same, 0.3, false, KeyframeReason::NotNovel),
            (&same, 0.6, false, KeyframeReason::NotNovel),
            (&same, 0.81, true, KeyframeReason::LargeTranslation),
            (&novel, 0.3, false, KeyframeReason::NotNovel),
            (&novel, 0.51, true, KeyframeReason::LowOverlap),
            (&novel, 0.9, true, KeyframeReason::LargeTranslation),
            (&novel, f64::NAN, false, KeyframeReason::NotNovel),
        ];
        for (cur, t, is_kf, reason) in cases {
            let d = decide_keyframe(&inputs(cur, &kf, t, 1, 8), &c);
            assert_eq!(
                (d.is_keyframe, d.reason),
                (is_kf, reason),
                "t = {t}, iou = {}",
                d.iou
            );
            assert!((d.translation_threshold - 0.8).abs() < 1e-6);
            assert!((d.min_translation_threshold - 0.5).abs() < 1e-6);
        }
    }

    #[test]
    fn filling_window_rule_and_its_deviation() {
        let kf = touched(100, 0, 100);
        let same = touched(100, 5, 100);
        let novel = touched(100, 50, 100);
        let dev = KeyframePolicyConfig::default();
        let reference = KeyframePolicyConfig::reference();
        // (current, translation, frames since kf) -> (deviation decision, reference decision)
        let cases = [
            (
                &novel,
                0.1,
                4,
                KeyframeReason::FillingIntervalNotReached,
                KeyframeReason::FillingIntervalNotReached,
            ),
            (
                &novel,
                0.1,
                5,
                KeyframeReason::FillingInterval,
                KeyframeReason::FillingInterval,
            ),
            (
                &same,
                0.1,
                5,
                KeyframeReason::FillingHighOverlap,
                KeyframeReason::FillingHighOverlap,
            ),
            (
                &same,
                0.9,
                1,
                KeyframeReason::FillingTranslation,
                KeyframeReason::FillingIntervalNotReached,
            ),
            (
                &same,
                0.9,
                6,
                KeyframeReason::FillingTranslation,
                KeyframeReason::FillingHighOverlap,
            ),
            (
                &novel,
                0.6,
                2,
                KeyframeReason::FillingIntervalNotReached,
                KeyframeReason::FillingIntervalNotReached,
            ),
        ];
        for (cur, t, frames, with_dev, with_ref) in cases {
            let i = inputs(cur, &kf, t, frames, 3);
            assert_eq!(
                decide_keyframe(&i, &dev).reason,
                with_dev,
                "t={t} frames={frames}"
            );
            assert_eq!(
                decide_keyframe(&i, &reference).reason,
                with_ref,
                "t={t} frames={frames}"
            );
        }
        // A filling window of a 25-frame replay at 1 map unit per frame (median depth 10): the
        // deviation makes a keyframe every frame, the reference one every 5.
        let count = |c: &KeyframePolicyConfig| {
            let (mut window, mut since, mut n) = (1usize, 0u64, 0);
            for _ in 1..25 {
                since += 1;
                let i = inputs(&novel, &kf, since as f64, since, window);
                if decide_keyframe(&i, c).is_keyframe {
                    window = (window + 1).min(8);
                    since = 0;
                    n += 1;
                }
            }
            n
        };
        assert_eq!(count(&reference), 4);
        assert_eq!(count(&dev), 24);
    }

    #[test]
    fn busy_mapper_and_interval_when_full() {
        let kf = touched(100, 0, 100);
        let novel = touched(100, 50, 100);
        let c = KeyframePolicyConfig::default();
        for window in [3, 8] {
            let mut i = inputs(&novel, &kf, 5.0, 10, window);
            i.mapper_busy = true;
            let d = decide_keyframe(&i, &c);
            assert!(!d.is_keyframe);
            assert_eq!(d.reason, KeyframeReason::MapperBusy);
        }
        let strict = KeyframePolicyConfig {
            interval_when_full: true,
            ..c
        };
        let i = inputs(&novel, &kf, 5.0, 2, 8);
        assert_eq!(
            decide_keyframe(&i, &strict).reason,
            KeyframeReason::IntervalNotReached
        );
        assert_eq!(
            decide_keyframe(&i, &c).reason,
            KeyframeReason::LargeTranslation
        );
    }

    #[test]
    fn missing_depth_falls_back_to_the_reference_depth() {
        let kf = touched(10, 0, 10);
        let mut i = inputs(&kf, &kf, 0.09, 1, 8);
        i.median_depth = None;
        let d = decide_keyframe(&i, &KeyframePolicyConfig::default());
        // Reference depth 1: threshold 0.08.
        assert!(d.is_keyframe);
        assert!((d.translation_threshold - 0.08).abs() < 1e-6);
        i.median_depth = Some(f64::NAN);
        assert!(decide_keyframe(&i, &KeyframePolicyConfig::default()).is_keyframe);
    }

    #[test]
    fn centre_distance_matches_the_relative_translation() {
        let a = Se3::new(
            So3::exp(&Vector3::new(0.1, -0.2, 0.3)),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let b = Se3::new(
            So3::exp(&Vector3::new(-0.3, 0.1, 0.0)),
            Vector3::new(-1.0, 0.5, 2.0),
        );
        let rel = Se3::new(
            a.rotation * b.inverse().rotation,
            a.rotation.act(&b.inverse().translation) + a.translation,
        );
        assert!((centre_distance(&a, &b) - rel.translation.norm()).abs() < 1e-12);
    }

    #[test]
    fn invalid_configs_name_their_field() {
        let bad = [
            (
                KeyframePolicyConfig {
                    max_iou: 1.5,
                    ..Default::default()
                },
                "max_iou",
            ),
            (
                KeyframePolicyConfig {
                    translation_fraction: -1.0,
                    ..Default::default()
                },
                "translation_fraction",
            ),
            (
                KeyframePolicyConfig {
                    min_translation_fraction: 0.1,
                    ..Default::default()
                },
                "min_translation_fraction",
            ),
            (
                KeyframePolicyConfig {
                    window_size: 0,
                    ..Default::default()
                },
                "window_size",
            ),
        ];
        for (c, field) in bad {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("tracking.keyframe.{field}")), "{e}");
        }
        KeyframePolicyConfig::default().validate().unwrap();
        KeyframePolicyConfig::reference().validate().unwrap();
    }
}
