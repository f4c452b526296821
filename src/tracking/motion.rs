//! The constant-velocity motion model: the pose prior where PnP fails or is weak.
//!
//! With the last two poses `T_1` (at `t_1`) and `T_2` (at `t_2 > t_1`), camera-from-world, the
//! last relative motion is `D = T_2 T_1^-1` (left: `T_2 = D T_1`, i.e. previous camera to
//! current camera). The prediction at `t > t_2` scales its twist by the ratio of the intervals:
//!
//! `T(t) = Exp(((t - t_2) / (t_2 - t_1)) Log(D)) T_2`
//!
//! This is exact for every trajectory of constant body twist, `T(t) = Exp(t xi) T_0`, whatever the
//! spacing of the timestamps (for `|Log(D)|`'s rotation below pi), which is what a frame drop or
//! an uneven frame rate needs. With one pose only the model predicts that pose (constant
//! position, MonoGS's default prior); with none it predicts nothing.
//!
//! # Velocity over several steps
//! With [`MotionModel::with_steps`]`(n)` the motion is taken over the last `n` steps instead of
//! the last one: `D = T_2 T_0^-1` with `T_0` the pose `n` frames before `T_2` (fewer while the
//! history fills), its twist scaled by `(t - t_2) / (t_2 - t_0)`. For constant body twist this
//! is exact as well. Why: a vehicle's speed changes little from one frame to the next, while a
//! single step carries each pose's own error twice (a keyframe pose the bundle adjustment moved,
//! a weak PnP pose kept by the gate); averaged over `n` steps that error is divided by `n`, at
//! the price of lagging a true acceleration by `(n - 1) / 2` frames. `n = 1` is the
//! reference's model.

use std::collections::VecDeque;

use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::time::Timestamp;

/// What a [`MotionModel`] prediction rests on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionKind {
    /// Two poses: the constant-velocity extrapolation.
    ConstantVelocity,
    /// One pose: that pose (constant position).
    ConstantPosition,
}

/// A predicted pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionPrediction {
    /// The predicted camera-from-world pose.
    pub t_cw: Se3,
    /// What it rests on.
    pub kind: MotionKind,
}

/// The constant-velocity model over the last observed poses (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct MotionModel {
    /// Steps the velocity is taken over (>= 1).
    steps: usize,
    /// The newest `steps + 1` observed poses, oldest first.
    history: VecDeque<(Timestamp, Se3)>,
}

impl Default for MotionModel {
    fn default() -> Self {
        Self::new()
    }
}

impl MotionModel {
    /// A model with no history whose velocity is the last step (the reference's).
    pub fn new() -> Self {
        Self::with_steps(1)
    }

    /// A model with no history whose velocity is taken over the last `steps` steps (module
    /// docs); 0 counts as 1.
    pub fn with_steps(steps: usize) -> Self {
        let steps = steps.max(1);
        Self {
            steps,
            history: VecDeque::with_capacity(steps + 1),
        }
    }

    /// Steps the velocity is taken over.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Moves the history into a new gauge (the velocity's translation scales with it).
    pub fn change_gauge(&mut self, gauge: &crate::geometry::gauge::GaugeChange) {
        for (_, t_cw) in &mut self.history {
            *t_cw = gauge.t_cw(t_cw);
        }
    }

    /// The last observed pose and its time.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn last(&self) -> Option<(Timestamp, Se3)> {
        self.history.back().copied()
    }

    /// Records the pose of a new frame. Errors (the model unchanged) when `timestamp` is not
    /// after the last one.
    pub fn observe(&mut self, timestamp: Timestamp, t_cw: Se3) -> Result<()> {
        if let Some(&(t_last, _)) = self.history.back()
            && timestamp <= t_last
        {
            return Err(Error::invalid(
                "motion model timestamp",
                format!("{timestamp} is not after the last one, {t_last}"),
            ));
        }
        if self.history.len() > self.steps {
            self.history.pop_front();
        }
        self.history.push_back((timestamp, t_cw));
        Ok(())
    }

    /// Replaces the last observed pose (e.g. after mapping adjusted it); the history's
    /// timestamps are kept. Errors when nothing was observed yet.
    pub fn correct_last(&mut self, t_cw: Se3) -> Result<()> {
        match self.history.back_mut() {
            Some((_, pose)) => {
                *pose = t_cw;
                Ok(())
            }
            None => Err(Error::InvalidState(
                "motion model: no pose to correct".to_owned(),
            )),
        }
    }

    /// Forgets the history.
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// The pose predicted at `timestamp` (module docs); `None` without history. Errors when
    /// `timestamp` is not after the last observed one.
    pub fn predict(&self, timestamp: Timestamp) -> Result<Option<MotionPrediction>> {
        let Some(&(t2, pose2)) = self.history.back() else {
            return Ok(None);
        };
        if timestamp <= t2 {
            return Err(Error::invalid(
                "motion model prediction time",
                format!("{timestamp} is not after the last pose's, {t2}"),
            ));
        }
        let Some(&(t1, pose1)) = self.history.front().filter(|_| self.history.len() >= 2) else {
            return Ok(Some(MotionPrediction {
                t_cw: pose2,
                kind: MotionKind::ConstantPosition,
            }));
        };
        // Integer nanoseconds differences: exact, and `t2 > t1` by construction of `observe`.
        let ratio = (timestamp.nanos() - t2.nanos()) as f64 / (t2.nanos() - t1.nanos()) as f64;
        let step = (pose2 * pose1.inverse()).log() * ratio;
        Ok(Some(MotionPrediction {
            t_cw: Se3::exp(&step) * pose2,
            kind: MotionKind::ConstantVelocity,
        }))
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Vector3, Vector6};

    use super::*;
    use crate::geometry::So3;

    fn ts(ns: i64) -> Timestamp {
        Timestamp::from_nanos(ns)
    }

    fn pose_error(a: &Se3, b: &Se3) -> f64 {
        (*a * b.inverse()).log().norm()
    }

    /// `T(t) = Exp(t xi) T_0` with `t` in seconds.
    fn on_twist(xi: &Vector6<f64>, t0: &Se3, t: Timestamp) -> Se3 {
        Se3::exp(&(xi * t.as_secs_f64())) * *t0
    }

    #[test]
    fn constant_twist_is_predicted_exactly_with_uneven_intervals() {
        // A turning, climbing, translating camera (body twist per second), from a generic start.
        let xi = Vector6::new(0.3, -0.05, 8.0, 0.02, 0.25, -0.01);
        let t0 = Se3::new(
            So3::exp(&Vector3::new(0.3, -0.2, 0.1)),
            Vector3::new(1.0, 2.0, -3.0),
        );
        let mut model = MotionModel::new();
        // Uneven: 100 ms, 37 ms, then predict 250 ms ahead (a dropped frame or two).
        let times = [ts(1_000_000_000), ts(1_100_000_000), ts(1_137_000_000)];
        for &t in &times {
            model.observe(t, on_twist(&xi, &t0, t)).expect("observe");
        }
        for ahead_ns in [1_000_000, 37_000_000, 250_000_000] {
            let t = ts(times[2].nanos() + ahead_ns);
            let p = model.predict(t).expect("predict").expect("prediction");
            assert_eq!(p.kind, MotionKind::ConstantVelocity);
            let err = pose_error(&p.t_cw, &on_twist(&xi, &t0, t));
            assert!(err < 1e-9, "{ahead_ns} ns ahead: error {err}");
        }
    }

    #[test]
    fn non_constant_twist_is_only_approximately_predicted() {
        // A sanity check that the test above can fail: an accelerating camera.
        let t0 = Se3::identity();
        let pose_at =
            |s: f64| Se3::exp(&Vector6::new(0.0, 0.0, 5.0 * s * s, 0.0, 0.1 * s, 0.0)) * t0;
        let mut model = MotionModel::new();
        model.observe(ts(0), pose_at(0.0)).expect("observe");
        model
            .observe(ts(100_000_000), pose_at(0.1))
            .expect("observe");
        let p = model.predict(ts(200_000_000)).expect("predict").expect("p");
        // Constant velocity predicts z of about 0.1 (the rotation couples in a little), the
        // truth is 0.2.
        let err = (p.t_cw.translation - pose_at(0.2).translation).norm();
        assert!((err - 0.1).abs() < 1e-3, "{err}");
    }

    #[test]
    fn a_velocity_over_several_steps_is_exact_for_constant_twist_and_divides_a_pose_error() {
        let xi = Vector6::new(0.2, 0.01, 9.0, 0.0, 0.15, 0.0);
        let t0 = Se3::new(
            So3::exp(&Vector3::new(0.1, 0.2, -0.1)),
            Vector3::new(3.0, -1.0, 2.0),
        );
        // Uneven intervals, and a model whose history is still filling at first.
        let times = [0, 100, 190, 300, 410, 500].map(|ms| ts(1_000_000_000 + ms * 1_000_000));
        let mut model = MotionModel::with_steps(3);
        assert_eq!(model.steps(), 3);
        for (i, &t) in times.iter().enumerate() {
            model.observe(t, on_twist(&xi, &t0, t)).expect("observe");
            let ahead = ts(t.nanos() + 100_000_000);
            let p = model.predict(ahead).expect("predict").expect("prediction");
            let expected = if i == 0 {
                MotionKind::ConstantPosition
            } else {
                MotionKind::ConstantVelocity
            };
            assert_eq!(p.kind, expected);
            if i > 0 {
                let err = pose_error(&p.t_cw, &on_twist(&xi, &t0, ahead));
                assert!(err < 1e-9, "after {} poses: error {err}", i + 1);
            }
        }
        // The last pose off by 0.3 m along the motion (a keyframe the bundle adjustment moved):
        // the one-step model carries the whole error into its velocity, the three-step one a
        // third of it (the prediction is off by the pose's error plus the velocity's).
        let offset = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 0.3));
        let next = ts(times[5].nanos() + 100_000_000);
        let truth = on_twist(&xi, &t0, next);
        let errors: Vec<f64> = [1, 3]
            .into_iter()
            .map(|steps| {
                let mut m = MotionModel::with_steps(steps);
                for &t in &times {
                    m.observe(t, on_twist(&xi, &t0, t)).expect("observe");
                }
                m.correct_last(offset * on_twist(&xi, &t0, times[5]))
                    .expect("correct");
                let p = m.predict(next).expect("predict").expect("prediction");
                (p.t_cw.camera_centre() - truth.camera_centre()).norm()
            })
            .collect();
        // One step over 90 ms, predicted 100 ms ahead: 0.3 + 0.3 x 100 / 90; three steps over
        // 310 ms: 0.3 + 0.3 x 100 / 310 (up to the rotation's coupling).
        assert!(
            (errors[0] - (0.3 + 0.3 * 100.0 / 90.0)).abs() < 0.02,
            "{errors:?}"
        );
        assert!(
            (errors[1] - (0.3 + 0.3 * 100.0 / 310.0)).abs() < 0.02,
            "{errors:?}"
        );
        // Zero steps count as one.
        assert_eq!(MotionModel::with_steps(0).steps(), 1);
    }

    #[test]
    fn history_rules() {
        let mut model = MotionModel::new();
        assert!(model.predict(ts(5)).expect("predict").is_none());
        let a = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 1.0));
        model.observe(ts(10), a).expect("observe");
        let p = model.predict(ts(20)).expect("predict").expect("p");
        assert_eq!(p.kind, MotionKind::ConstantPosition);
        assert_eq!(p.t_cw, a);
        // Not after the last: errors, model unchanged.
        let before = model.clone();
        assert!(model.observe(ts(10), a).is_err());
        assert!(model.observe(ts(3), a).is_err());
        assert!(model.predict(ts(10)).is_err());
        assert_eq!(model, before);
        // Correcting the last pose moves the extrapolation with it.
        let b = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 2.0));
        model.observe(ts(20), b).expect("observe");
        let c = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 3.0));
        model.correct_last(c).expect("correct");
        let p = model.predict(ts(30)).expect("predict").expect("p");
        assert!((p.t_cw.translation - Vector3::new(0.0, 0.0, 5.0)).norm() < 1e-12);
        model.reset();
        assert!(model.predict(ts(40)).expect("predict").is_none());
        assert!(model.correct_last(c).is_err());
    }
}
