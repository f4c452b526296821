//! The local window's eviction rule: which keyframe leaves the window when a new one joins.
//!
//! # The reference rule (MonoGS `add_to_window`, unchanged in OpenGS-SLAM)
//! With the new keyframe at the front of the window (newest first) and the `N = 2` newest
//! protected:
//! 1. every older member whose overlap coefficient (Szymkiewicz-Simpson,
//!    `|V_new ∩ V_i| / min(|V_new|, |V_i|)` on the per-Gaussian visibility sets) with the new
//!    keyframe is `<= 0.3` (`<= 0.4` before the map is initialised) is a candidate; the *oldest*
//!    candidate is evicted (one per insertion);
//! 2. otherwise, if the window now holds more than `|W| = 8`, the member with the largest DSO
//!    distance score `sqrt(d(i, new)) * sum_{j != i} 1 / (d(i, j) + eps)` is evicted, `i` and `j`
//!    over the unprotected members and `d` the distance between camera centres. Far from the
//!    newest keyframe and close to the others means redundant: that one goes.
//!
//! # What this implementation does differently, and why
//! - An empty visibility set (a keyframe that sees none of the current map, or a new keyframe that
//!   saw nothing) has overlap 0 and is a candidate; the reference divides 0 by 0 there, gets NaN,
//!   and the NaN comparison keeps the member forever.
//! - Non-finite distance scores cannot win: the reference's `argmax` returns a NaN's position.
//!   Poses are validated finite on entry, so this only guards against overflow.
//! - `eps` is a length in map units (1e-6 of the normalised scene, the reference's constant), so
//!   it keeps its meaning under `SceneScale`.
//! - Ties go to the newer member, as `argmax` does; the rule is otherwise the reference's.
//!
//! Visibility sets are indices into the Gaussian map; they are only comparable while they refer to
//! the same indexing, which `KeyframeStore::retain_gaussians` maintains across pruning (appended
//! Gaussians never move existing indices).

use nalgebra::Vector3;

use crate::error::{Error, Result};

/// The set of Gaussians a view sees: those with a positive touched-pixel count in its render
/// (pixels where the Gaussian contributed while `T (1 - alpha) > 0.5`, the rasterizer's
/// covisibility measure). Stored as strictly increasing map indices.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Visibility {
    indices: Vec<u32>,
}

impl Visibility {
    /// The Gaussians with `touched[i] > 0`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if the map has more than `u32::MAX` Gaussians.
    pub fn from_touched(touched: &[u32]) -> Result<Self> {
        if u32::try_from(touched.len()).is_err() {
            return Err(Error::invalid(
                "touched counts",
                format!("{} Gaussians exceed the u32 index range", touched.len()),
            ));
        }
        let indices = touched
            .iter()
            .enumerate()
            .filter(|(_, t)| **t > 0)
            .map(|(i, _)| i as u32)
            .collect();
        Ok(Self { indices })
    }

    /// From map indices, which must be strictly increasing.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] naming the first index that is not above its predecessor.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn from_sorted_indices(indices: Vec<u32>) -> Result<Self> {
        if let Some(k) = indices.windows(2).position(|w| w[0] >= w[1]) {
            return Err(Error::invalid(
                "visibility indices",
                format!(
                    "not strictly increasing at position {}: {} after {}",
                    k + 1,
                    indices[k + 1],
                    indices[k]
                ),
            ));
        }
        Ok(Self { indices })
    }

    /// The visible Gaussians' map indices, increasing.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn indices(&self) -> &[u32] {
        &self.indices
    }

    /// Number of visible Gaussians.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// True when nothing is visible.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// The largest index plus one (0 when empty): the map size the set needs at least.
    pub fn required_map_len(&self) -> usize {
        self.indices.last().map_or(0, |&i| i as usize + 1)
    }

    /// `|self ∩ other|`, by a merge of the two sorted lists.
    pub fn intersection_len(&self, other: &Visibility) -> usize {
        let (a, b) = (&self.indices, &other.indices);
        let (mut i, mut j, mut n) = (0, 0, 0);
        while i < a.len() && j < b.len() {
            match a[i].cmp(&b[j]) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    n += 1;
                    i += 1;
                    j += 1;
                }
            }
        }
        n
    }

    /// Applies a map compaction: `new_index[i]` is the index Gaussian `i` moves to, or `None` when
    /// it is removed. The caller has checked `required_map_len() <= new_index.len()`.
    pub(crate) fn remap(&mut self, new_index: &[Option<u32>]) {
        let mut w = 0;
        for r in 0..self.indices.len() {
            if let Some(Some(n)) = new_index.get(self.indices[r] as usize) {
                self.indices[w] = *n;
                w += 1;
            }
        }
        self.indices.truncate(w);
    }
}

/// Szymkiewicz-Simpson overlap coefficient `|a ∩ b| / min(|a|, |b|)`, in [0, 1]; 0 when either set
/// is empty (see the module docs).
pub fn overlap_coefficient(a: &Visibility, b: &Visibility) -> f64 {
    let denom = a.len().min(b.len());
    if denom == 0 {
        return 0.0;
    }
    a.intersection_len(b) as f64 / denom as f64
}

/// Parameters of the window and its eviction rule. Defaults are the reference's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowConfig {
    /// `Training.window_size`: keyframes in the local window (8).
    pub size: usize,
    /// MonoGS's `N_dont_touch`: the newest members (the new keyframe included) that are never
    /// evicted (2).
    pub protected_newest: usize,
    /// `Training.kf_cutoff`: evict on an overlap coefficient at or below this (0.3).
    pub overlap_cutoff: f64,
    /// The cut-off before the map is initialised (0.4, hard-coded in the reference).
    pub overlap_cutoff_before_init: f64,
    /// Added to camera-centre distances in the distance score, map units (1e-6).
    pub distance_epsilon: f64,
}

impl Default for WindowConfig {
    fn default() -> Self {
        Self {
            size: 8,
            protected_newest: 2,
            overlap_cutoff: 0.3,
            overlap_cutoff_before_init: 0.4,
            distance_epsilon: 1e-6,
        }
    }
}

impl WindowConfig {
    /// Checks every field; errors name it (prefixed `mapping.window.`).
    pub fn validate(&self) -> Result<()> {
        if self.size == 0 {
            return Err(Error::invalid("mapping.window.size", "must be at least 1"));
        }
        if self.protected_newest == 0 || self.protected_newest > self.size {
            return Err(Error::invalid(
                "mapping.window.protected_newest",
                format!(
                    "must be in 1..={} (the window size): the new keyframe itself is protected, \
                     got {}",
                    self.size, self.protected_newest
                ),
            ));
        }
        for (name, v) in [
            ("mapping.window.overlap_cutoff", self.overlap_cutoff),
            (
                "mapping.window.overlap_cutoff_before_init",
                self.overlap_cutoff_before_init,
            ),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::invalid(name, format!("must be in [0, 1], got {v}")));
            }
        }
        if !(self.distance_epsilon.is_finite() && self.distance_epsilon > 0.0) {
            return Err(Error::invalid(
                "mapping.window.distance_epsilon",
                format!("must be finite and > 0, got {}", self.distance_epsilon),
            ));
        }
        Ok(())
    }
}

/// Why a member left the window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EvictionReason {
    /// Its overlap coefficient with the new keyframe was at or below the cut-off.
    LowOverlap {
        /// The overlap coefficient.
        overlap: f64,
    },
    /// The window was over size and it had the largest distance score.
    Distance {
        /// Its distance score.
        score: f64,
    },
}

/// One window member as the eviction rule sees it.
#[derive(Debug, Clone, Copy)]
pub struct WindowMember<'a> {
    /// Camera centre in world coordinates, map units.
    pub centre: Vector3<f64>,
    /// What it sees.
    pub visibility: &'a Visibility,
}

/// DSO distance scores (module docs) of `centres[protected..]`, written to `out` in that order;
/// `centres[0]` is the new keyframe.
pub fn distance_scores(
    centres: &[Vector3<f64>],
    protected: usize,
    epsilon: f64,
    out: &mut Vec<f64>,
) {
    out.clear();
    let Some(newest) = centres.first() else {
        return;
    };
    let start = protected.min(centres.len());
    for i in start..centres.len() {
        let mut sum = 0.0;
        for j in start..centres.len() {
            if j != i {
                sum += 1.0 / ((centres[i] - centres[j]).norm() + epsilon);
            }
        }
        out.push((centres[i] - newest).norm().sqrt() * sum);
    }
}

/// The member to evict from `members` (newest first, `members[0]` the keyframe just added), or
/// `None`; see the module docs. `initialised` selects the cut-off.
pub fn select_eviction(
    members: &[WindowMember<'_>],
    initialised: bool,
    config: &WindowConfig,
) -> Option<(usize, EvictionReason)> {
    let newest = members.first()?;
    let cutoff = if initialised {
        config.overlap_cutoff
    } else {
        config.overlap_cutoff_before_init
    };
    let start = config.protected_newest.min(members.len());
    // The oldest candidate is the last in newest-first order.
    for (k, m) in members.iter().enumerate().skip(start).rev() {
        let overlap = overlap_coefficient(newest.visibility, m.visibility);
        if overlap <= cutoff {
            return Some((k, EvictionReason::LowOverlap { overlap }));
        }
    }
    if members.len() <= config.size {
        return None;
    }
    let centres: Vec<Vector3<f64>> = members.iter().map(|m| m.centre).collect();
    let mut scores = Vec::with_capacity(members.len());
    distance_scores(
        &centres,
        config.protected_newest,
        config.distance_epsilon,
        &mut scores,
    );
    let mut best: Option<(usize, f64)> = None;
    for (k, &s) in scores.iter().enumerate() {
        if s.is_finite() && best.is_none_or(|(_, b)| s > b) {
            best = Some((k, s));
        }
    }
    match best {
        Some((k, score)) => Some((start + k, EvictionReason::Distance { score })),
        None => {
            // Only reachable with overflowing coordinates: keep the window bounded anyway.
            tracing::warn!("no finite window distance score; evicting the oldest member");
            Some((
                members.len() - 1,
                EvictionReason::Distance { score: f64::NAN },
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vis(ids: &[u32]) -> Visibility {
        Visibility::from_sorted_indices(ids.to_vec()).unwrap()
    }

    #[test]
    fn visibility_from_touched_and_intersections() {
        let v = Visibility::from_touched(&[0, 3, 0, 1, 7]).unwrap();
        assert_eq!(v.indices(), &[1, 3, 4]);
        assert_eq!(v.required_map_len(), 5);
        let w = vis(&[0, 1, 2, 4, 9]);
        assert_eq!(v.intersection_len(&w), 2);
        assert_eq!(w.intersection_len(&v), 2);
        assert!(Visibility::from_sorted_indices(vec![1, 1]).is_err());
        assert!(Visibility::from_sorted_indices(vec![2, 1]).is_err());
    }

    #[test]
    fn overlap_coefficient_closed_form() {
        let a = vis(&[0, 1, 2, 3]);
        let b = vis(&[2, 3, 4, 5, 6, 7]);
        // |a ∩ b| = 2, min(4, 6) = 4.
        assert_eq!(overlap_coefficient(&a, &b), 0.5);
        // A subset overlaps fully.
        assert_eq!(overlap_coefficient(&vis(&[2, 3]), &b), 1.0);
        // Empty sets overlap 0 (the reference's NaN).
        assert_eq!(overlap_coefficient(&Visibility::default(), &b), 0.0);
    }

    #[test]
    fn remap_follows_a_compaction() {
        let mut v = vis(&[0, 2, 3, 5]);
        // Remove 1 and 3: 0->0, 2->1, 4->2, 5->3.
        let new_index = [Some(0), None, Some(1), None, Some(2), Some(3)];
        v.remap(&new_index);
        assert_eq!(v.indices(), &[0, 1, 3]);
    }

    fn members<'a>(xs: &[f64], sets: &'a [Visibility]) -> Vec<WindowMember<'a>> {
        xs.iter()
            .zip(sets)
            .map(|(&x, v)| WindowMember {
                centre: Vector3::new(x, 0.0, 0.0),
                visibility: v,
            })
            .collect()
    }

    #[test]
    fn the_oldest_low_overlap_member_is_evicted() {
        let config = WindowConfig::default();
        // New keyframe sees 0..10. Members (newest first): overlap 0.1 (protected: position 1),
        // 1.0, 0.2, 0.3 (at the cut-off: a candidate), 1.0.
        let sets = [
            vis(&(0..10).collect::<Vec<_>>()),
            vis(&[0, 20, 21, 22, 23, 24, 25, 26, 27, 28]),
            vis(&(1..10).collect::<Vec<_>>()),
            vis(&[0, 1, 30, 31, 32, 33, 34, 35, 36, 37]),
            vis(&[0, 1, 2, 40, 41, 42, 43, 44, 45, 46]),
            vis(&(2..10).collect::<Vec<_>>()),
        ];
        let m = members(&[5.0, 4.0, 3.0, 2.0, 1.0, 0.0], &sets);
        let (k, reason) = select_eviction(&m, true, &config).unwrap();
        assert_eq!(k, 4, "{reason:?}");
        assert_eq!(reason, EvictionReason::LowOverlap { overlap: 0.3 });
        // Before initialisation the cut-off is 0.4: same choice here.
        assert_eq!(select_eviction(&m, false, &config).unwrap().0, 4);
        // Raise member 4's overlap to 0.4: after init, member 3 (0.2) goes; before init (cut-off
        // 0.4) member 4 still goes.
        let mut sets2 = sets.clone();
        sets2[4] = vis(&[0, 1, 2, 3, 40, 41, 42, 43, 44, 45]);
        let m2 = members(&[5.0, 4.0, 3.0, 2.0, 1.0, 0.0], &sets2);
        assert_eq!(select_eviction(&m2, true, &config).unwrap().0, 3);
        assert_eq!(select_eviction(&m2, false, &config).unwrap().0, 4);
    }

    #[test]
    fn a_full_window_evicts_the_redundant_member_by_distance() {
        let config = WindowConfig {
            size: 4,
            ..WindowConfig::default()
        };
        let all = vis(&(0..10).collect::<Vec<_>>());
        // Newest at 10; members 2..5 at 6, 2, 1.9, 0: 2 and 1.9 are nearly duplicates, and the
        // older of the two (1.9) is farther from the newest.
        let xs = [10.0, 8.0, 6.0, 2.0, 1.9, 0.0];
        let sets6 = vec![all; 6];
        let m = members(&xs, &sets6);
        let mut scores = Vec::new();
        let centres: Vec<_> = m.iter().map(|w| w.centre).collect();
        distance_scores(&centres, 2, 1e-6, &mut scores);
        // Closed form for member at 1.9: sqrt(8.1) * (1/4.1 + 1/0.1 + 1/1.9).
        let expected =
            8.1f64.sqrt() * (1.0 / (4.1 + 1e-6) + 1.0 / (0.1 + 1e-6) + 1.0 / (1.9 + 1e-6));
        assert!((scores[2] - expected).abs() < 1e-9 * expected);
        let (k, reason) = select_eviction(&m, true, &config).unwrap();
        assert_eq!(k, 4, "{reason:?} {scores:?}");
        assert!(matches!(reason, EvictionReason::Distance { .. }));
        // Not over size: nothing leaves.
        assert!(select_eviction(&m[..4], true, &config).is_none());
    }

    #[test]
    fn protected_members_are_never_evicted() {
        let config = WindowConfig {
            size: 2,
            ..WindowConfig::default()
        };
        let sets = [vis(&[0]), vis(&[1]), vis(&[2])];
        let m = members(&[0.0, 1.0, 2.0], &sets);
        // Members 0 and 1 have overlap 0 but are protected; member 2 goes.
        assert_eq!(select_eviction(&m, true, &config).unwrap().0, 2);
        assert!(select_eviction(&m[..2], true, &config).is_none());
    }

    #[test]
    fn invalid_configs_name_their_field() {
        let bad = [
            (
                WindowConfig {
                    size: 0,
                    ..Default::default()
                },
                "mapping.window.size",
            ),
            (
                WindowConfig {
                    protected_newest: 0,
                    ..Default::default()
                },
                "mapping.window.protected_newest",
            ),
            (
                WindowConfig {
                    overlap_cutoff: 1.5,
                    ..Default::default()
                },
                "mapping.window.overlap_cutoff",
            ),
            (
                WindowConfig {
                    distance_epsilon: 0.0,
                    ..Default::default()
                },
                "mapping.window.distance_epsilon",
            ),
        ];
        for (c, field) in bad {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        WindowConfig::default().validate().unwrap();
    }
}
