//! The CPU reference rasterizer: parallel over bands of tiles (rayon), `f32` in production, the
//! same code instantiated in `f64` for the tests' finite differences.
//!
//! A forward runs: projection (parallel over Gaussians) -> slot offsets (a prefix sum) ->
//! binning and per-tile sort (parallel over bands of 16-pixel rows) -> compositing (parallel
//! over the tiles of every band). A backward runs the tiles in reverse compositing order, then,
//! per band and tile by tile, either chains each tile's splat gradients to the twist and sums
//! those per band ([`GradientRequest::Pose`]; the normal-equations request adds a forward-mode
//! pass for `J^T W J`) or sums each Gaussian's
//! per-tile splat gradients in slot order and chains them to its parameters
//! ([`GradientRequest::All`]). Every floating-point reduction has a fixed order, so results are
//! bit-identical for any thread count.
//!
//! Compositing is Gaussian-major within a tile (each Gaussian over the pixels of its footprint,
//! with per-pixel state; per pixel the same operations in the same order as a per-pixel loop),
//! in branch-free row loops that the compiler vectorises. In `f32` the splat's `exp` is a
//! polynomial (relative error below 3e-7); `f64` uses the standard one.
//!
//! Every buffer lives in the instance and is reused: after the first frame of a given size and
//! map size, a forward or backward allocates nothing (the per-band lists grow only when a frame
//! needs more than any before it).
//!
//! Invalid Gaussians (non-finite parameters or covariance, quaternion norm <= 1e-12; a
//! log-scale of -inf counts as non-finite) are culled: radius 0, no pixels, zero gradients,
//! counted in [`RenderStats::culled_invalid`].

// Negated comparisons are deliberate throughout: `!(x > y)` is true for NaN, which is how the
// checks reject non-finite values. Index loops mirror the subscripts of the maths they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

mod backward;
mod binning;
mod composite;
mod float;
mod forward;
mod kernel;
mod normal_equations;
mod projection;
mod source;

#[cfg(test)]
mod tests;

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use self::backward::{BandMode, PixelInputs};
use self::binning::Band;
pub use self::binning::BinningRule;
use self::binning::PoseRows;
use self::composite::RasterParams;
use self::float::Float;
use self::forward::BandPixels;
pub use self::kernel::CpuKernel;
use self::normal_equations::WeightInputs;
use self::projection::{CameraF, GeomParams, Projected, Rect, SPLAT_GRAD_LEN};
use self::source::GaussianSource;
use super::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
    RenderStats, TILE_SIZE, no_forward_error,
};
use crate::error::{Error, Result};
use crate::gaussians::GaussianMap;

/// Per-Gaussian status after projection.
const VISIBLE: u8 = 0;
const OUTSIDE: u8 = 1;
const INVALID: u8 = 2;

/// Gaussians per chunk of the per-Gaussian backward (fixed, so the twist sums have a fixed
/// order).
const REDUCE_CHUNK: usize = 512;

/// Output planes of a forward, each `width * height` (colour: 3 planes, planar).
pub(crate) struct Planes<'a, F> {
    pub color: &'a mut [F],
    pub depth: &'a mut [F],
    pub opacity: &'a mut [F],
}

/// Per-pixel inputs of a backward (upstream gradients or weights), planar slices (colour: 3
/// planes).
#[derive(Clone, Copy, Default)]
pub(crate) struct UpstreamPlanes<'a, F> {
    pub color: Option<&'a [F]>,
    pub depth: Option<&'a [F]>,
    pub opacity: Option<&'a [F]>,
}

impl<'a, F> UpstreamPlanes<'a, F> {
    /// Checks the lengths against `npix` pixels (`prefix` names the inputs in the error).
    fn check_len(&self, npix: usize, prefix: &str) -> Result<()> {
        for (name, img, want) in [
            ("color", self.color, 3 * npix),
            ("depth", self.depth, npix),
            ("opacity", self.opacity, npix),
        ] {
            if let Some(img) = img
                && img.len() != want
            {
                return Err(Error::size_mismatch(
                    format!("{prefix}{name}"),
                    want,
                    img.len(),
                ));
            }
        }
        Ok(())
    }

    /// The colour planes (lengths checked).
    fn color_planes(&self, npix: usize) -> [Option<&'a [F]>; 3] {
        match self.color {
            Some(c) => {
                let (r, rest) = c.split_at(npix);
                let (g, b) = rest.split_at(npix);
                [Some(r), Some(g), Some(b)]
            }
            None => [None; 3],
        }
    }
}

/// A backward request in the engine's scalar type (see [`GradientRequest`]).
#[derive(Clone, Copy)]
pub(crate) enum Request<'a, F> {
    Pose,
    /// With the per-pixel weights of the normal equations.
    PoseNormalEquations(UpstreamPlanes<'a, F>),
    All,
}

/// The rasterizer state, generic over the scalar type.
#[derive(Debug, Default)]
pub(crate) struct Engine<F> {
    cam: Option<CameraF<F>>,
    background: [F; 3],
    raster: Vec<RasterParams<F>>,
    geom: Vec<GeomParams<F>>,
    rects: Vec<Rect>,
    radii: Vec<u32>,
    status: Vec<u8>,
    /// `offsets[i]` is Gaussian i's first slot; `offsets[n]` the number of intersections.
    offsets: Vec<u32>,
    pos_of_slot: Vec<AtomicU32>,
    touched: Vec<AtomicU32>,
    bands: Vec<Band<F>>,
    final_t: Vec<F>,
    n_contrib: Vec<u32>,
    chunk_pose: Vec<[f64; 6]>,
    /// Per Gaussian: visible in the latest forward.
    visible: Vec<bool>,
    /// Per Gaussian: twist rows for the normal equations.
    pose_rows: Vec<PoseRows<F>>,
    stats: RenderStats,
    /// Pixel-Gaussian pairs the latest forward's compositing visited (`Band::forward`).
    forward_pairs: u64,
    /// Pixel-Gaussian pairs the latest backward visited (`Band::backward`).
    backward_pairs: u64,
    /// Which tiles a Gaussian is binned to (outputs are the same bits either way).
    binning: BinningRule,
    /// Which compiled form of the compositing loops runs (outputs are the same bits either way).
    kernel: CpuKernel,
}

impl<F: Float> Engine<F> {
    /// Forgets the latest forward (a backward now errors until the next successful forward).
    pub fn invalidate(&mut self) {
        self.cam = None;
    }

    /// The image size of the latest successful forward.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        self.cam.as_ref().map(|c| (c.width, c.height))
    }

    /// Pixel-Gaussian pairs visited by the latest forward and the latest backward.
    pub fn pairs(&self) -> (u64, u64) {
        (self.forward_pairs, self.backward_pairs)
    }

    /// Per-Gaussian screen radii of the latest forward.
    pub fn radii(&self) -> &[u32] {
        &self.radii
    }

    /// Per-Gaussian touch counts of the latest forward, into `out`.
    pub fn touched_into(&self, out: &mut Vec<u32>) {
        out.clear();
        out.extend(self.touched.iter().map(|a| a.load(Ordering::Relaxed)));
    }

    /// Renders `src` (its storage already validated) into `out`. `camera` and `options` must be
    /// valid ([`Rasterizer::forward`] checks them; the tests pass valid ones).
    pub fn forward<S: GaussianSource<F>>(
        &mut self,
        src: &S,
        camera: &Camera,
        options: &RenderOptions,
        out: Planes<'_, F>,
    ) -> Result<RenderStats> {
        // Whatever happens below, the previous forward's state is gone.
        self.cam = None;
        let cam = CameraF::<F>::new(camera, options).with_binning(self.binning);
        let (width, height) = (cam.width, cam.height);
        let npix = width * height;
        for (name, len, want) in [
            ("color output", out.color.len(), 3 * npix),
            ("depth output", out.depth.len(), npix),
            ("opacity output", out.opacity.len(), npix),
        ] {
            if len != want {
                return Err(Error::size_mismatch(name, want, len));
            }
        }
        let n = src.len();
        if n >= u32::MAX as usize {
            return Err(Error::invalid(
                "gaussian count",
                format!("{n} exceeds 32-bit indices"),
            ));
        }
        self.background = options.background.map(F::from_f32);

        // 1. Projection, parallel over Gaussians.
        self.raster.resize(n, RasterParams::default());
        self.geom.resize(n, GeomParams::default());
        self.rects.resize(n, Rect::default());
        self.radii.resize(n, 0);
        self.status.resize(n, OUTSIDE);
        (
            self.raster.par_iter_mut(),
            self.geom.par_iter_mut(),
            self.rects.par_iter_mut(),
            self.radii.par_iter_mut(),
            self.status.par_iter_mut(),
        )
            .into_par_iter()
            .enumerate()
            .with_min_len(512)
            .for_each(
                |(i, (raster, geom, rect, radius, status))| match projection::project(
                    &cam,
                    &src.params(i),
                ) {
                    Projected::Visible {
                        raster: r,
                        geom: g,
                        rect: rc,
                        radius: rad,
                    } => {
                        *raster = r;
                        *geom = g;
                        *rect = rc;
                        *radius = rad;
                        *status = VISIBLE;
                    }
                    Projected::Outside => {
                        *rect = Rect::default();
                        *radius = 0;
                        *status = OUTSIDE;
                    }
                    Projected::Invalid => {
                        *rect = Rect::default();
                        *radius = 0;
                        *status = INVALID;
                    }
                },
            );

        // 2. Slot offsets (a prefix sum over the tile counts).
        self.offsets.clear();
        self.offsets.reserve(n + 1);
        let mut total: u64 = 0;
        for r in &self.rects {
            self.offsets.push(total as u32);
            total += u64::from(r.count());
        }
        if total >= u64::from(u32::MAX) {
            return Err(Error::invalid(
                "gaussian-tile intersections",
                format!("{total} exceed 32-bit slot indices"),
            ));
        }
        self.offsets.push(total as u32);
        let total = total as usize;
        resize_atomics(&mut self.pos_of_slot, total);
        resize_atomics(&mut self.touched, n);
        self.touched
            .par_iter()
            .with_min_len(4096)
            .for_each(|a| a.store(0, Ordering::Relaxed));

        // 3. Binning and per-tile sort, parallel over bands.
        self.bands.resize_with(cam.tiles_y, Band::default);
        {
            let (rects, raster, offsets, pos) =
                (&self.rects, &self.raster, &self.offsets, &self.pos_of_slot);
            self.bands
                .par_iter_mut()
                .enumerate()
                .for_each(|(row, band)| band.bin(row, cam.tiles_x, rects, raster, offsets, pos));
        }

        // 4. Compositing, parallel over bands.
        self.final_t.resize(npix, F::ZERO);
        self.n_contrib.resize(npix, 0);
        let band_len = TILE_SIZE as usize * width;
        let (r, rest) = out.color.split_at_mut(npix);
        let (g, b) = rest.split_at_mut(npix);
        {
            let (raster, touched, background) = (&self.raster, &self.touched, self.background);
            let kernel = self.kernel;
            self.forward_pairs = (
                self.bands.par_iter_mut(),
                r.par_chunks_mut(band_len),
                g.par_chunks_mut(band_len),
                b.par_chunks_mut(band_len),
                out.depth.par_chunks_mut(band_len),
                out.opacity.par_chunks_mut(band_len),
                self.final_t.par_chunks_mut(band_len),
                self.n_contrib.par_chunks_mut(band_len),
            )
                .into_par_iter()
                .map(|(band, r, g, b, depth, opacity, final_t, n_contrib)| {
                    band.forward(
                        kernel,
                        &cam,
                        raster,
                        background,
                        touched,
                        BandPixels {
                            color: [r, g, b],
                            depth,
                            opacity,
                            final_t,
                            n_contrib,
                        },
                    )
                })
                .sum();
        }

        self.visible.clear();
        self.visible
            .extend(self.status.iter().map(|&s| s == VISIBLE));
        let visible = self.visible.iter().filter(|&&v| v).count();
        let culled_invalid = self.status.iter().filter(|&&s| s == INVALID).count();
        if culled_invalid > 0 {
            tracing::debug!(
                culled_invalid,
                "rasterizer culled Gaussians with invalid parameters"
            );
        }
        self.stats = RenderStats {
            gaussians: n,
            visible,
            culled_invalid,
            intersections: total,
        };
        self.cam = Some(cam);
        Ok(self.stats)
    }

    /// Gradients for the latest forward.
    pub fn backward(
        &mut self,
        up: UpstreamPlanes<'_, F>,
        request: Request<'_, F>,
        out: &mut Gradients<F>,
    ) -> Result<()> {
        let Some(cam) = self.cam else {
            return Err(no_forward_error());
        };
        let npix = cam.width * cam.height;
        up.check_len(npix, "dL/d")?;
        let input = PixelInputs {
            color: up.color_planes(npix),
            depth: up.depth,
            opacity: up.opacity,
            final_t: &self.final_t,
            n_contrib: &self.n_contrib,
        };
        let (mode, weights) = match request {
            Request::Pose => (BandMode::Pose, None),
            Request::PoseNormalEquations(w) => {
                w.check_len(npix, "weights of ")?;
                (BandMode::Pose, Some(w))
            }
            Request::All => (BandMode::Full, None),
        };
        {
            let (raster, geom, background) = (&self.raster, &self.geom, self.background);
            let kernel = self.kernel;
            self.backward_pairs = self
                .bands
                .par_iter_mut()
                .map(|band| band.backward(kernel, &cam, raster, geom, background, &input, mode))
                .sum();
        }
        out.pose_hessian = None;
        if let Some(w) = weights {
            normal_equations::pose_rows(
                &cam,
                &self.raster,
                &self.geom,
                &self.visible,
                &mut self.pose_rows,
            );
            let wi = WeightInputs {
                color: w.color_planes(npix),
                depth: w.depth,
                opacity: w.opacity,
            };
            let (raster, rows, background) = (&self.raster, &self.pose_rows, self.background);
            self.bands.par_iter_mut().for_each(|band| {
                band.normal_equations(&cam, raster, rows, background, &input, &wi)
            });
            let mut h = [0.0f64; 21];
            for band in &self.bands {
                for (d, v) in h.iter_mut().zip(band.hessian) {
                    *d += v;
                }
            }
            out.pose_hessian = Some(normal_equations::symmetric(&h));
        }
        let mut bg = [0.0f64; 3];
        for band in &self.bands {
            for (d, v) in bg.iter_mut().zip(band.background) {
                *d += v;
            }
        }
        out.background = bg;

        let mut pose = [0.0f64; 6];
        match mode {
            BandMode::Pose => {
                for band in &self.bands {
                    for (d, v) in pose.iter_mut().zip(band.pose) {
                        *d += v;
                    }
                }
                out.means.clear();
                out.rotations.clear();
                out.log_scales.clear();
                out.opacity_logits.clear();
                out.colors.clear();
                out.mean2d_ndc_norm.clear();
            }
            BandMode::Full => {
                self.reduce_full(&cam, out);
                for part in &self.chunk_pose {
                    for (d, v) in pose.iter_mut().zip(part) {
                        *d += v;
                    }
                }
            }
        }
        out.pose = nalgebra::Vector6::from_column_slice(&pose);
        Ok(())
    }

    /// Per-Gaussian reduction of the bands' splat gradients (slot order) and the chain to the
    /// parameters; per-chunk twist partials into `chunk_pose`.
    fn reduce_full(&mut self, cam: &CameraF<F>, out: &mut Gradients<F>) {
        let n = self.raster.len();
        let zero = F::ZERO;
        out.means.resize(n, [zero; 3]);
        out.rotations.resize(n, [zero; 4]);
        out.log_scales.resize(n, [zero; 3]);
        out.opacity_logits.resize(n, zero);
        out.colors.resize(n, [zero; 3]);
        out.mean2d_ndc_norm.resize(n, zero);
        self.chunk_pose.resize(n.div_ceil(REDUCE_CHUNK), [0.0; 6]);
        let (raster, geom, rects, status, offsets, pos, bands) = (
            &self.raster,
            &self.geom,
            &self.rects,
            &self.status,
            &self.offsets,
            &self.pos_of_slot,
            &self.bands,
        );
        (
            out.means.par_chunks_mut(REDUCE_CHUNK),
            out.rotations.par_chunks_mut(REDUCE_CHUNK),
            out.log_scales.par_chunks_mut(REDUCE_CHUNK),
            out.opacity_logits.par_chunks_mut(REDUCE_CHUNK),
            out.colors.par_chunks_mut(REDUCE_CHUNK),
            out.mean2d_ndc_norm.par_chunks_mut(REDUCE_CHUNK),
            self.chunk_pose.par_iter_mut(),
        )
            .into_par_iter()
            .enumerate()
            .for_each(|(c, (means, rots, scales, opas, colors, norms, part))| {
                let mut acc = [0.0f64; 6];
                for j in 0..means.len() {
                    let i = c * REDUCE_CHUNK + j;
                    if status[i] != VISIBLE {
                        means[j] = [zero; 3];
                        rots[j] = [zero; 4];
                        scales[j] = [zero; 3];
                        opas[j] = zero;
                        colors[j] = [zero; 3];
                        norms[j] = zero;
                        continue;
                    }
                    let rect = rects[i];
                    let w = rect.width();
                    let first = offsets[i] as usize;
                    let mut g = [zero; SPLAT_GRAD_LEN];
                    for k in 0..rect.count() {
                        let row = (u32::from(rect.y0) + k / w) as usize;
                        let p = pos[first + k as usize].load(Ordering::Relaxed) as usize;
                        for (d, v) in g.iter_mut().zip(&bands[row].entry_grads[p]) {
                            *d += *v;
                        }
                    }
                    let (pg, pose) =
                        projection::project_backward::<F, true>(cam, &raster[i], &geom[i], &g);
                    means[j] = pg.mean;
                    rots[j] = pg.rotation;
                    scales[j] = pg.log_scale;
                    opas[j] = pg.opacity_logit;
                    colors[j] = pg.color;
                    norms[j] = pg.mean2d_ndc_norm;
                    for (d, v) in acc.iter_mut().zip(pose) {
                        *d += v.to_f64();
                    }
                }
                *part = acc;
            });
    }
}

/// Resizes a vector of atomics (values of kept elements are unspecified afterwards).
fn resize_atomics(v: &mut Vec<AtomicU32>, len: usize) {
    if v.len() > len {
        v.truncate(len);
    } else {
        let extra = len - v.len();
        v.extend((0..extra).map(|_| AtomicU32::new(0)));
    }
}

/// The CPU rasterizer (`f32`): the reference backend, and the default where no real GPU exists.
#[derive(Debug)]
pub struct CpuRasterizer {
    engine: Engine<f32>,
    counters: super::RenderCounters,
}

impl Default for CpuRasterizer {
    fn default() -> Self {
        Self {
            engine: Engine::default(),
            counters: super::RenderCounters::with_pairs(),
        }
    }
}

impl CpuRasterizer {
    /// A rasterizer with empty buffers (they grow on the first frame).
    pub fn new() -> Self {
        Self::default()
    }

    /// Selects the binning rule (the benchmark compares them; outputs are identical).
    #[doc(hidden)]
    pub fn set_binning_rule(&mut self, rule: BinningRule) {
        self.engine.binning = rule;
    }

    /// Selects the compositing kernel (the default is [`CpuKernel::detect`]'s); an error, and
    /// no change, when this CPU cannot run it.
    #[doc(hidden)]
    pub fn set_kernel(&mut self, kernel: CpuKernel) -> Result<()> {
        self.engine.kernel = kernel.checked()?;
        Ok(())
    }
}

impl Rasterizer for CpuRasterizer {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn kernel(&self) -> &'static str {
        self.engine.kernel.name()
    }

    fn discard_forward(&mut self) {
        self.engine.invalidate();
    }

    fn forward_image_size(&self) -> Option<(usize, usize)> {
        self.engine.image_size()
    }

    fn forward_validated(
        &mut self,
        map: &GaussianMap,
        _gaussians: usize,
        camera: &Camera,
        options: &RenderOptions,
        out: &mut RenderOutput,
    ) -> Result<()> {
        let started = std::time::Instant::now();
        let stats = self.engine.forward(
            map,
            camera,
            options,
            Planes {
                color: out.color.data_mut(),
                depth: out.depth.data_mut(),
                opacity: out.opacity.data_mut(),
            },
        )?;
        out.radii.clear();
        out.radii.extend_from_slice(self.engine.radii());
        self.engine.touched_into(&mut out.touched);
        out.stats = stats;
        self.counters.record_forward(
            started.elapsed().as_secs_f64(),
            Some(self.engine.pairs().0),
            Some(stats.intersections as u64),
        );
        Ok(())
    }

    fn counters(&self) -> Option<super::RenderCounters> {
        Some(self.counters)
    }

    fn backward_validated(
        &mut self,
        upstream: &OutputGradients<'_>,
        request: GradientRequest<'_>,
        out: &mut Gradients,
    ) -> Result<()> {
        let request = match request {
            GradientRequest::Pose => Request::Pose,
            GradientRequest::All => Request::All,
            GradientRequest::PoseNormalEquations(weights) => {
                Request::PoseNormalEquations(UpstreamPlanes {
                    color: weights.color.map(|i| i.data()),
                    depth: weights.depth.map(|i| i.data()),
                    opacity: weights.opacity.map(|i| i.data()),
                })
            }
        };
        let started = std::time::Instant::now();
        self.engine.backward(
            UpstreamPlanes {
                color: upstream.color.map(|i| i.data()),
                depth: upstream.depth.map(|i| i.data()),
                opacity: upstream.opacity.map(|i| i.data()),
            },
            request,
            out,
        )?;
        self.counters
            .record_backward(started.elapsed().as_secs_f64(), Some(self.engine.pairs().1));
        Ok(())
    }
}
