//! Exact ray casting against analytic primitives (triangles, oriented boxes, vertical capped
//! cylinders, spheres) through a bounding-volume hierarchy. Everything is f64: depth is ground
//! truth.

use nalgebra::Vector3;

/// A ray `origin + t * dir`, `dir` of unit length.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Ray {
    pub origin: Vector3<f64>,
    pub dir: Vector3<f64>,
}

/// Barycentric slack of the triangle test (see [`Shape::intersect`]).
const EDGE_SLACK: f64 = 1e-9;

/// An analytic primitive.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Shape {
    /// Triangle `v0, v0 + e1, v0 + e2`.
    Triangle {
        v0: Vector3<f64>,
        e1: Vector3<f64>,
        e2: Vector3<f64>,
    },
    /// Oriented box: centre, orthonormal axes, half extents along them. Seen from outside only.
    Box {
        centre: Vector3<f64>,
        axes: [Vector3<f64>; 3],
        half: Vector3<f64>,
    },
    /// Capped cylinder with a vertical (world z) axis from `base` up by `height`.
    Cylinder {
        base: Vector3<f64>,
        radius: f64,
        height: f64,
    },
    /// Sphere (seen from outside only).
    Sphere { centre: Vector3<f64>, radius: f64 },
}

/// Where a ray met a primitive: distance and primitive-specific parameters (triangle:
/// barycentrics of v1 and v2; box: the point in box coordinates; cylinder and sphere: the point
/// relative to the base or centre) and which face (box: 2 * axis + (1 if the + side); cylinder:
/// 0 side, 1 top, 2 bottom; sphere: 0).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ShapeHit {
    pub t: f64,
    pub param: Vector3<f64>,
    pub face: u8,
}

impl Shape {
    /// The nearest intersection with `t` in `(t_min, t_max)`.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<ShapeHit> {
        match *self {
            Shape::Triangle { v0, e1, e2 } => {
                // Moller-Trumbore.
                let p = ray.dir.cross(&e2);
                let det = e1.dot(&p);
                // Parallel (or degenerate): no hit. Near-parallel rays give huge a, b, rejected
                // below.
                if det == 0.0 || !det.is_finite() {
                    return None;
                }
                let inv = 1.0 / det;
                let s = ray.origin - v0;
                let a = s.dot(&p) * inv;
                // The small slack makes neighbouring triangles overlap along shared edges, so no
                // ray can slip between them through rounding (the nearer hit wins anyway).
                if !(-EDGE_SLACK..=1.0 + EDGE_SLACK).contains(&a) {
                    return None;
                }
                let q = s.cross(&e1);
                let b = ray.dir.dot(&q) * inv;
                if b < -EDGE_SLACK || a + b > 1.0 + EDGE_SLACK {
                    return None;
                }
                let t = e2.dot(&q) * inv;
                (t > t_min && t < t_max).then(|| ShapeHit {
                    t,
                    param: Vector3::new(a, b, 0.0),
                    face: 0,
                })
            }
            Shape::Box { centre, axes, half } => {
                let rel = ray.origin - centre;
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                let mut face0 = 0u8;
                for k in 0..3 {
                    let o = axes[k].dot(&rel);
                    let d = axes[k].dot(&ray.dir);
                    if d.abs() < 1e-300 {
                        if o.abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let (mut a, mut b) = ((-half[k] - o) / d, (half[k] - o) / d);
                    // Entering through the - face when moving in +, else through the + face.
                    let mut f = 2 * k as u8;
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                        f += 1;
                    }
                    if a > t0 {
                        t0 = a;
                        face0 = f;
                    }
                    t1 = t1.min(b);
                }
                if t0 > t1 || t0 <= t_min || t0 >= t_max {
                    return None;
                }
                let p = rel + ray.dir * t0;
                Some(ShapeHit {
                    t: t0,
                    param: Vector3::new(axes[0].dot(&p), axes[1].dot(&p), axes[2].dot(&p)),
                    face: face0,
                })
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let o = ray.origin - base;
                let d = ray.dir;
                let mut best: Option<ShapeHit> = None;
                let mut consider = |t: f64, face: u8| {
                    if t > t_min && t < t_max && best.is_none_or(|b| t < b.t) {
                        best = Some(ShapeHit {
                            t,
                            param: o + d * t,
                            face,
                        });
                    }
                };
                // Side: |o_xy + t d_xy| = r.
                let a = d.x * d.x + d.y * d.y;
                if a > 1e-300 {
                    let b = o.x * d.x + o.y * d.y;
                    let c = o.x * o.x + o.y * o.y - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        // Numerically stable pair of roots.
                        let q = -(b + b.signum() * sq);
                        for t in [q / a, if q != 0.0 { c / q } else { f64::NAN }] {
                            let z = o.z + d.z * t;
                            if t.is_finite() && (0.0..=height).contains(&z) {
                                consider(t, 0);
                            }
                        }
                    }
                }
                // Caps.
                if d.z.abs() > 1e-300 {
                    for (z, face) in [(height, 1u8), (0.0, 2u8)] {
                        let t = (z - o.z) / d.z;
                        let (x, y) = (o.x + d.x * t, o.y + d.y * t);
                        if x * x + y * y <= radius * radius {
                            consider(t, face);
                        }
                    }
                }
                best
            }
            Shape::Sphere { centre, radius } => {
                // |o + t d|^2 = r^2 with |d| = 1; the nearer root (the ray starts outside).
                let o = ray.origin - centre;
                let b = o.dot(&ray.dir);
                let c = o.norm_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                (t > t_min && t < t_max).then(|| ShapeHit {
                    t,
                    param: o + ray.dir * t,
                    face: 0,
                })
            }
        }
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        match *self {
            Shape::Triangle { v0, e1, e2 } => {
                let (v1, v2) = (v0 + e1, v0 + e2);
                (v0.inf(&v1).inf(&v2), v0.sup(&v1).sup(&v2))
            }
            Shape::Box { centre, axes, half } => {
                let ext = Vector3::from_fn(|r, _| {
                    (0..3).map(|k| axes[k][r].abs() * half[k]).sum::<f64>()
                });
                (centre - ext, centre + ext)
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => (
                base - Vector3::new(radius, radius, 0.0),
                base + Vector3::new(radius, radius, height),
            ),
            Shape::Sphere { centre, radius } => (
                centre - Vector3::repeat(radius),
                centre + Vector3::repeat(radius),
            ),
        }
    }
}

/// A node of the hierarchy: a leaf when `count > 0` (primitives `order[first..first + count]`),
/// else an interior node whose children are `index + 1` and `first`.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: Vector3<f64>,
    max: Vector3<f64>,
    first: u32,
    count: u32,
}

/// Leaves hold at most this many primitives.
const LEAF_SIZE: usize = 4;
/// Bins of the surface-area-heuristic split.
const SAH_BINS: usize = 16;
/// Below this depth nodes split by the SAH; deeper ones by the median, which halves the set.
const SAH_MAX_DEPTH: usize = 48;
/// Traversal stack depth: a tree has depth below SAH_MAX_DEPTH + log2(n) + 1 < STACK for any n
/// that fits in memory, and the traversal pushes at most one node per level.
const STACK: usize = 128;

/// A bounding-volume hierarchy over a set of shapes (binned SAH splits).
#[derive(Debug, Clone)]
pub(crate) struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

impl Bvh {
    /// Builds the hierarchy. Deterministic: the same shapes give the same tree.
    pub fn build(shapes: &[Shape]) -> Self {
        let bounds: Vec<(Vector3<f64>, Vector3<f64>)> = shapes.iter().map(Shape::bounds).collect();
        let centroids: Vec<Vector3<f64>> = bounds.iter().map(|(a, b)| (a + b) * 0.5).collect();
        let mut order: Vec<u32> = (0..shapes.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * shapes.len() / LEAF_SIZE + 1);
        if !shapes.is_empty() {
            Self::build_node(&bounds, &centroids, &mut order, 0, 0, &mut nodes);
        }
        Self { nodes, order }
    }

    fn build_node(
        bounds: &[(Vector3<f64>, Vector3<f64>)],
        centroids: &[Vector3<f64>],
        order: &mut [u32],
        offset: usize,
        depth: usize,
        nodes: &mut Vec<Node>,
    ) -> usize {
        let mut min = Vector3::repeat(f64::INFINITY);
        let mut max = Vector3::repeat(f64::NEG_INFINITY);
        let mut cmin = min;
        let mut cmax = max;
        for &i in order.iter() {
            let (a, b) = bounds[i as usize];
            min = min.inf(&a);
            max = max.sup(&b);
            cmin = cmin.inf(&centroids[i as usize]);
            cmax = cmax.sup(&centroids[i as usize]);
        }
        let index = nodes.len();
        nodes.push(Node {
            min,
            max,
            first: offset as u32,
            count: order.len() as u32,
        });
        let extent = cmax - cmin;
        if order.len() <= LEAF_SIZE || extent.max() <= 0.0 {
            return index;
        }
        let sah = if depth < SAH_MAX_DEPTH {
            Self::sah_split(bounds, centroids, order, &cmin, &extent)
        } else {
            None
        };
        let mid = match sah {
            Some(mid) => mid,
            None => {
                // Median split on the widest axis: halves the set, which bounds the depth.
                let axis = extent.imax();
                let mid = order.len() / 2;
                // Total order (centroid, then index): the split never depends on sort internals.
                order.select_nth_unstable_by(mid, |&a, &b| {
                    centroids[a as usize][axis]
                        .total_cmp(&centroids[b as usize][axis])
                        .then(a.cmp(&b))
                });
                mid
            }
        };
        let (left, right) = order.split_at_mut(mid);
        Self::build_node(bounds, centroids, left, offset, depth + 1, nodes);
        let right_index =
            Self::build_node(bounds, centroids, right, offset + mid, depth + 1, nodes);
        nodes[index].first = right_index as u32;
        nodes[index].count = 0;
        index
    }

    /// Binned surface-area-heuristic split: partitions `order` and returns the size of the left
    /// part, or `None` when no binned split beats keeping one side empty.
    fn sah_split(
        bounds: &[(Vector3<f64>, Vector3<f64>)],
        centroids: &[Vector3<f64>],
        order: &mut [u32],
        cmin: &Vector3<f64>,
        extent: &Vector3<f64>,
    ) -> Option<usize> {
        fn area(min: &Vector3<f64>, max: &Vector3<f64>) -> f64 {
            let d = (max - min).map(|x| x.max(0.0));
            d.x * d.y + d.y * d.z + d.z * d.x
        }
        let bin_of = |i: u32, axis: usize| -> usize {
            let f = (centroids[i as usize][axis] - cmin[axis]) / extent[axis];
            ((f * SAH_BINS as f64) as usize).min(SAH_BINS - 1)
        };
        let mut best: Option<(f64, usize, usize)> = None;
        for axis in 0..3 {
            if extent[axis] <= 0.0 {
                continue;
            }
            let empty = (
                Vector3::repeat(f64::INFINITY),
                Vector3::repeat(f64::NEG_INFINITY),
            );
            let mut bins = [(empty, 0usize); SAH_BINS];
            for &i in order.iter() {
                let b = &mut bins[bin_of(i, axis)];
                let (lo, hi) = bounds[i as usize];
                b.0 = (b.0.0.inf(&lo), b.0.1.sup(&hi));
                b.1 += 1;
            }
            // Sweep: cost of splitting after bin k = A(L) n(L) + A(R) n(R).
            let mut right_area = [0.0; SAH_BINS];
            let mut right_count = [0usize; SAH_BINS];
            let (mut acc, mut cnt) = (empty, 0usize);
            for k in (1..SAH_BINS).rev() {
                acc = (acc.0.inf(&bins[k].0.0), acc.1.sup(&bins[k].0.1));
                cnt += bins[k].1;
                right_area[k] = area(&acc.0, &acc.1);
                right_count[k] = cnt;
            }
            let (mut acc, mut cnt) = (empty, 0usize);
            for k in 0..SAH_BINS - 1 {
                acc = (acc.0.inf(&bins[k].0.0), acc.1.sup(&bins[k].0.1));
                cnt += bins[k].1;
                let rc = right_count[k + 1];
                if cnt == 0 || rc == 0 {
                    continue;
                }
                let cost = area(&acc.0, &acc.1) * cnt as f64 + right_area[k + 1] * rc as f64;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, k));
                }
            }
        }
        let (_, axis, k) = best?;
        // Stable partition: bins 0..=k to the left, keeping the input order on each side.
        let (left, right): (Vec<u32>, Vec<u32>) =
            order.iter().partition(|&&i| bin_of(i, axis) <= k);
        let mid = left.len();
        order[..mid].copy_from_slice(&left);
        order[mid..].copy_from_slice(&right);
        Some(mid)
    }

    /// Entry distance of the ray into a node's box, if it enters before `t_max`.
    fn enter(
        node: &Node,
        origin: &Vector3<f64>,
        inv_dir: &Vector3<f64>,
        t_max: f64,
    ) -> Option<f64> {
        let (mut t0, mut t1) = (0.0f64, t_max);
        for k in 0..3 {
            if inv_dir[k].is_infinite() {
                // Parallel to this slab: inside it or never (also avoids 0 * inf = NaN when the
                // origin lies on a slab plane, which would drop the node).
                if origin[k] < node.min[k] || origin[k] > node.max[k] {
                    return None;
                }
                continue;
            }
            let a = (node.min[k] - origin[k]) * inv_dir[k];
            let b = (node.max[k] - origin[k]) * inv_dir[k];
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t0 <= t1).then_some(t0)
    }

    /// The nearest hit with `t > t_min`: the primitive's index and the hit.
    pub fn closest(&self, shapes: &[Shape], ray: &Ray, t_min: f64) -> Option<(usize, ShapeHit)> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv_dir = ray.dir.map(|d| 1.0 / d);
        let mut best: Option<(usize, ShapeHit)> = None;
        let mut t_max = f64::INFINITY;
        let mut stack = [0u32; STACK];
        let mut sp = 0usize;
        let mut node_index = 0usize;
        loop {
            let node = &self.nodes[node_index];
            if node.count > 0 {
                let first = node.first as usize;
                for &pi in &self.order[first..first + node.count as usize] {
                    if let Some(h) = shapes[pi as usize].intersect(ray, t_min, t_max) {
                        t_max = h.t;
                        best = Some((pi as usize, h));
                    }
                }
            } else {
                let (l, r) = (node_index + 1, node.first as usize);
                let tl = Self::enter(&self.nodes[l], &ray.origin, &inv_dir, t_max);
                let tr = Self::enter(&self.nodes[r], &ray.origin, &inv_dir, t_max);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (l, r) } else { (r, l) };
                        // At most one push per tree level: see STACK.
                        stack[sp] = far as u32;
                        sp += 1;
                        node_index = near;
                        continue;
                    }
                    (Some(_), None) => {
                        node_index = l;
                        continue;
                    }
                    (None, Some(_)) => {
                        node_index = r;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            // Pop the next node that may still hold a closer hit.
            loop {
                if sp == 0 {
                    return best;
                }
                sp -= 1;
                let n = stack[sp] as usize;
                if Self::enter(&self.nodes[n], &ray.origin, &inv_dir, t_max).is_some() {
                    node_index = n;
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synthetic::texture::{hash2, unit};

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray {
            origin: Vector3::from(o),
            dir: Vector3::from(d).normalize(),
        }
    }

    #[test]
    fn triangle_hit_matches_closed_form() {
        // The triangle (0,0,5), (2,0,5), (0,2,5): the plane z = 5.
        let tri = Shape::Triangle {
            v0: Vector3::new(0.0, 0.0, 5.0),
            e1: Vector3::new(2.0, 0.0, 0.0),
            e2: Vector3::new(0.0, 2.0, 0.0),
        };
        let r = ray([0.0, 0.0, 0.0], [0.5, 0.25, 5.0]);
        let h = tri.intersect(&r, 1e-9, f64::INFINITY).expect("hit");
        let expected = Vector3::<f64>::new(0.5, 0.25, 5.0).norm();
        assert!((h.t - expected).abs() < 1e-12);
        assert!((h.param.x - 0.25).abs() < 1e-12 && (h.param.y - 0.125).abs() < 1e-12);
        assert!(
            tri.intersect(&ray([0.0; 3], [2.0, 2.0, 5.0]), 1e-9, 1e9)
                .is_none()
        );
        assert!(
            tri.intersect(&ray([0.0; 3], [0.5, 0.25, -5.0]), 1e-9, 1e9)
                .is_none()
        );
        assert!(tri.intersect(&r, 1e-9, 1.0).is_none(), "t_max respected");
    }

    #[test]
    fn sphere_hit_matches_closed_form() {
        let sp = Shape::Sphere {
            centre: Vector3::new(0.0, 0.0, 10.0),
            radius: 2.0,
        };
        let h = sp
            .intersect(&ray([0.0; 3], [0.0, 0.0, 1.0]), 1e-9, 1e9)
            .expect("hit");
        assert!(
            (h.t - 8.0).abs() < 1e-12 && (h.param - Vector3::new(0.0, 0.0, -2.0)).norm() < 1e-12
        );
        // Tangent at 2 m off-axis: a ray at 2.01 m misses, at 1.99 m hits.
        assert!(
            sp.intersect(&ray([2.01, 0.0, 0.0], [0.0, 0.0, 1.0]), 1e-9, 1e9)
                .is_none()
        );
        assert!(
            sp.intersect(&ray([1.99, 0.0, 0.0], [0.0, 0.0, 1.0]), 1e-9, 1e9)
                .is_some()
        );
        assert!(
            sp.intersect(&ray([0.0; 3], [0.0, 0.0, -1.0]), 1e-9, 1e9)
                .is_none(),
            "behind"
        );
        let (lo, hi) = sp.bounds();
        assert_eq!((lo.z, hi.z), (8.0, 12.0));
    }

    #[test]
    fn box_hit_matches_closed_form_and_rotation() {
        let c = std::f64::consts::FRAC_1_SQRT_2;
        // A 2 x 4 x 6 box at (10, 0, 0), rotated 45 degrees about z.
        let b = Shape::Box {
            centre: Vector3::new(10.0, 0.0, 0.0),
            axes: [
                Vector3::new(c, c, 0.0),
                Vector3::new(-c, c, 0.0),
                Vector3::new(0.0, 0.0, 1.0),
            ],
            half: Vector3::new(1.0, 2.0, 3.0),
        };
        // Along world x the ray meets the rotated face whose normal is (+-c, -c): a corner-ish
        // entry at x = 10 - d where the first face is reached. Check against the slab form done
        // by hand: in box coordinates the ray is o' = (-10c, 10c, 0), d' = (c, -c, 0).
        let r = ray([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]);
        let h = b.intersect(&r, 1e-9, f64::INFINITY).expect("hit");
        // Slab x': t in [(-1 + 10c)/c, (1 + 10c)/c]; slab y': t in [(10c - 2)/c, (10c + 2)/c].
        let expected = ((10.0 * c - 1.0) / c).max((10.0 * c - 2.0) / c);
        assert!((h.t - expected).abs() < 1e-12, "{} vs {expected}", h.t);
        assert_eq!(h.face, 0, "entered through the -x' face");
        assert!((h.param.x + 1.0).abs() < 1e-12);
        assert!(
            b.intersect(&ray([0.0; 3], [0.0, 1.0, 0.0]), 1e-9, 1e9)
                .is_none()
        );
        assert!(
            b.intersect(&ray([10.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 1e-9, 1e9)
                .is_none(),
            "seen from outside only"
        );
    }

    #[test]
    fn cylinder_hit_matches_closed_form() {
        let cyl = Shape::Cylinder {
            base: Vector3::new(5.0, 0.0, -1.0),
            radius: 0.5,
            height: 4.0,
        };
        let h = cyl
            .intersect(&ray([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 1e-9, 1e9)
            .expect("side");
        assert!((h.t - 4.5).abs() < 1e-12 && h.face == 0);
        // From above, straight down onto the top cap at z = 3.
        let h = cyl
            .intersect(&ray([5.1, 0.1, 10.0], [0.0, 0.0, -1.0]), 1e-9, 1e9)
            .expect("cap");
        assert!((h.t - 7.0).abs() < 1e-12 && h.face == 1);
        // Oblique ray through the side: |(t cos a, 0.3)| = 0.5 relative to the axis.
        let h = cyl
            .intersect(&ray([0.0, 0.3, 0.0], [1.0, 0.0, 0.0]), 1e-9, 1e9)
            .expect("side");
        assert!((h.t - (5.0 - 0.4)).abs() < 1e-12);
        // Passing above it misses.
        assert!(
            cyl.intersect(&ray([0.0, 0.0, 3.5], [1.0, 0.0, 0.0]), 1e-9, 1e9)
                .is_none()
        );
    }

    #[test]
    fn axis_parallel_rays_on_box_planes_still_hit() {
        // A grid of unit triangles at z = 0 whose node boxes have faces at integer x and y; rays
        // straight down through those integer coordinates lie on slab planes (0 * inf).
        let mut shapes = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let v0 = Vector3::new(f64::from(i), f64::from(j), 0.0);
                for (e1, e2) in [((1.0, 0.0), (1.0, 1.0)), ((1.0, 1.0), (0.0, 1.0))] {
                    shapes.push(Shape::Triangle {
                        v0,
                        e1: Vector3::new(e1.0, e1.1, 0.0),
                        e2: Vector3::new(e2.0, e2.1, 0.0),
                    });
                }
            }
        }
        let bvh = Bvh::build(&shapes);
        for i in 0..=40 {
            for j in 0..=40 {
                let (x, y) = (f64::from(i) * 0.5, f64::from(j) * 0.5);
                let r = Ray {
                    origin: Vector3::new(x, y, 5.0),
                    dir: Vector3::new(0.0, 0.0, -1.0),
                };
                let hit = bvh.closest(&shapes, &r, 1e-9);
                assert!(
                    hit.is_some_and(|h| (h.1.t - 5.0).abs() < 1e-12),
                    "miss at ({x}, {y})"
                );
            }
        }
    }

    #[test]
    fn bvh_agrees_with_brute_force() {
        let mut shapes = Vec::new();
        for i in 0..600i64 {
            let r = |k: i64| unit(hash2(9, i, k)) * 40.0 - 20.0;
            let v0 = Vector3::new(r(0), r(1), r(2));
            match i % 3 {
                0 => shapes.push(Shape::Triangle {
                    v0,
                    e1: Vector3::new(r(3), r(4), r(5)) * 0.1,
                    e2: Vector3::new(r(6), r(7), r(8)) * 0.1,
                }),
                1 => {
                    let a = Vector3::new(r(3), r(4), r(5)).normalize();
                    let b = a.cross(&Vector3::new(0.3, 0.5, 0.8)).normalize();
                    shapes.push(Shape::Box {
                        centre: v0,
                        axes: [a, b, a.cross(&b)],
                        half: Vector3::new(0.5, 0.3, 0.7),
                    });
                }
                _ => shapes.push(Shape::Cylinder {
                    base: v0,
                    radius: 0.3,
                    height: 2.0,
                }),
            }
        }
        let bvh = Bvh::build(&shapes);
        let mut hits = 0;
        for j in 0..3000i64 {
            let r = |k: i64| unit(hash2(10, j, k)) * 2.0 - 1.0;
            let ry = ray([r(0) * 30.0, r(1) * 30.0, r(2) * 30.0], [r(3), r(4), r(5)]);
            let fast = bvh.closest(&shapes, &ry, 1e-9);
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ry, 1e-9, f64::INFINITY).map(|h| (i, h)))
                .min_by(|a, b| a.1.t.total_cmp(&b.1.t));
            match (fast, brute) {
                (Some(a), Some(b)) => {
                    assert_eq!(a.0, b.0);
                    assert_eq!(a.1.t, b.1.t);
                    hits += 1;
                }
                (None, None) => {}
                (a, b) => panic!("ray {j}: bvh {a:?} vs brute {b:?}"),
            }
        }
        assert!(
            hits > 150,
            "too few hits ({hits}) for a meaningful comparison"
        );
    }
}
