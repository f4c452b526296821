//! The geometry on the network's pointmaps: the change of frame between the two runs of a pair
//! (Umeyama), DUSt3R's focal estimate (Weiszfeld), and reciprocal nearest neighbours in 3D.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::umeyama::align_sim3;

/// Point `i` of a row-major `N x 3` buffer.
pub(crate) fn point(pts: &[f32], i: usize) -> Vector3<f64> {
    Vector3::new(
        f64::from(pts[3 * i]),
        f64::from(pts[3 * i + 1]),
        f64::from(pts[3 * i + 2]),
    )
}

/// A rigid map `p -> R p + t` between two camera frames, at the source frame's scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FrameChange {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl FrameChange {
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }
}

/// The frame change taking points of the frame of `src` to the frame of `dst`, where `src[i]`
/// and `dst[i]` are the same pixel's point predicted by two runs (each at its own scale). With
/// the similarity `dst ~ s R src + t` (Umeyama) the map is `p -> R p + t / s`: the rotation and
/// the translation of the camera change, kept at `src`'s scale. Uses every `stride`-th pixel whose
/// two confidences reach `min_conf`. Errors ([`Error::Degenerate`]) with too few or degenerate
/// points.
pub(crate) fn frame_change(
    src: &[f32],
    src_conf: &[f32],
    dst: &[f32],
    dst_conf: &[f32],
    min_conf: f32,
    stride: usize,
) -> Result<FrameChange> {
    let n = src_conf.len().min(dst_conf.len());
    let mut s = Vec::new();
    let mut d = Vec::new();
    for i in (0..n).step_by(stride.max(1)) {
        if src_conf[i] >= min_conf && dst_conf[i] >= min_conf {
            let (ps, pd) = (point(src, i), point(dst, i));
            if ps.iter().chain(pd.iter()).all(|v| v.is_finite()) {
                s.push(ps);
                d.push(pd);
            }
        }
    }
    if s.len() < 3 {
        return Err(Error::degenerate(
            "dust3r frame change",
            format!("{} confident pixels in both runs (need 3)", s.len()),
        ));
    }
    let sim = align_sim3(&s, &d)?;
    Ok(FrameChange {
        rotation: *sim.rotation.matrix(),
        translation: sim.translation / sim.scale,
    })
}

/// DUSt3R's focal from a pointmap in its own camera frame (`estimate_focal_knowing_depth`,
/// `focal_mode = "weiszfeld"`): with the principal point `pp` fixed, the focal minimising
/// `sum |f (x/z, y/z) - (pixel - pp)|` over the pixels with `z > 0`, by the L2 solution then 10
/// re-weighted (Weiszfeld) iterations. `pts` is row-major `H x W x 3` of a `width`-wide grid.
/// `(x/z, y/z)` of a point and its pixel relative to the principal point.
type Ray = ([f64; 2], [f64; 2]);

pub(crate) fn weiszfeld_focal(pts: &[f32], width: usize, pp: [f64; 2]) -> Result<f64> {
    let n = pts.len() / 3;
    let mut rays = Vec::with_capacity(n);
    for i in 0..n {
        let p = point(pts, i);
        if p.z > 0.0 && p.iter().all(|v| v.is_finite()) {
            let (x, y) = ((i % width) as f64 - pp[0], (i / width) as f64 - pp[1]);
            rays.push(([p.x / p.z, p.y / p.z], [x, y]));
        }
    }
    let solve = |weight: &dyn Fn(&Ray) -> f64| {
        let (mut num, mut den) = (0.0, 0.0);
        for r in &rays {
            let w = weight(r);
            num += w * (r.0[0] * r.1[0] + r.0[1] * r.1[1]);
            den += w * (r.0[0] * r.0[0] + r.0[1] * r.0[1]);
        }
        num / den
    };
    let mut f = solve(&|_| 1.0);
    for _ in 0..10 {
        let fk = f;
        f = solve(&|(xz, px)| {
            let d = ((px[0] - fk * xz[0]).powi(2) + (px[1] - fk * xz[1]).powi(2)).sqrt();
            1.0 / d.max(1e-8)
        });
    }
    if !(f.is_finite() && f > 0.0) {
        return Err(Error::degenerate(
            "dust3r focal estimate",
            format!("{} usable pixels gave focal {f}", rays.len()),
        ));
    }
    Ok(f)
}

/// Points bucketed in a uniform grid of cubes of side `cell`: the points sorted by cube, and
/// each occupied cube's range in that order.
struct PointGrid {
    cell: f64,
    sorted: Vec<u32>,
    cubes: HashMap<[i64; 3], (u32, u32)>,
}

impl PointGrid {
    fn key(cell: f64, p: &Vector3<f64>) -> [i64; 3] {
        [
            (p.x / cell).floor() as i64,
            (p.y / cell).floor() as i64,
            (p.z / cell).floor() as i64,
        ]
    }

    fn new(points: &[(u32, Vector3<f64>)], cell: f64) -> Self {
        let mut keyed: Vec<([i64; 3], u32)> = points
            .iter()
            .map(|(i, p)| (Self::key(cell, p), *i))
            .collect();
        keyed.sort_unstable();
        let mut cubes = HashMap::new();
        let mut start = 0usize;
        while start < keyed.len() {
            let k = keyed[start].0;
            let end = start + keyed[start..].partition_point(|(kk, _)| *kk == k);
            cubes.insert(k, (start as u32, end as u32));
            start = end;
        }
        Self {
            cell,
            sorted: keyed.into_iter().map(|(_, i)| i).collect(),
            cubes,
        }
    }

    /// The nearest point to `q` within `cell` (all such points lie in the 27 cubes around it).
    fn nearest(&self, q: &Vector3<f64>, pts: &[f32]) -> Option<(u32, f64)> {
        let k = Self::key(self.cell, q);
        let mut best: Option<(u32, f64)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(&(s, e)) = self.cubes.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) else {
                        continue;
                    };
                    for &i in &self.sorted[s as usize..e as usize] {
                        let d = (point(pts, i as usize) - q).norm_squared();
                        if d <= self.cell * self.cell && best.is_none_or(|(_, bd)| d < bd) {
                            best = Some((i, d));
                        }
                    }
                }
            }
        }
        best
    }
}

/// Reciprocal nearest neighbours between the points of two grids in one frame (`pts_a`, `pts_b`
/// row-major `N x 3`), among the pixels whose confidence reaches `min_conf`, at most `radius`
/// apart: `(i, j)` with `j` the nearest confident b point of `i` and `i` the nearest of `j`.
/// Only every `stride`-th pixel of a is a candidate (b is searched in full).
pub(crate) fn reciprocal_matches(
    pts_a: &[f32],
    conf_a: &[f32],
    pts_b: &[f32],
    conf_b: &[f32],
    min_conf: f32,
    radius: f64,
    stride: usize,
) -> Vec<(usize, usize)> {
    let usable = |pts: &[f32], conf: &[f32]| -> Vec<(u32, Vector3<f64>)> {
        conf.iter()
            .enumerate()
            .filter(|(i, c)| **c >= min_conf && point(pts, *i).iter().all(|v| v.is_finite()))
            .map(|(i, _)| (i as u32, point(pts, i)))
            .collect()
    };
    let (ua, ub) = (usable(pts_a, conf_a), usable(pts_b, conf_b));
    if ua.is_empty() || ub.is_empty() || !(radius.is_finite() && radius > 0.0) {
        return Vec::new();
    }
    let (ga, gb) = (PointGrid::new(&ua, radius), PointGrid::new(&ub, radius));
    let stride = stride.max(1);
    ua.par_iter()
        .filter(|(i, _)| (*i as usize).is_multiple_of(stride))
        .filter_map(|(i, p)| {
            let (j, _) = gb.nearest(p, pts_b)?;
            let (back, _) = ga.nearest(&point(pts_b, j as usize), pts_a)?;
            (back == *i).then_some((*i as usize, j as usize))
        })
        .collect()
}

/// Median distance between the points of horizontally adjacent confident pixels: the sampling
/// step of the pointmap, from which the matching radius is set.
pub(crate) fn median_step(pts: &[f32], conf: &[f32], width: usize, min_conf: f32) -> Option<f64> {
    let mut d: Vec<f64> = (0..conf.len().saturating_sub(1))
        .step_by(7)
        .filter(|&i| (i + 1) % width != 0 && conf[i] >= min_conf && conf[i + 1] >= min_conf)
        .map(|i| (point(pts, i + 1) - point(pts, i)).norm())
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;

    /// A fronto-parallel-ish surface seen by a camera of focal `f` centred on a `w x h` grid.
    fn pointmap(w: usize, h: usize, f: f64, pp: [f64; 2]) -> Vec<f32> {
        let mut pts = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let z = 4.0 + 0.01 * x as f64 - 0.005 * y as f64;
                pts.extend([
                    ((x as f64 - pp[0]) / f * z) as f32,
                    ((y as f64 - pp[1]) / f * z) as f32,
                    z as f32,
                ]);
            }
        }
        pts
    }

    #[test]
    fn weiszfeld_recovers_the_focal_of_a_clean_pointmap() {
        let (w, h) = (64, 48);
        let pp = [(w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0];
        let pts = pointmap(w, h, 57.3, pp);
        let f = weiszfeld_focal(&pts, w, pp).expect("focal");
        assert!((f - 57.3).abs() < 1e-3, "{f}");
        assert!(weiszfeld_focal(&[0.0; 9], 3, pp).is_err());
    }

    #[test]
    fn frame_change_keeps_the_source_scale() {
        let (w, h) = (20, 10);
        let src = pointmap(w, h, 30.0, [10.0, 5.0]);
        let r = So3::exp(&Vector3::new(0.02, -0.1, 0.05));
        let t = Vector3::new(0.3, -0.1, 0.2);
        let s = 2.5;
        let dst: Vec<f32> = (0..w * h)
            .flat_map(|i| {
                let q = r.act(&point(&src, i)) * s + t;
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        let conf = vec![5.0; w * h];
        let fc = frame_change(&src, &conf, &dst, &conf, 3.0, 1).expect("frame change");
        assert!((fc.rotation - r.matrix()).norm() < 1e-5);
        assert!((fc.translation - t / s).norm() < 1e-5);
        let low = vec![1.0; w * h];
        assert!(frame_change(&src, &low, &dst, &conf, 3.0, 1).is_err());
    }

    #[test]
    fn reciprocal_matches_pair_the_same_points() {
        // b is a shuffled, slightly perturbed copy of a, plus an unconfident point.
        let a: Vec<f32> = (0..50)
            .flat_map(|i| [i as f32, (i % 7) as f32, 3.0])
            .collect();
        let perm: Vec<usize> = (0..50).map(|i| (i * 17) % 50).collect();
        let mut b: Vec<f32> = perm
            .iter()
            .flat_map(|&i| [a[3 * i] + 0.01, a[3 * i + 1], 3.0])
            .collect();
        b.extend([0.0, 0.0, 3.0]);
        let (ca, mut cb) = (vec![5.0; 50], vec![5.0; 51]);
        cb[50] = 1.0;
        let m = reciprocal_matches(&a, &ca, &b, &cb, 3.0, 0.5, 1);
        assert_eq!(m.len(), 50);
        for (i, j) in m {
            assert_eq!(perm[j], i);
        }
        let step = median_step(&a, &ca, 50, 3.0).expect("step");
        assert!((1.0..2.0).contains(&step), "{step}");
    }
}
