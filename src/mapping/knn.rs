//! Exact k-nearest-neighbour distances over a 3D point set, with an implicit k-d tree
//! (`O(n log n)` build, about `O(log n)` per query): what the reference initial-scale rule
//! (`0.1 x RMS distance to the 3 nearest neighbours`, the reference's `create_pcd_from_dust3r`) needs
//! for thousands of new points per keyframe. The reference's `distCUDA2` is approximate (Morton
//! boxes); this one is exact, which the tests check against brute force.

/// Most neighbours a query may ask for.
pub const MAX_K: usize = 16;

/// For each point, the mean squared distance to its `k` nearest *other* points (fewer when the
/// set has fewer than `k + 1` points; `None` for a lone point). `k` is clamped to
/// `1..=MAX_K`. Non-finite points get `None` and are never anyone's neighbour.
pub fn mean_sq_knn_distance(points: &[[f32; 3]], k: usize) -> Vec<Option<f32>> {
    let k = k.clamp(1, MAX_K);
    let mut idx: Vec<u32> = (0..points.len() as u32)
        .filter(|&i| points[i as usize].iter().all(|v| v.is_finite()))
        .collect();
    let mut axes = vec![0u8; idx.len()];
    build(points, &mut idx, &mut axes);
    let tree = Tree {
        points,
        idx: &idx,
        axes: &axes,
    };
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if !p.iter().all(|v| v.is_finite()) {
                return None;
            }
            let mut best = Best::new(k);
            tree.query(0, idx.len(), p, i as u32, &mut best);
            best.mean()
        })
        .collect()
}

struct Tree<'a> {
    points: &'a [[f32; 3]],
    idx: &'a [u32],
    axes: &'a [u8],
}

/// Arranges `idx` so that every range's middle element splits it on the axis of its largest
/// extent (recorded in `axes` at the middle position).
fn build(points: &[[f32; 3]], idx: &mut [u32], axes: &mut [u8]) {
    if idx.len() <= 1 {
        return;
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in idx.iter() {
        let p = &points[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let axis = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0);
    let mid = idx.len() / 2;
    idx.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis]
            .total_cmp(&points[b as usize][axis])
            .then(a.cmp(&b))
    });
    axes[mid] = axis as u8;
    let (left, right) = idx.split_at_mut(mid);
    let (al, ar) = axes.split_at_mut(mid);
    build(points, left, al);
    build(points, &mut right[1..], &mut ar[1..]);
}

impl Tree<'_> {
    fn query(&self, lo: usize, hi: usize, q: &[f32; 3], skip: u32, best: &mut Best) {
        if lo >= hi {
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let i = self.idx[mid];
        let p = &self.points[i as usize];
        if i != skip {
            let d2: f32 = (0..3).map(|a| (p[a] - q[a]).powi(2)).sum();
            best.push(d2);
        }
        if hi - lo == 1 {
            return;
        }
        let axis = usize::from(self.axes[mid]);
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.query(near.0, near.1, q, skip, best);
        // Strict: a point at exactly the current k-th distance would not enter the list anyway,
        // and this keeps duplicate-heavy sets from visiting every duplicate.
        if diff * diff < best.worst() {
            self.query(far.0, far.1, q, skip, best);
        }
    }
}

/// The `k` smallest squared distances seen, ascending.
struct Best {
    d: [f32; MAX_K],
    len: usize,
    k: usize,
}

impl Best {
    fn new(k: usize) -> Self {
        Self {
            d: [f32::INFINITY; MAX_K],
            len: 0,
            k,
        }
    }

    fn worst(&self) -> f32 {
        if self.len < self.k {
            f32::INFINITY
        } else {
            self.d[self.k - 1]
        }
    }

    fn push(&mut self, d2: f32) {
        if d2 >= self.worst() {
            return;
        }
        let mut j = self.len.min(self.k - 1);
        while j > 0 && self.d[j - 1] > d2 {
            self.d[j] = self.d[j - 1];
            j -= 1;
        }
        self.d[j] = d2;
        self.len = (self.len + 1).min(self.k);
    }

    fn mean(&self) -> Option<f32> {
        (self.len > 0).then(|| self.d[..self.len].iter().sum::<f32>() / self.len as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[[f32; 3]], k: usize) -> Vec<Option<f32>> {
        points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut d: Vec<f32> = points
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, q)| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum())
                    .collect();
                d.sort_by(f32::total_cmp);
                d.truncate(k);
                (!d.is_empty()).then(|| d.iter().sum::<f32>() / d.len() as f32)
            })
            .collect()
    }

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed;
        let mut f = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        // A street-like mix: a dense plane, a wall and scattered far points, with duplicates.
        (0..n)
            .map(|i| match i % 4 {
                0 => [f() * 10.0, 0.0, f() * 30.0],
                1 => [5.0, -f() * 4.0, f() * 30.0],
                2 => [f() * 100.0, f() * 50.0, f() * 200.0],
                _ => [1.0, 1.0, 1.0],
            })
            .collect()
    }

    #[test]
    fn matches_brute_force() {
        for (n, k) in [(1usize, 3usize), (2, 3), (4, 3), (2000, 3), (1500, 7)] {
            let pts = cloud(n, n as u64);
            let a = mean_sq_knn_distance(&pts, k);
            let b = brute(&pts, k);
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                match (x, y) {
                    (Some(x), Some(y)) => {
                        assert!(
                            (x - y).abs() <= 1e-5 * y.max(1e-6),
                            "{n} {k} #{i}: {x} vs {y}"
                        )
                    }
                    (None, None) => {}
                    _ => panic!("{n} {k} #{i}: {x:?} vs {y:?}"),
                }
            }
        }
    }

    #[test]
    fn ten_thousand_points_are_fast_and_nan_is_skipped() {
        let mut pts = cloud(10_000, 9);
        pts[17] = [f32::NAN, 0.0, 0.0];
        let t = std::time::Instant::now();
        let d = mean_sq_knn_distance(&pts, 3);
        let dt = t.elapsed();
        println!("3-NN of 10k points: {:.1} ms", dt.as_secs_f64() * 1e3);
        assert!(d[17].is_none());
        assert!(d.iter().enumerate().all(|(i, v)| i == 17 || v.is_some()));
        // Brute force would be 1e8 distance evaluations; the tree needs far under a second.
        assert!(dt.as_secs_f64() < 1.0);
    }
}
