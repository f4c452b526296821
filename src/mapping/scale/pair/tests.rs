use nalgebra::{Vector2, Vector3};

use super::*;
use crate::geometry::{Intrinsics, Se3, So3};
use crate::pointmap::Correspondence;
use crate::rng::Pcg32;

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
    let mut s = PairScaleEstimator::new(PointmapScaleMode::Fit, 0).unwrap();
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
    let mut s = PairScaleEstimator::new(PointmapScaleMode::Chained, 3).unwrap();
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
    let mut s = PairScaleEstimator::new(PointmapScaleMode::Fixed, 0).unwrap();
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
    let mut s = PairScaleEstimator::new(PointmapScaleMode::Chained, 0).unwrap();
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
