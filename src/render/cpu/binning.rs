//! Tiles and their sorted Gaussian lists.
//!
//! Work is split by *band*: one row of 16x16 tiles. A band owns the sorted lists of its tiles and
//! every scratch buffer its forward and backward need, so bands run in parallel with no shared
//! mutable state but the per-Gaussian touch counters (integer atomics: order-free) and the
//! slot-position table (each slot written by exactly one band).
//!
//! Order inside a tile: the total order of the 64-bit key `depth_bits << 32 | index`, where
//! `depth_bits` is the bit pattern of the camera-space `z` as an `f32` (positive, since
//! `z > near >= 0`, so its bits sort like its value) and `index` the Gaussian's map index. With
//! the tile id as the most significant part this is the order (tile, depth, index) the GPU
//! backend reproduces with its depth-then-stable-tile sort.
//!
//! Which tiles: those of the 3-sigma rectangle ([`BinningRule::ThreeSigma`], 3DGS's `getRect`)
//! in which the opacity-aware footprint, widened to the GPU backend's margins, holds a pixel
//! ([`BinningRule::Footprint`], the default). Compositing visits only the footprint's pixels
//! ([`TileEntry::window`]), so a Gaussian binned to a tile where that window is empty does
//! nothing there: the forward
//! multiplies by exactly 1 and adds exact zeros, the backward's splat gradient for that tile is
//! exactly zero (a sum from +0 of +-0 terms), and dropping such tiles changes no output bit
//! (only the list positions, consistently in the forward and the backward).
//!
//! Slots: Gaussian `i` touches `rect.count()` tiles; its `k`-th tile in row-major order within
//! its rectangle is slot `offsets[i] + k`, and `pos_of_slot[slot]` is its position in that tile
//! band's key list. The backward sums a Gaussian's per-tile gradients in slot order, a fixed order
//! whatever the thread count.

use std::sync::atomic::{AtomicU32, Ordering};

use super::composite::{RasterParams, TileEntry};
use super::float::Float;
use super::projection::{Rect, SplatGrad};
use crate::render::TILE_SIZE;

/// Which tiles a Gaussian is binned to (see the module documentation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum BinningRule {
    /// The tiles of the 3-sigma rectangle where the footprint window holds a pixel.
    #[default]
    Footprint,
    /// Every tile of the 3-sigma rectangle (3DGS's `getRect`): the reference the tests and the
    /// benchmark compare against.
    ThreeSigma,
}

/// The tiles of `rect` (3-sigma) holding an integer pixel of `[mean - extent, mean + extent]`
/// per axis inside an image of `size = [width, height]` pixels; an empty rectangle when there
/// is none. Computed with the operations of [`TileEntry::window`] (monotone in the extent), so
/// with `extent` at least the footprint's (`composite::binning_extent`) it keeps every tile in
/// which `window` is not empty.
pub(crate) fn footprint_tiles<F: Float>(
    rect: Rect,
    mean: [F; 2],
    extent: [F; 2],
    size: [usize; 2],
) -> Rect {
    let tile = TILE_SIZE as usize;
    let axis = |t0: u16, t1: u16, m: F, ext: F, pixels: usize| -> Option<(u16, u16)> {
        let (lo, hi) = (m - ext, m + ext);
        let n = F::from_f64(pixels as f64);
        // `window`'s emptiness tests (`!(lo < n)` also catches NaN).
        if !(lo < n) || !(hi >= F::ZERO) || hi < lo {
            return None;
        }
        // First and last pixel in range: `ceil(lo)` may be `n` (then there is none).
        let p0 = lo.ceil().max(F::ZERO).to_f64() as usize;
        let p1 = hi.floor().min(n - F::ONE).to_f64() as usize;
        if p0 > p1 {
            return None;
        }
        let a = t0.max((p0 / tile) as u16);
        let b = t1.min((p1 / tile + 1) as u16);
        (a < b).then_some((a, b))
    };
    match (
        axis(rect.x0, rect.x1, mean[0], extent[0], size[0]),
        axis(rect.y0, rect.y1, mean[1], extent[1], size[1]),
    ) {
        (Some((x0, x1)), Some((y0, y1))) => Rect { x0, x1, y0, y1 },
        _ => Rect::default(),
    }
}

/// Rows `d(u, v, A, B, C, z) / d tau` of one Gaussian (the normal equations' per-Gaussian
/// twist rows, kept per tile in [`Band::ne_rows`]).
pub(crate) type PoseRows<F> = [[F; 6]; 6];

/// Upper triangle of a symmetric 6x6 matrix, row by row ([`Band::hessian`]).
pub(crate) type Sym6 = [f64; 21];

/// One row of tiles and its buffers (reused across frames: no allocation after warm-up).
#[derive(Debug, Default)]
pub(crate) struct Band<F> {
    /// Tile row index.
    pub row: usize,
    /// `keys[tile_start[tx]..tile_start[tx + 1]]` is tile `tx`'s sorted list.
    pub tile_start: Vec<u32>,
    /// Sort keys (`depth_bits << 32 | index`) of all tiles of the band, tile by tile.
    pub keys: Vec<u64>,
    /// Binning scratch: (tile x, key) in Gaussian order.
    pairs: Vec<(u16, u64)>,
    /// Binning scratch: scatter cursors.
    cursor: Vec<u32>,
    /// Compositing scratch: the current tile's Gaussians.
    pub entries: Vec<TileEntry<F>>,
    /// Compositing scratch: per-pixel state of the current tile.
    pub pix: PixelScratch<F>,
    /// Forward and backward scratch, one per tile of the band: the tiles composite in parallel.
    pub work: Vec<TileWork<F>>,
    /// Backward (full request): per key, the splat gradient from this tile's pixels.
    pub entry_grads: Vec<SplatGrad<F>>,
    /// Backward: this band's part of `dL/dtau`.
    pub pose: [f64; 6],
    /// Backward: this band's part of `dL/dbackground`.
    pub background: [f64; 3],
    /// Normal equations scratch: the current tile's per-Gaussian twist rows.
    pub ne_rows: Vec<PoseRows<F>>,
    /// Normal equations scratch: per pixel of the tile, `d output / d tau` per channel.
    pub ne_jac: Vec<[[F; 6]; 5]>,
    /// Normal equations scratch: per pixel of the tile, the channel weights.
    pub ne_w: Vec<[F; 5]>,
    /// Normal equations: this band's part of `J^T W J` (upper triangle).
    pub hessian: Sym6,
}

/// One tile's compositing scratch. A band keeps one per tile so that its tiles composite in
/// parallel (bands alone are too few to keep the threads busy: 6 at KITTI's quarter size, of
/// unequal cost), and every reduction over tiles runs afterwards in tile order, as before, so
/// the results do not depend on which thread ran which tile.
#[derive(Debug, Default)]
pub(crate) struct TileWork<F> {
    /// The tile's Gaussians, front to back.
    pub entries: Vec<TileEntry<F>>,
    /// Per-pixel state: after a forward, the tile's composited result.
    pub pix: PixelScratch<F>,
    /// Backward: per entry, the splat gradient from the tile's pixels.
    pub acc: Vec<SplatGrad<F>>,
    /// Pixel-Gaussian pairs the tile's last forward or backward visited.
    pub pairs: u64,
}

impl<F: Float> TileWork<F> {
    /// Gathers the Gaussians of the sorted tile list `keys` into `entries`.
    #[inline]
    pub fn gather(&mut self, keys: &[u64], raster: &[RasterParams<F>]) {
        self.entries.clear();
        self.entries.extend(
            keys.iter()
                .map(|&key| TileEntry::new(&raster[key_index(key)])),
        );
    }
}

/// Per-pixel state of one tile while compositing it Gaussian by Gaussian, structure of arrays
/// (index `(y - y_tile) * TILE_SIZE + (x - x_tile)`), so row loops vectorise.
#[derive(Debug, Default)]
pub(crate) struct PixelScratch<F> {
    /// Transmittance.
    pub t: Vec<F>,
    /// Forward: colour so far; backward: `S`, the colour composited behind the current entry.
    pub c: [Vec<F>; 3],
    /// Forward: depth so far; backward: the depth composited behind the current entry.
    pub d: Vec<F>,
    /// Entries up to the last composited one (backward: 0 where the upstream is zero).
    pub n: Vec<u32>,
    /// Forward: 1 once compositing stopped.
    pub done: Vec<u32>,
    /// Backward: upstream colour, depth and opacity gradients, final transmittance.
    pub gc: [Vec<F>; 3],
    pub gd: Vec<F>,
    pub go: Vec<F>,
    pub t_final: Vec<F>,
}

impl<F: Float> PixelScratch<F> {
    /// Sizes every array for one tile.
    pub fn ensure(&mut self) {
        let n = (crate::render::TILE_SIZE * crate::render::TILE_SIZE) as usize;
        if self.t.len() != n {
            for v in [
                &mut self.t,
                &mut self.d,
                &mut self.gd,
                &mut self.go,
                &mut self.t_final,
            ]
            .into_iter()
            .chain(&mut self.c)
            .chain(&mut self.gc)
            {
                v.resize(n, F::ZERO);
            }
            self.n.resize(n, 0);
            self.done.resize(n, 0);
        }
    }
}

/// The key range of tile `tx` given the band's `tile_start`.
#[inline]
pub(crate) fn tile_range(tile_start: &[u32], tx: usize) -> std::ops::Range<usize> {
    tile_start[tx] as usize..tile_start[tx + 1] as usize
}

/// The sort key of Gaussian `index` at camera depth `z > 0`.
#[inline]
pub(crate) fn sort_key<F: Float>(z: F, index: usize) -> u64 {
    (u64::from(z.to_f32().to_bits()) << 32) | index as u64
}

/// The Gaussian index of a sort key.
#[inline]
pub(crate) fn key_index(key: u64) -> usize {
    (key & 0xffff_ffff) as usize
}

impl<F: Float> Band<F> {
    /// Number of tiles in the band.
    pub fn tiles(&self) -> usize {
        self.tile_start.len().saturating_sub(1)
    }

    /// The key range of tile `tx`.
    #[inline]
    pub fn tile_range(&self, tx: usize) -> std::ops::Range<usize> {
        tile_range(&self.tile_start, tx)
    }

    /// One [`TileWork`] per tile (kept, with their buffers, across frames).
    pub fn ensure_work(&mut self) {
        let tiles = self.tiles();
        if self.work.len() < tiles {
            self.work.resize_with(tiles, TileWork::default);
        }
    }

    /// Builds the band's sorted per-tile lists and records each entry's slot position.
    pub fn bin(
        &mut self,
        row: usize,
        tiles_x: usize,
        rects: &[Rect],
        raster: &[RasterParams<F>],
        offsets: &[u32],
        pos_of_slot: &[AtomicU32],
    ) {
        self.row = row;
        self.pairs.clear();
        let y = row as u16;
        for (i, r) in rects.iter().enumerate() {
            if r.y0 <= y && y < r.y1 {
                let key = sort_key(raster[i].depth, i);
                for tx in r.x0..r.x1 {
                    self.pairs.push((tx, key));
                }
            }
        }
        // Counting sort by tile (stable: keys stay in index order), then sort each tile by key.
        self.tile_start.clear();
        self.tile_start.resize(tiles_x + 1, 0);
        for &(tx, _) in &self.pairs {
            self.tile_start[tx as usize + 1] += 1;
        }
        for t in 0..tiles_x {
            self.tile_start[t + 1] += self.tile_start[t];
        }
        self.cursor.clear();
        self.cursor.extend_from_slice(&self.tile_start[..tiles_x]);
        self.keys.clear();
        self.keys.resize(self.pairs.len(), 0);
        for &(tx, key) in &self.pairs {
            let c = &mut self.cursor[tx as usize];
            self.keys[*c as usize] = key;
            *c += 1;
        }
        for tx in 0..tiles_x {
            let range = self.tile_range(tx);
            let list = &mut self.keys[range.clone()];
            list.sort_unstable();
            for (p, &key) in list.iter().enumerate() {
                let i = key_index(key);
                let r = rects[i];
                let k = (row as u32 - u32::from(r.y0)) * r.width() + (tx as u32 - u32::from(r.x0));
                pos_of_slot[(offsets[i] + k) as usize]
                    .store((range.start + p) as u32, Ordering::Relaxed);
            }
        }
    }

    /// Gathers tile `tx`'s Gaussians into `entries`; returns the key range.
    #[inline]
    pub fn gather(&mut self, tx: usize, raster: &[RasterParams<F>]) -> std::ops::Range<usize> {
        let range = self.tile_range(tx);
        self.entries.clear();
        for &key in &self.keys[range.clone()] {
            self.entries.push(TileEntry::new(&raster[key_index(key)]));
        }
        range
    }
}
