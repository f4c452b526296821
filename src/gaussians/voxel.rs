//! The depth-adaptive voxel hierarchy that subsamples new geometry: one Gaussian per occupied
//! cell, with cells that grow with depth from the inserting camera, so near geometry stays dense
//! and far geometry sparse (the paper's "sparse hierarchical subsampling", sec. III-D; the
//! reference code, `create_pcd_from_dust3r` in OpenGS-SLAM's `gaussian_model.py`, only samples
//! 1/64 of the points at random, with no hierarchy).
//!
//! # The hierarchy
//! Level `l` is a world-aligned grid of cubes of side `finest_cell * 2^l`, so every cell of level
//! `l + 1` is the union of exactly eight cells of level `l` (an implicit octree). A point at depth
//! `z` (camera-frame z of the *inserting* camera, map units) belongs to the finest level whose
//! cell is at least `cell_per_depth * z` wide:
//!
//! `level(z) = max(0, ceil(log2(cell_per_depth * z / finest_cell)))`, clamped to `max_level`,
//!
//! so its cell side lies in `[cell_per_depth z, 2 cell_per_depth z)`: a constant angular size
//! (`cell_per_depth = pixels / fx` makes it a constant footprint in pixels). A uniform level
//! *offset* `o` moves every point `o` levels up (cells `2^o` times wider). [`VoxelHierarchy::subsample`]
//! picks the smallest offset whose occupied cell count fits the caller's limit: "the finest level
//! the budget allows". The count can only fall as `o` grows, because cells nest.
//!
//! # Determinism
//! The result depends only on the multiset of input points, never on their order: points are
//! sorted by (cell, coordinates, colour, weight) before each cell's weighted mean is summed (in
//! f64), and cells are returned in key order.

use crate::error::{Error, Result};

/// Deepest level offered: `2^40` finest cells span any finite scene in f32.
pub const MAX_LEVEL: u8 = 40;

/// The shape of the hierarchy, in map units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelConfig {
    /// Side of a level-0 cell (the finest; also the smallest cell any point gets).
    pub finest_cell: f32,
    /// Target cell side per unit depth (an angle in radians; `pixels / fx` for a footprint of
    /// `pixels` pixels).
    pub cell_per_depth: f32,
    /// Coarsest level, `<=` [`MAX_LEVEL`].
    pub max_level: u8,
}

impl VoxelConfig {
    /// Checks that both lengths are finite and positive and the level is in range.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("voxel finest_cell", self.finest_cell),
            ("voxel cell_per_depth", self.cell_per_depth),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    name,
                    format!("must be finite and > 0, got {v}"),
                ));
            }
        }
        if self.max_level > MAX_LEVEL {
            return Err(Error::invalid(
                "voxel max_level",
                format!("{} exceeds {MAX_LEVEL}", self.max_level),
            ));
        }
        Ok(())
    }
}

/// A cell of the hierarchy: level and integer coordinates (`floor(x / side)` per axis).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VoxelKey {
    /// Level (cell side `finest_cell * 2^level`).
    pub level: u8,
    /// Cell coordinates.
    pub ijk: [i64; 3],
}

/// One input point: world position, colour, a positive weight (e.g. its confidence) and its depth
/// from the inserting camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelPoint {
    /// World position, map units.
    pub position_w: [f32; 3],
    /// Linear RGB.
    pub color: [f32; 3],
    /// Weight in the cell's mean, `> 0`.
    pub weight: f32,
    /// Camera-frame z of the inserting camera, map units, `> 0`.
    pub depth: f32,
}

/// One occupied cell: the weighted mean of its points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelCell {
    /// The cell.
    pub key: VoxelKey,
    /// Side of the cell, map units.
    pub side: f32,
    /// Weighted mean position.
    pub position_w: [f32; 3],
    /// Weighted mean colour.
    pub color: [f32; 3],
    /// Weighted mean depth from the inserting camera.
    pub depth: f32,
    /// Number of points in the cell.
    pub count: u32,
    /// Sum of the points' weights.
    pub weight: f32,
}

/// The result of [`VoxelHierarchy::subsample`].
#[derive(Debug, Clone, PartialEq)]
pub struct Subsample {
    /// Occupied cells in key order (level, then coordinates).
    pub cells: Vec<VoxelCell>,
    /// The level offset that was needed to fit the limit (0: every point at its own level).
    pub level_offset: u8,
    /// Occupied cells at offset 0 (what an unlimited insertion would have produced).
    pub cells_at_finest: usize,
    /// Whether even the coarsest offset exceeded the limit and only the heaviest cells were kept.
    pub truncated: bool,
}

/// The depth-adaptive voxel hierarchy (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelHierarchy {
    config: VoxelConfig,
}

impl VoxelHierarchy {
    /// A hierarchy of the given shape.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] from [`VoxelConfig::validate`].
    pub fn new(config: VoxelConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// Its shape.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn config(&self) -> &VoxelConfig {
        &self.config
    }

    /// Side of a cell of `level`, map units.
    pub fn cell_side(&self, level: u8) -> f32 {
        self.config.finest_cell * (level.min(MAX_LEVEL) as f32).exp2()
    }

    /// The level of a point at depth `depth` before any offset (module docs); non-finite or
    /// non-positive depths get level 0.
    pub fn level_for_depth(&self, depth: f32) -> u8 {
        let ratio = self.config.cell_per_depth * depth / self.config.finest_cell;
        if !(ratio.is_finite() && ratio > 1.0) {
            return if ratio.is_infinite() {
                self.config.max_level
            } else {
                0
            };
        }
        let mut level = ratio.log2().ceil().max(0.0) as u32;
        // log2 in f32 may land one level off at exact powers of two; settle on the definition.
        while level > 0 && self.cell_side_u32(level - 1) >= ratio * self.config.finest_cell {
            level -= 1;
        }
        while self.cell_side_u32(level) < ratio * self.config.finest_cell
            && level < u32::from(MAX_LEVEL)
        {
            level += 1;
        }
        level.min(u32::from(self.config.max_level)) as u8
    }

    fn cell_side_u32(&self, level: u32) -> f32 {
        self.config.finest_cell * (level.min(u32::from(MAX_LEVEL)) as f32).exp2()
    }

    /// The cell containing `p` at `level`, `None` when `p` is not finite or too far out for
    /// 64-bit cell coordinates.
    pub fn key(&self, p: &[f32; 3], level: u8) -> Option<VoxelKey> {
        let side = f64::from(self.cell_side(level));
        let mut ijk = [0i64; 3];
        for (c, &x) in ijk.iter_mut().zip(p) {
            let q = (f64::from(x) / side).floor();
            if !(q.is_finite() && q.abs() < 9.0e15) {
                return None;
            }
            *c = q as i64;
        }
        Some(VoxelKey { level, ijk })
    }

    /// The key of `point` with every level raised by `offset`, `None` for an unusable point.
    fn key_at_offset(&self, point: &VoxelPoint, offset: u8) -> Option<VoxelKey> {
        let level = self
            .level_for_depth(point.depth)
            .saturating_add(offset)
            .min(self.config.max_level);
        self.key(&point.position_w, level)
    }

    /// Number of distinct occupied cells at `offset` (unusable points ignored); `keys` is scratch.
    fn occupied(&self, points: &[VoxelPoint], offset: u8, keys: &mut Vec<VoxelKey>) -> usize {
        keys.clear();
        keys.extend(points.iter().filter_map(|p| self.key_at_offset(p, offset)));
        keys.sort_unstable();
        keys.dedup();
        keys.len()
    }

    /// One cell per occupied cell of the finest offset whose cell count is at most `max_cells`
    /// (module docs). Points that are unusable (a non-finite field, weight or depth `<= 0`) are
    /// skipped. When even the coarsest offset has more than `max_cells` cells, the heaviest
    /// `max_cells` cells (ties broken by key) are kept and `truncated` is set.
    pub fn subsample(&self, points: &[VoxelPoint], max_cells: usize) -> Subsample {
        let usable: Vec<VoxelPoint> = points.iter().copied().filter(usable).collect();
        let mut keys = Vec::with_capacity(usable.len());
        let cells_at_finest = self.occupied(&usable, 0, &mut keys);
        let mut offset = 0u8;
        let mut count = cells_at_finest;
        while count > max_cells && offset < self.config.max_level {
            offset += 1;
            count = self.occupied(&usable, offset, &mut keys);
        }
        let mut cells = self.aggregate(&usable, offset);
        let truncated = cells.len() > max_cells;
        if truncated {
            cells.sort_by(|a, b| b.weight.total_cmp(&a.weight).then(a.key.cmp(&b.key)));
            cells.truncate(max_cells);
            cells.sort_by_key(|c| c.key);
        }
        tracing::debug!(
            points = points.len(),
            usable = usable.len(),
            cells_at_finest,
            level_offset = offset,
            cells = cells.len(),
            truncated,
            "voxel subsample"
        );
        Subsample {
            cells,
            level_offset: offset,
            cells_at_finest,
            truncated,
        }
    }

    /// Weighted means per occupied cell at `offset`, in key order, order independent.
    fn aggregate(&self, points: &[VoxelPoint], offset: u8) -> Vec<VoxelCell> {
        let mut keyed: Vec<(VoxelKey, &VoxelPoint)> = points
            .iter()
            .filter_map(|p| self.key_at_offset(p, offset).map(|k| (k, p)))
            .collect();
        keyed.sort_by(|(ka, a), (kb, b)| ka.cmp(kb).then_with(|| point_order(a, b)));
        let mut cells: Vec<VoxelCell> = Vec::new();
        let mut acc = Acc::default();
        let mut current: Option<VoxelKey> = None;
        for (key, p) in keyed {
            if current != Some(key) {
                if let Some(k) = current {
                    cells.push(acc.finish(k, self.cell_side(k.level)));
                }
                acc = Acc::default();
                current = Some(key);
            }
            acc.add(p);
        }
        if let Some(k) = current {
            cells.push(acc.finish(k, self.cell_side(k.level)));
        }
        cells
    }
}

fn usable(p: &VoxelPoint) -> bool {
    p.position_w.iter().chain(&p.color).all(|v| v.is_finite())
        && p.weight.is_finite()
        && p.weight > 0.0
        && p.depth.is_finite()
        && p.depth > 0.0
}

/// A total order on points (by every field's bits as `total_cmp`), so equal multisets sort alike.
fn point_order(a: &VoxelPoint, b: &VoxelPoint) -> std::cmp::Ordering {
    let fa = a
        .position_w
        .iter()
        .chain(&a.color)
        .chain([&a.weight, &a.depth]);
    let fb = b
        .position_w
        .iter()
        .chain(&b.color)
        .chain([&b.weight, &b.depth]);
    for (x, y) in fa.zip(fb) {
        let o = x.total_cmp(y);
        if o.is_ne() {
            return o;
        }
    }
    std::cmp::Ordering::Equal
}

#[derive(Default)]
struct Acc {
    w: f64,
    p: [f64; 3],
    c: [f64; 3],
    z: f64,
    n: u32,
}

impl Acc {
    fn add(&mut self, q: &VoxelPoint) {
        let w = f64::from(q.weight);
        self.w += w;
        for k in 0..3 {
            self.p[k] += w * f64::from(q.position_w[k]);
            self.c[k] += w * f64::from(q.color[k]);
        }
        self.z += w * f64::from(q.depth);
        self.n = self.n.saturating_add(1);
    }

    fn finish(&self, key: VoxelKey, side: f32) -> VoxelCell {
        let inv = 1.0 / self.w;
        VoxelCell {
            key,
            side,
            position_w: self.p.map(|v| (v * inv) as f32),
            color: self.c.map(|v| (v * inv) as f32),
            depth: (self.z * inv) as f32,
            count: self.n,
            weight: self.w as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn hierarchy() -> VoxelHierarchy {
        VoxelHierarchy::new(VoxelConfig {
            finest_cell: 0.01,
            cell_per_depth: 0.02,
            max_level: 20,
        })
        .unwrap()
    }

    fn pt(p: [f32; 3], depth: f32) -> VoxelPoint {
        VoxelPoint {
            position_w: p,
            color: [0.5; 3],
            weight: 1.0,
            depth,
        }
    }

    #[test]
    fn cell_side_brackets_the_target_footprint() {
        let h = hierarchy();
        // Near points stay at the finest level.
        assert_eq!(h.level_for_depth(0.1), 0);
        assert_eq!(h.level_for_depth(0.5), 0); // target 0.01 = finest exactly
        for depth in [0.51f32, 0.9, 1.0, 3.7, 10.0, 55.0, 400.0] {
            let l = h.level_for_depth(depth);
            let target = 0.02 * depth;
            let side = h.cell_side(l);
            assert!(side >= target * (1.0 - 1e-6), "{depth}: {side} < {target}");
            assert!(
                side < 2.0 * target * (1.0 + 1e-6),
                "{depth}: {side} >= 2x{target}"
            );
        }
        // Doubling the depth moves one level up.
        assert_eq!(h.level_for_depth(6.0), h.level_for_depth(3.0) + 1);
        // Clamp and garbage.
        assert_eq!(h.level_for_depth(1e30), 20);
        assert_eq!(h.level_for_depth(f32::NAN), 0);
        assert_eq!(h.level_for_depth(-3.0), 0);
    }

    #[test]
    fn levels_nest_and_one_cell_holds_one_output() {
        let h = hierarchy();
        let p = [1.234f32, -0.77, 5.5];
        let fine = h.key(&p, 3).unwrap();
        let coarse = h.key(&p, 4).unwrap();
        for k in 0..3 {
            assert_eq!(fine.ijk[k].div_euclid(2), coarse.ijk[k]);
        }
        // Forty points inside one level-0 cell (depth 0.2: level 0) give one cell.
        let pts: Vec<_> = (0..40)
            .map(|i| pt([0.001 + 0.0002 * i as f32, 0.005, 0.009], 0.2))
            .collect();
        let s = h.subsample(&pts, usize::MAX);
        assert_eq!(s.cells.len(), 1);
        assert_eq!(s.cells[0].count, 40);
        assert!((s.cells[0].position_w[0] - (0.001 + 0.0002 * 19.5)).abs() < 1e-6);
    }

    #[test]
    fn near_geometry_is_dense_and_far_sparse() {
        // Two 8 m x 8 m walls sampled alike, 2.5 m and 40 m from the camera: the target cells
        // are 0.05 and 0.8 wide, so levels 3 (0.08) and 7 (1.28): 16x wider far cells and about
        // 256x fewer of them (fewer whole cells fit the far wall, hence the range).
        let h = hierarchy();
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in 0..200 {
                let (x, y) = (8.0 * i as f32 / 200.0, 8.0 * j as f32 / 200.0);
                pts.push(pt([x, y, 2.5], 2.5));
                pts.push(pt([x + 20.0, y, 40.0], 40.0));
            }
        }
        assert_eq!(h.level_for_depth(2.5), 3);
        assert_eq!(h.level_for_depth(40.0), 7);
        let s = h.subsample(&pts, usize::MAX);
        let near = s.cells.iter().filter(|c| c.depth < 10.0).count();
        let far = s.cells.len() - near;
        assert_eq!(near, 100 * 100);
        let ratio = near as f64 / far as f64;
        assert!((120.0..=260.0).contains(&ratio), "near {near}, far {far}");
        assert_eq!(s.level_offset, 0);
        assert!(!s.truncated);
        // Every cell's mean lies inside its cell.
        for c in &s.cells {
            let k = h.key(&c.position_w, c.key.level).unwrap();
            assert_eq!(k, c.key);
        }
    }

    #[test]
    fn limit_picks_the_finest_fitting_offset() {
        let h = hierarchy();
        let mut rng = SplitMix64::from_state(3);
        let pts: Vec<_> = (0..5000)
            .map(|_| {
                pt(
                    [
                        rng.uniform_f32() * 4.0,
                        rng.uniform_f32() * 4.0,
                        3.0 + rng.uniform_f32(),
                    ],
                    3.0,
                )
            })
            .collect();
        let all = h.subsample(&pts, usize::MAX);
        let limit = all.cells.len() / 5;
        let s = h.subsample(&pts, limit);
        assert!(s.cells.len() <= limit);
        assert!(s.level_offset >= 1);
        assert_eq!(s.cells_at_finest, all.cells.len());
        // One offset finer would not have fitted.
        let mut keys = Vec::new();
        assert!(h.occupied(&pts, s.level_offset - 1, &mut keys) > limit);
        // Counts never grow with the offset.
        let counts: Vec<_> = (0..8).map(|o| h.occupied(&pts, o, &mut keys)).collect();
        assert!(counts.windows(2).all(|w| w[1] <= w[0]), "{counts:?}");
        // Weight is conserved.
        let w: f32 = s.cells.iter().map(|c| c.weight).sum();
        assert!((w - 5000.0).abs() < 1e-2);
    }

    #[test]
    fn result_is_independent_of_input_order() {
        let h = hierarchy();
        let mut rng = SplitMix64::from_state(11);
        let mut pts: Vec<_> = (0..3000)
            .map(|_| VoxelPoint {
                position_w: [
                    rng.uniform_f32() * 2.0,
                    rng.uniform_f32(),
                    1.0 + 6.0 * rng.uniform_f32(),
                ],
                color: [rng.uniform_f32(), rng.uniform_f32(), rng.uniform_f32()],
                weight: 0.1 + rng.uniform_f32(),
                depth: 1.0 + 6.0 * rng.uniform_f32(),
            })
            .collect();
        let a = h.subsample(&pts, 700);
        pts.reverse();
        let n = pts.len();
        for i in 0..n {
            let j = (i * 7919) % n;
            pts.swap(i, j);
        }
        let b = h.subsample(&pts, 700);
        assert_eq!(a, b);
    }

    #[test]
    fn bad_points_are_skipped_and_tiny_limits_truncate() {
        let h = hierarchy();
        let mut pts = vec![
            pt([f32::NAN, 0.0, 1.0], 1.0),
            pt([0.0, 0.0, 1.0], -1.0),
            pt([0.0, 0.0, 1.0], f32::INFINITY),
            VoxelPoint {
                weight: 0.0,
                ..pt([0.0, 0.0, 1.0], 1.0)
            },
            pt([1e30, 0.0, 1.0], 0.1),
        ];
        assert!(h.subsample(&pts, 10).cells.is_empty());
        // Points 1000 km apart stay distinct even at the coarsest offset: keep the heaviest.
        pts.clear();
        for i in 0..5 {
            let mut p = pt([i as f32 * 1.0e6, 0.0, 1.0], 1.0);
            p.weight = 1.0 + i as f32;
            pts.push(p);
        }
        let s = h.subsample(&pts, 2);
        assert!(s.truncated);
        assert_eq!(s.cells.len(), 2);
        let mut w: Vec<_> = s.cells.iter().map(|c| c.weight).collect();
        w.sort_by(f32::total_cmp);
        assert_eq!(w, vec![4.0, 5.0]);
        assert!(h.subsample(&pts, 0).cells.is_empty());
        assert!(
            VoxelHierarchy::new(VoxelConfig {
                finest_cell: 0.0,
                ..*h.config()
            })
            .is_err()
        );
    }
}
