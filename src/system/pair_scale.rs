//! The pointmap prior's scale per pair (the tracker's [`PairScale`]), from the mapping layer's
//! estimators: scale belongs to the map, so it is measured against the map.
//!
//! Two modes ([`PointmapScaleMode`], `mapping.pointmap_scale`):
//! - **`fit`** (default): every pair on its own, the robust fit ([`fit_depth_scale`]) of the
//!   depths of the pair's points in frame a to the map's rendered depth at frame a's pose, on
//!   pixels where the render is opaque (>= 0.95). Nothing is chained, so no error accumulates.
//! - **`chained`** (the paper, eq. 9-10): the [`ChainedScaleMapper`] carries the scale from pair
//!   `(k-2, k-1)` to pair `(k-1, k)` through the points both pairs see (equal track ids, or for
//!   sources without tracks the shared frame's pixel: pair `(k-2, k-1)`'s pixel in b and pair
//!   `(k-1, k)`'s pixel in a, the reference's rule). The chain starts - and restarts after a pair
//!   whose link failed a guard, or after [`MapPairScale::reset`] - with one `fit` against the map;
//!   the paper starts it from the initialisation pair's normalisation, which our initialiser
//!   already put into the map.
//! - **`fixed`** (the ablation without the scale mapper): the first pair's fit, then that scale
//!   for every later pair.
//!
//! A guard that fails (too few samples, too few inliers, too much spread) gives the tracker no
//! scale for that pair (`None`: it has no pointmap prior and falls back as on a failed PnP). The
//! estimators themselves keep the previous value on a failed guard, as the issue asks; it is not
//! handed on because every pair of a two-view or network source has a scale of its own (the
//! geometric source fixes `|t| = 1` per pair), so the previous pair's value would be wrong by the
//! ratio of the two baselines.

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::mapping::{
    ChainedScaleConfig, ChainedScaleMapper, DepthSample, RobustScaleConfig, ScaleEstimate,
    ScalePoint, ScaleVerdict, fit_depth_scale, rendered_depth_at,
};
use crate::pointmap::PairPointmap;
use crate::render::RenderOutput;
use crate::tracking::PairScale;

/// How the pointmap prior's scale is estimated (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointmapScaleMode {
    /// A robust per-pair fit against the map's rendered depth.
    #[default]
    Fit,
    /// The paper's chained scale mapper (eq. 9-10), started from a fit.
    Chained,
    /// The ablation "without the scale mapper" (the paper's Table II): the first pair's fit,
    /// then every pair's points at that one scale, whatever their own.
    Fixed,
}

/// Rendered opacity from which a pixel's rendered depth counts as the map's surface (the
/// tracking issue's 0.95).
const FIT_MIN_OPACITY: f32 = 0.95;
/// Fewest sparse samples for a per-pair fit.
const FIT_MIN_SUPPORT: usize = 20;

/// What the last pair's estimate was (for logs and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairScaleReport {
    /// Whether the estimate chained from the previous pair (`false`: fitted to the map).
    pub chained: bool,
    /// The estimator's outcome.
    pub estimate: ScaleEstimate,
}

/// The [`PairScale`] of the system (module docs).
#[derive(Debug, Clone)]
pub struct MapPairScale {
    mode: PointmapScaleMode,
    fit: RobustScaleConfig,
    chained_config: ChainedScaleConfig,
    /// The running chain; `None` until a fit starts it (and after a failed link).
    chain: Option<ChainedScaleMapper>,
    /// The `fixed` mode's scale, once fitted.
    fixed: Option<f64>,
    /// The previous pair's points, keyed by their id in the previous pair's frame b.
    previous_points: Vec<ScalePoint>,
    last: Option<PairScaleReport>,
    samples: Vec<DepthSample>,
}

impl MapPairScale {
    /// A provider in `mode`; `seed` seeds the chained mapper's pair sampling.
    ///
    /// # Errors
    /// Invalid estimator settings (none with the built-in values).
    pub fn new(mode: PointmapScaleMode, seed: u64) -> Result<Self> {
        let fit = RobustScaleConfig::with_min_support(FIT_MIN_SUPPORT);
        fit.validate("mapping.pointmap_scale.fit")?;
        let chained_config = ChainedScaleConfig {
            seed,
            ..ChainedScaleConfig::default()
        };
        chained_config.validate()?;
        Ok(Self {
            mode,
            fit,
            chained_config,
            chain: None,
            fixed: None,
            previous_points: Vec::new(),
            last: None,
            samples: Vec::new(),
        })
    }

    /// The mode.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn mode(&self) -> PointmapScaleMode {
        self.mode
    }

    /// The last pair's estimate, `None` before the first pair.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn last(&self) -> Option<&PairScaleReport> {
        self.last.as_ref()
    }

    /// Breaks the chain: the next pair does not follow the previous one (the tracker was
    /// re-seeded, restored or placed).
    pub fn reset(&mut self) {
        self.chain = None;
        self.previous_points.clear();
    }

    fn fit_to_map(&mut self, pair: &PairPointmap, render: &RenderOutput) -> ScaleEstimate {
        self.samples.clear();
        for c in &pair.correspondences {
            let Some(p) = c.point_a else { continue };
            let Some(map_depth) =
                rendered_depth_at(&render.depth, &render.opacity, c.pixel_a, FIT_MIN_OPACITY)
            else {
                continue;
            };
            self.samples.push(DepthSample {
                source_depth: p[2],
                map_depth,
                weight: f64::from(c.confidence).max(1e-6),
            });
        }
        fit_depth_scale(&self.samples, f64::NAN, &self.fit)
    }
}

/// The id of a correspondence's point in the frame two consecutive pairs share.
fn shared_id(track_id: Option<u64>, pixel: [f64; 2]) -> Option<u64> {
    if let Some(t) = track_id {
        return Some(t);
    }
    let (x, y) = (pixel[0].round(), pixel[1].round());
    (x >= 0.0 && y >= 0.0 && x < 4.0e9 && y < 4.0e9).then_some(((y as u64) << 32) | x as u64)
}

/// The pair's points keyed by their id in frame `a` (as the current pair) or `b` (as the
/// previous pair of the next step).
fn scale_points(pair: &PairPointmap, in_b: bool) -> Vec<ScalePoint> {
    pair.correspondences
        .iter()
        .filter_map(|c| {
            let point = c.point_a?;
            let id = shared_id(c.track_id, if in_b { c.pixel_b } else { c.pixel_a })?;
            Some(ScalePoint {
                track_id: id,
                point,
                confidence: c.confidence.clamp(1e-6, 1.0),
            })
        })
        .collect()
}

impl PairScale for MapPairScale {
    fn needs_render(&self) -> bool {
        match self.mode {
            PointmapScaleMode::Fit => true,
            PointmapScaleMode::Chained => self.chain.is_none(),
            PointmapScaleMode::Fixed => self.fixed.is_none(),
        }
    }

    fn scale_for(
        &mut self,
        pair: &PairPointmap,
        render_a: Option<&RenderOutput>,
    ) -> Result<Option<f64>> {
        if let (PointmapScaleMode::Fixed, Some(m)) = (self.mode, self.fixed) {
            return Ok(Some(m));
        }
        let chained = self.chain.is_some() && self.mode == PointmapScaleMode::Chained;
        let estimate = if chained {
            let current = scale_points(pair, false);
            let previous = std::mem::take(&mut self.previous_points);
            self.chain.as_mut().map(|c| c.update(&previous, &current))
        } else {
            render_a.map(|r| self.fit_to_map(pair, r))
        };
        let Some(estimate) = estimate else {
            self.last = None;
            return Ok(None);
        };
        self.last = Some(PairScaleReport { chained, estimate });
        let ok = estimate.verdict == ScaleVerdict::Ok;
        if self.mode == PointmapScaleMode::Fixed && ok {
            self.fixed = Some(estimate.scale);
        }
        if self.mode == PointmapScaleMode::Chained {
            if ok {
                if !chained {
                    self.chain = Some(ChainedScaleMapper::new(
                        self.chained_config,
                        estimate.scale,
                    )?);
                }
                self.previous_points = scale_points(pair, true);
            } else {
                self.reset();
            }
        }
        tracing::debug!(
            mode = ?self.mode,
            chained,
            scale = estimate.scale,
            verdict = ?estimate.verdict,
            support = estimate.support,
            inliers = estimate.inliers,
            "pointmap scale"
        );
        Ok(ok.then_some(estimate.scale))
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Vector2, Vector3};

    use super::*;
    use crate::geometry::ransac::Pcg32;
    use crate::geometry::{Intrinsics, Se3, So3};
    use crate::pointmap::Correspondence;

    const W: u32 = 160;
    const H: u32 = 96;

    fn k() -> Intrinsics {
        Intrinsics::new(120.0, 120.0, 79.5, 47.5, W, H).unwrap()
    }

    /// Camera `i` of a forward drive with a slight yaw, world units.
    fn t_cw(i: usize) -> Se3 {
        let r = So3::exp(&Vector3::new(0.0, 0.01 * i as f64, 0.0));
        let c = Vector3::new(0.1 * i as f64, 0.0, 1.0 * i as f64);
        Se3::new(r, -r.act(&c))
    }

    /// World points seen from camera 0 on a pixel grid at depths 4..20 world units, with ids.
    fn scene() -> Vec<(u64, Vector3<f64>)> {
        let mut rng = Pcg32::new(7);
        let t_wc = t_cw(0).inverse();
        let mut out = Vec::new();
        for y in (4..H - 4).step_by(6) {
            for x in (4..W - 4).step_by(6) {
                let z = 4.0 + 16.0 * f64::from(rng.below(1000)) / 1000.0;
                let p = k().unproject(&Vector2::new(f64::from(x), f64::from(y)), z);
                out.push((out.len() as u64, t_wc.transform_point(&p)));
            }
        }
        out
    }

    /// Pair (a, a+1) with points in a's frame in source units: world units times `per_unit`.
    /// `bad` of the points get their depth scaled by 0.4 (outliers).
    fn pair(points: &[(u64, Vector3<f64>)], a: usize, per_unit: f64, bad: f64) -> PairPointmap {
        let (ta, tb) = (t_cw(a), t_cw(a + 1));
        let mut rng = Pcg32::new(a as u64 + 11);
        let correspondences = points
            .iter()
            .filter_map(|(id, p_w)| {
                let pa = ta.transform_point(p_w);
                let pb = tb.transform_point(p_w);
                let ua = k().project(&pa)?;
                let ub = k().project(&pb)?;
                let outlier = f64::from(rng.below(1000)) / 1000.0 < bad;
                let s = if outlier { 0.4 } else { 1.0 } * per_unit;
                Some(Correspondence {
                    pixel_a: [ua.x, ua.y],
                    pixel_b: [ub.x, ub.y],
                    point_a: Some([pa.x * s, pa.y * s, pa.z * s]),
                    confidence: 0.8,
                    track_id: Some(*id),
                })
            })
            .collect();
        PairPointmap {
            correspondences,
            ..PairPointmap::default()
        }
    }

    /// The map at camera `a`, opaque, with depth `map_per_world` x the true depth at every
    /// point's pixel (the map's units are `map_per_world` per world unit).
    fn render(points: &[(u64, Vector3<f64>)], a: usize, map_per_world: f64) -> RenderOutput {
        let mut out = RenderOutput::new(W as usize, H as usize).unwrap();
        out.opacity.data_mut().iter_mut().for_each(|o| *o = 1.0);
        for (_, p_w) in points {
            let pa = t_cw(a).transform_point(p_w);
            if let Some(u) = k().project(&pa) {
                let (x, y) = (u.x.round() as usize, u.y.round() as usize);
                if x < W as usize && y < H as usize {
                    out.depth.set(x, y, 0, (pa.z * map_per_world) as f32);
                }
            }
        }
        out
    }

    /// Map units per source unit of a pair made with `per_unit` when the map has `m` units per
    /// world unit.
    fn truth(per_unit: f64, m: f64) -> f64 {
        m / per_unit
    }

    #[test]
    fn the_fit_recovers_each_pairs_scale_from_the_map_with_30_percent_outliers() {
        let points = scene();
        let mut s = MapPairScale::new(PointmapScaleMode::Fit, 0).unwrap();
        for (a, per_unit) in [(0usize, 0.37), (1, 2.9), (2, 1.0)] {
            assert!(s.needs_render());
            let p = pair(&points, a, per_unit, 0.3);
            let r = render(&points, a, 0.25);
            let got = s.scale_for(&p, Some(&r)).unwrap().expect("a scale");
            let want = truth(per_unit, 0.25);
            assert!((got / want - 1.0).abs() < 0.01, "pair {a}: {got} vs {want}");
            assert!(!s.last().unwrap().chained);
        }
        // Too few samples: the guard gives no scale, never the previous pair's.
        let mut few = pair(&points, 0, 0.37, 0.0);
        few.correspondences.truncate(FIT_MIN_SUPPORT - 1);
        let r = render(&points, 0, 0.25);
        assert_eq!(s.scale_for(&few, Some(&r)).unwrap(), None);
        assert!(matches!(
            s.last().unwrap().estimate.verdict,
            ScaleVerdict::Weak(_)
        ));
        // No render in fit mode: no scale.
        assert_eq!(
            s.scale_for(&pair(&points, 0, 1.0, 0.0), None).unwrap(),
            None
        );
    }

    #[test]
    fn the_chain_carries_the_scale_from_pair_to_pair_and_restarts_from_the_map() {
        let points = scene();
        let mut s = MapPairScale::new(PointmapScaleMode::Chained, 3).unwrap();
        let units = [0.37, 2.9, 1.0, 0.05, 11.0];
        for (a, &per_unit) in units.iter().enumerate() {
            // Only the first pair needs the map; the others chain. 15 % bad points per pair:
            // a link sees ~28 % of its common points corrupt in one of its two pairs.
            assert_eq!(s.needs_render(), a == 0, "pair {a}");
            let p = pair(&points, a, per_unit, 0.15);
            let r = render(&points, a, 0.25);
            let got = s
                .scale_for(&p, s.needs_render().then_some(&r))
                .unwrap()
                .unwrap_or_else(|| panic!("pair {a}: no scale, {:?}", s.last()));
            let want = truth(per_unit, 0.25);
            assert!((got / want - 1.0).abs() < 0.01, "pair {a}: {got} vs {want}");
            assert_eq!(s.last().unwrap().chained, a > 0);
        }
        // A pair with no common points breaks the link: no scale, and the next pair restarts
        // from the map.
        let mut unrelated = pair(&points, 5, 1.0, 0.0);
        for c in &mut unrelated.correspondences {
            c.track_id = c.track_id.map(|t| t + 1_000_000);
        }
        assert_eq!(s.scale_for(&unrelated, None).unwrap(), None);
        assert!(s.needs_render());
        let r = render(&points, 6, 0.25);
        let got = s
            .scale_for(&pair(&points, 6, 4.0, 0.0), Some(&r))
            .unwrap()
            .expect("a scale");
        assert!((got / truth(4.0, 0.25) - 1.0).abs() < 0.01, "{got}");
        assert!(!s.last().unwrap().chained);
        // reset() breaks the chain too.
        s.reset();
        assert!(s.needs_render());
    }

    #[test]
    fn the_fixed_ablation_keeps_the_first_pairs_scale() {
        let points = scene();
        let mut s = MapPairScale::new(PointmapScaleMode::Fixed, 0).unwrap();
        let r = render(&points, 0, 0.25);
        let first = s
            .scale_for(&pair(&points, 0, 0.37, 0.0), Some(&r))
            .unwrap()
            .expect("fit");
        assert!((first / truth(0.37, 0.25) - 1.0).abs() < 0.01, "{first}");
        assert!(!s.needs_render());
        for (a, per_unit) in [(1usize, 2.9), (2, 1.0)] {
            let got = s.scale_for(&pair(&points, a, per_unit, 0.0), None).unwrap();
            assert_eq!(got, Some(first), "pair {a}");
        }
        s.reset();
        assert!(!s.needs_render());
    }

    #[test]
    fn sources_without_tracks_chain_through_the_shared_frames_pixels() {
        let points = scene();
        // Points on exact pixels of frame 1 so that pair (0, 1)'s pixel in b equals pair
        // (1, 2)'s pixel in a, as on a network's grid.
        let t_wc1 = t_cw(1).inverse();
        let grid: Vec<(u64, Vector3<f64>)> = points
            .iter()
            .filter_map(|(id, p_w)| {
                let p1 = t_cw(1).transform_point(p_w);
                let u = k().project(&p1)?;
                let snapped = k().unproject(&Vector2::new(u.x.round(), u.y.round()), p1.z);
                Some((*id, t_wc1.transform_point(&snapped)))
            })
            .collect();
        let strip = |mut p: PairPointmap| {
            p.correspondences.iter_mut().for_each(|c| c.track_id = None);
            p
        };
        let mut s = MapPairScale::new(PointmapScaleMode::Chained, 0).unwrap();
        let r = render(&grid, 0, 2.0);
        let first = s
            .scale_for(&strip(pair(&grid, 0, 0.5, 0.0)), Some(&r))
            .unwrap()
            .expect("fit");
        assert!((first / truth(0.5, 2.0) - 1.0).abs() < 0.01, "{first}");
        let second = s
            .scale_for(&strip(pair(&grid, 1, 3.0, 0.2)), None)
            .unwrap()
            .expect("chained");
        assert!(s.last().unwrap().chained);
        assert!((second / truth(3.0, 2.0) - 1.0).abs() < 0.01, "{second}");
    }
}
