//! Rendering: the [`Rasterizer`] trait, the types every backend shares, and the CPU reference
//! backend ([`cpu::CpuRasterizer`]).
//!
//! # What a rasterizer computes (3DGS with EWA splatting, as MonoGS's pose-aware variant)
//! For each Gaussian (mean `p_w`, quaternion `q`, log-scales, opacity logit, linear RGB):
//! - camera-space mean `p_c = R_cw p_w + t_cw`; culled when `z <= near` ([`RenderOptions::near`]);
//! - pinhole projection `u = fx x/z + cx`, `v = fy y/z + cy` (pixel centres at integers);
//! - `Sigma_world = R S S^T R^T` with `R` from the *normalised* quaternion and `S = diag(exp(s))`;
//! - `Sigma_2D = J W Sigma_world W^T J^T + 0.3 I` with `W = R_cw` and the projection Jacobian
//!   `J = [[fx/z, 0, -fx x'/z], [0, fy/z, -fy y'/z]]`, where `x' = clamp(x/z)` and `y' = clamp(y/z)`
//!   are limited to the image's tangent range widened by [`RenderOptions::fov_clamp_margin`]
//!   (3DGS's `1.3 tan(fov/2)` for a centred principal point). The clamp only enters `J`, never the
//!   mean, and it is part of the exact gradient (where clamped, `x'` no longer depends on `x`);
//! - conic `Sigma_2D^-1`, screen radius `ceil(3 sqrt(lambda_max))` (3DGS's, with its 0.1 floor on
//!   the eigenvalue discriminant), and the tile rectangle of 3DGS's `getRect` on 16x16 tiles;
//! - per tile, Gaussians are composited front to back in the total order (tile, depth, index):
//!   depth is the camera-space `z` compared as an `f32` (the bit pattern of a positive `f32` is
//!   monotonic, which is what the GPU's integer sort keys use), ties broken by the map index;
//! - per pixel `alpha = min(0.99, opacity exp(-0.5 d^T conic d))`, skipped when `alpha < 1/255`,
//!   and compositing stops *before* the Gaussian that would take the transmittance below `1e-4`.
//!
//! Outputs: colour `sum c alpha T + T_final background` (rgb clamped `>= 0` first; the gradient is
//! zero where clamped), depth `sum z alpha T` (unnormalised, as MonoGS: divide by opacity for a
//! depth), opacity `1 - T_final`, per-Gaussian screen radius and touched-pixel count (pixels where
//! the Gaussian contributed while `T (1 - alpha) > 0.5`: the covisibility measure keyframing uses).
//!
//! # Gradients
//! [`Rasterizer::backward`] returns exact gradients of a scalar loss `L` given `dL/dcolor`,
//! `dL/ddepth` and `dL/dopacity`: per Gaussian (mean, raw quaternion through its normalisation,
//! log-scale, opacity logit, colour), background colour, and the camera twist `tau = [rho; theta]`
//! under the left update `T_cw <- Exp(tau) T_cw` (so `d p_c / d tau = [I, -hat(p_c)]`) through all
//! four paths: the 2D mean, the covariance via `J(p_c)`, the covariance via `W`, and the depth
//! output. Exact means exact for the function the forward computes, including the clamps: where
//! `alpha` is clamped at 0.99, where rgb is clamped at 0 and where the tangent is clamped, the
//! corresponding derivative is zero (3DGS's CUDA code ignores the first and the last).
//!
//! For Gauss-Newton / Levenberg-Marquardt tracking, [`GradientRequest::PoseNormalEquations`]
//! also returns `J^T W J` (6x6) for per-pixel weights `W`; with upstream gradients `W r` the twist
//! gradient is `J^T W r`.
//!
//! The densification statistic [`Gradients::mean2d_ndc_norm`] is 3DGS's screen-space gradient
//! norm: the 2D-mean gradient in NDC units (`d/d ndc = (W/2) d/du`, `(H/2) d/dv`), which has the
//! scale the 3DGS threshold `2e-4` assumes when the caller's loss is a mean over pixels.
//!
//! Exposure (`exp(a) I + b`) is applied by the caller to the rendered image, so the caller also
//! computes its gradient (`dL/da = sum dL/dI' exp(a) I`, `dL/db = sum dL/dI'`) and passes
//! `dL/dI = exp(a) dL/dI'` here: the rasterizer stays ignorant of exposure.
//!
//! # Invalid input
//! Invalid cameras, options, map storage and upstream images are errors. A Gaussian with a
//! non-finite parameter (a log-scale of `-inf` included), a covariance that overflows, or a
//! quaternion of norm `<= 1e-12` is culled and counted ([`RenderStats::culled_invalid`]): it
//! renders nothing and gets zero gradients. Finite extremes (log-scale `-60`: a point splat;
//! opacity logits of `+-100`) render normally. Nothing non-finite reaches the outputs.

mod counters;
pub(crate) mod cpu;
pub use counters::RenderCounters;
pub use cpu::CpuRasterizer;
#[cfg(feature = "gpu")]
pub mod gpu;

use nalgebra::{Matrix6, Vector6};

use crate::error::{Error, Result};
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;

/// Side of the square screen tiles, pixels.
pub const TILE_SIZE: u32 = 16;
/// Upper clamp of a Gaussian's alpha at a pixel.
pub const ALPHA_MAX: f32 = 0.99;
/// A Gaussian whose alpha at a pixel is below this is skipped there.
pub const ALPHA_MIN: f32 = 1.0 / 255.0;
/// Compositing stops before a Gaussian that would take the transmittance below this.
pub const TRANSMITTANCE_MIN: f32 = 1e-4;
/// A contribution counts as a "touch" while the transmittance after it stays above this.
pub const TOUCHED_TRANSMITTANCE: f32 = 0.5;
/// Isotropic variance (pixels^2) added to every 2D covariance (3DGS's low-pass filter).
pub const COV2D_DILATION: f32 = 0.3;
/// Largest accepted image side, pixels (keeps tile indices in 16 bits and buffers sane).
pub const MAX_IMAGE_SIDE: u32 = 32768;
/// Quaternions with a squared norm at or below this are degenerate (norm `1e-12`, as
/// [`crate::geometry::So3::from_quaternion_wxyz`]).
pub const MIN_QUATERNION_NORM2: f32 = 1e-24;

/// A pinhole camera: pose camera-from-world and intrinsics (which carry the image size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Camera-from-world pose.
    pub t_cw: Se3,
    /// Intrinsics and image size.
    pub intrinsics: Intrinsics,
}

impl Camera {
    /// A camera from its pose and intrinsics.
    pub fn new(t_cw: Se3, intrinsics: Intrinsics) -> Self {
        Self { t_cw, intrinsics }
    }

    /// Checks the intrinsics ([`Intrinsics::validate`]), the image size against
    /// [`MAX_IMAGE_SIDE`] and that the pose is finite.
    pub fn validate(&self) -> Result<()> {
        self.intrinsics.validate()?;
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
            return Err(Error::invalid(
                "camera image size",
                format!("{w}x{h} exceeds {MAX_IMAGE_SIDE} pixels per side"),
            ));
        }
        let finite = self.t_cw.translation.iter().all(|v| v.is_finite())
            && self.t_cw.rotation.matrix().iter().all(|v| v.is_finite());
        if !finite {
            return Err(Error::invalid("camera pose t_cw", "not finite"));
        }
        Ok(())
    }

    /// Image width, pixels.
    pub fn width(&self) -> usize {
        self.intrinsics.width as usize
    }

    /// Image height, pixels.
    pub fn height(&self) -> usize {
        self.intrinsics.height as usize
    }
}

/// Per-call rendering options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Linear RGB composited behind the Gaussians with weight `T_final`.
    pub background: [f32; 3],
    /// Gaussians with camera-space `z <= near` are culled (scene units; the mapper derives it from
    /// its `SceneScale`). Must be finite and `>= 0`.
    pub near: f32,
    /// Widening of the tangent range used in the projection Jacobian `J`, as a fraction of the
    /// image's half-width in tangent units: `x/z` is clamped to
    /// `[(-0.5 - cx)/fx - m W/(2 fx), (W - 0.5 - cx)/fx + m W/(2 fx)]` (and likewise for y), which
    /// for a centred principal point is 3DGS's `+-1.3 tan(fov_x / 2)` at `m = 0.3`. `None` disables
    /// the clamp. It avoids the huge, smeared splats that Gaussians far outside the view would get.
    pub fov_clamp_margin: Option<f32>,
}

impl Default for RenderOptions {
    /// Black background, `near = 0.2` (MonoGS's frustum cull), 3DGS's 1.3x tangent clamp.
    fn default() -> Self {
        Self {
            background: [0.0; 3],
            near: 0.2,
            fov_clamp_margin: Some(0.3),
        }
    }
}

impl RenderOptions {
    /// Checks that every field is finite and in range.
    pub fn validate(&self) -> Result<()> {
        if !self.background.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                "render options background",
                format!("{:?} is not finite", self.background),
            ));
        }
        if !(self.near.is_finite() && self.near >= 0.0) {
            return Err(Error::invalid(
                "render options near",
                format!("{} is not finite and >= 0", self.near),
            ));
        }
        if let Some(m) = self.fov_clamp_margin
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(Error::invalid(
                "render options fov_clamp_margin",
                format!("{m} is not finite and >= 0"),
            ));
        }
        Ok(())
    }
}

/// Counters of one forward pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Gaussians in the map.
    pub gaussians: usize,
    /// Gaussians in front of the near plane whose tile rectangle meets the image.
    pub visible: usize,
    /// Gaussians culled because a parameter (or their covariance) is not finite, or their
    /// quaternion is degenerate. They render nothing and get zero gradients.
    pub culled_invalid: usize,
    /// Gaussian-tile intersections (the length of all per-tile lists together).
    pub intersections: usize,
}

/// What a forward pass produces. Reuse one across calls: the rasterizer only reallocates when
/// the image size or the number of Gaussians changes.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    /// Linear RGB, 3 planes.
    pub color: ImageF32,
    /// `sum z alpha T`, 1 plane (unnormalised: divide by `opacity` for an expected depth).
    pub depth: ImageF32,
    /// `1 - T_final`, 1 plane.
    pub opacity: ImageF32,
    /// Per Gaussian: screen radius in pixels (`ceil(3 sigma_max)`), 0 when not visible.
    pub radii: Vec<u32>,
    /// Per Gaussian: pixels where it contributed while `T (1 - alpha) > 0.5`.
    pub touched: Vec<u32>,
    /// Counters.
    pub stats: RenderStats,
}

impl RenderOutput {
    /// An output for `width x height` images (errors on a zero side).
    pub fn new(width: usize, height: usize) -> Result<Self> {
        Ok(Self {
            color: ImageF32::zeros(width, height, 3)?,
            depth: ImageF32::zeros(width, height, 1)?,
            opacity: ImageF32::zeros(width, height, 1)?,
            radii: Vec::new(),
            touched: Vec::new(),
            stats: RenderStats::default(),
        })
    }

    /// Reallocates the images when their size differs from `width x height`.
    pub(crate) fn ensure_size(&mut self, width: usize, height: usize) -> Result<()> {
        if self.color.width() != width
            || self.color.height() != height
            || self.color.channels() != 3
        {
            self.color = ImageF32::zeros(width, height, 3)?;
        }
        for img in [&mut self.depth, &mut self.opacity] {
            if img.width() != width || img.height() != height || img.channels() != 1 {
                *img = ImageF32::zeros(width, height, 1)?;
            }
        }
        Ok(())
    }
}

/// The loss gradients with respect to the forward's outputs; `None` means zero.
#[derive(Debug, Clone, Copy, Default)]
pub struct OutputGradients<'a> {
    /// `dL/dcolor`, 3 planes of the rendered size.
    pub color: Option<&'a ImageF32>,
    /// `dL/ddepth` (of the unnormalised depth output), 1 plane.
    pub depth: Option<&'a ImageF32>,
    /// `dL/dopacity`, 1 plane.
    pub opacity: Option<&'a ImageF32>,
}

impl OutputGradients<'_> {
    /// Checks sizes against the rendered `width x height` and that every value is finite (a NaN
    /// here would spread into the whole map).
    pub fn validate(&self, width: usize, height: usize) -> Result<()> {
        check_planes(
            [
                ("dL/dcolor", self.color, 3),
                ("dL/ddepth", self.depth, 1),
                ("dL/dopacity", self.opacity, 1),
            ],
            width,
            height,
        )
    }
}

/// Per-pixel weights of the pose normal equations, one per output channel; `None` means zero.
#[derive(Debug, Clone, Copy, Default)]
pub struct OutputWeights<'a> {
    /// Weights of the colour residuals, 3 planes.
    pub color: Option<&'a ImageF32>,
    /// Weights of the depth residuals, 1 plane.
    pub depth: Option<&'a ImageF32>,
    /// Weights of the opacity residuals, 1 plane.
    pub opacity: Option<&'a ImageF32>,
}

impl OutputWeights<'_> {
    /// Checks sizes against the rendered `width x height` and that every weight is finite.
    pub fn validate(&self, width: usize, height: usize) -> Result<()> {
        check_planes(
            [
                ("colour weights", self.color, 3),
                ("depth weights", self.depth, 1),
                ("opacity weights", self.opacity, 1),
            ],
            width,
            height,
        )
    }
}

/// Each present image must be `width x height x channels` and finite.
fn check_planes(
    items: [(&str, Option<&ImageF32>, usize); 3],
    width: usize,
    height: usize,
) -> Result<()> {
    for (name, img, channels) in items {
        let Some(img) = img else { continue };
        let got = (img.width(), img.height(), img.channels());
        if got != (width, height, channels) {
            return Err(Error::size_mismatch(
                name,
                format!("{width}x{height}x{channels}"),
                format!("{}x{}x{}", got.0, got.1, got.2),
            ));
        }
        if !img.data().iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(name, "contains NaN or infinity"));
        }
    }
    Ok(())
}

/// Which gradients a backward pass produces.
///
/// Non-exhaustive: further requests (e.g. exposure-aware ones) can be added without breaking
/// callers. Exposure itself stays outside the rasterizer (see the module docs).
#[derive(Debug, Clone, Copy)]
#[non_exhaustive]
pub enum GradientRequest<'a> {
    /// Only the camera twist and the background (tracking): no per-Gaussian gradient storage.
    Pose,
    /// Gauss-Newton / Levenberg-Marquardt on the pose: besides [`GradientRequest::Pose`]'s
    /// outputs, `J^T W J` in [`Gradients::pose_hessian`], where `J` stacks the rows
    /// `d output / d tau` of every pixel and channel and `W` holds these weights. With the
    /// upstream gradients set to `W r` (`r` the residuals), [`Gradients::pose`] is `J^T W r`.
    /// Residuals through an affine exposure `s I + b` fold `s` into both: weights `w s^2`,
    /// upstream `w s r`.
    PoseNormalEquations(OutputWeights<'a>),
    /// Everything (mapping): per-Gaussian parameter gradients, the 2D-mean statistic for
    /// densification, the camera twist and the background.
    All,
}

/// Gradients of a backward pass. With the pose-only requests the per-Gaussian vectors are left
/// empty. `F` is `f32` for production backends (the CPU tests also use `f64`).
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients<F = f32> {
    /// `dL/dmean` (world).
    pub means: Vec<[F; 3]>,
    /// `dL/dq` for the stored (unnormalised) quaternion `(w, x, y, z)`; orthogonal to `q`.
    pub rotations: Vec<[F; 4]>,
    /// `dL/dlog_scale`.
    pub log_scales: Vec<[F; 3]>,
    /// `dL/dopacity_logit`.
    pub opacity_logits: Vec<F>,
    /// `dL/drgb` (zero for channels clamped at 0 in the forward).
    pub colors: Vec<[F; 3]>,
    /// The densification statistic: `|dL/d mean_ndc|` with `d/d ndc_x = (W/2) d/du` and
    /// `d/d ndc_y = (H/2) d/dv` (3DGS's screen-space gradient). It has the units the 3DGS
    /// threshold `2e-4` assumes when the caller's loss is a *mean* over pixels (3DGS averages its
    /// L1 over all C x H x W samples), and is the norm of this view's summed gradient.
    pub mean2d_ndc_norm: Vec<F>,
    /// `dL/dtau`, `tau = [rho; theta]`, for `T_cw <- Exp(tau) T_cw`.
    pub pose: Vector6<f64>,
    /// `dL/dbackground` (linear RGB).
    pub background: [f64; 3],
    /// `J^T W J` for [`GradientRequest::PoseNormalEquations`], `None` otherwise.
    pub pose_hessian: Option<Matrix6<f64>>,
}

impl<F> Default for Gradients<F> {
    fn default() -> Self {
        Self {
            means: Vec::new(),
            rotations: Vec::new(),
            log_scales: Vec::new(),
            opacity_logits: Vec::new(),
            colors: Vec::new(),
            mean2d_ndc_norm: Vec::new(),
            pose: Vector6::zeros(),
            background: [0.0; 3],
            pose_hessian: None,
        }
    }
}

/// A differentiable Gaussian rasterizer. One instance per thread: the forward keeps inside the
/// instance what the following backward needs (per-tile sorted lists, per-pixel final
/// transmittance and last contributor, projected parameters), so a backward always refers to
/// the latest forward of the same instance.
///
/// [`Rasterizer::forward`] and [`Rasterizer::backward`] validate their inputs, the same checks in
/// the same order for every backend, and then call the backend's
/// [`Rasterizer::forward_validated`] / [`Rasterizer::backward_validated`], which may rely on them.
pub trait Rasterizer: Send {
    /// Short backend name for logs (`"cpu"`, `"wgpu"`).
    fn name(&self) -> &'static str;

    /// Renders `map` from `camera` into `out` (resized as needed). Errors on invalid camera,
    /// options or map storage; Gaussians with non-finite parameters are culled and counted in
    /// [`RenderStats::culled_invalid`], never rendered.
    ///
    /// Checks, in this order: the map's storage, the camera, then (after sizing `out` for the
    /// camera) the options. The latest forward is forgotten first, so after an error a backward
    /// errors too.
    fn forward(
        &mut self,
        map: &GaussianMap,
        camera: &Camera,
        options: &RenderOptions,
        out: &mut RenderOutput,
    ) -> Result<()> {
        self.discard_forward();
        let gaussians = validate_map(map)?;
        camera.validate()?;
        out.ensure_size(camera.width(), camera.height())?;
        options.validate()?;
        self.forward_validated(map, gaussians, camera, options, out)
    }

    /// Gradients of the loss whose output gradients are `upstream`, for the latest forward.
    /// Errors when no forward ran, or when `upstream` (or the request's weights) has the wrong
    /// size or non-finite values.
    fn backward(
        &mut self,
        upstream: &OutputGradients<'_>,
        request: GradientRequest<'_>,
        out: &mut Gradients,
    ) -> Result<()> {
        let Some((width, height)) = self.forward_image_size() else {
            return Err(no_forward_error());
        };
        upstream.validate(width, height)?;
        if let GradientRequest::PoseNormalEquations(weights) = request {
            weights.validate(width, height)?;
        }
        self.backward_validated(upstream, request, out)
    }

    /// Forgets the latest forward: until the next successful one, a backward errors.
    fn discard_forward(&mut self);

    /// The image size `(width, height)` of the latest successful forward, `None` when there is
    /// none.
    fn forward_image_size(&self) -> Option<(usize, usize)>;

    /// [`Rasterizer::forward`] after its checks: `map` holds `gaussians` Gaussians (storage
    /// consistent, indices fit 32 bits), `camera` and `options` are valid and `out` has the
    /// camera's size.
    fn forward_validated(
        &mut self,
        map: &GaussianMap,
        gaussians: usize,
        camera: &Camera,
        options: &RenderOptions,
        out: &mut RenderOutput,
    ) -> Result<()>;

    /// [`Rasterizer::backward`] after its checks: a forward of size
    /// [`Rasterizer::forward_image_size`] exists and `upstream` (and the request's weights) have
    /// its size and finite values.
    fn backward_validated(
        &mut self,
        upstream: &OutputGradients<'_>,
        request: GradientRequest<'_>,
        out: &mut Gradients,
    ) -> Result<()>;

    /// Which compositing kernel runs (`metrics.json` `rasterizer.kernel`): `"portable"` for
    /// the CPU's plain Rust loops unless a backend says otherwise.
    fn kernel(&self) -> &'static str {
        "portable"
    }

    /// What this instance has rendered since it was made (successful calls only); `None` for a
    /// backend that does not count.
    fn counters(&self) -> Option<RenderCounters> {
        None
    }

    /// Convenience: a forward into a freshly allocated output.
    fn render(
        &mut self,
        map: &GaussianMap,
        camera: &Camera,
        options: &RenderOptions,
    ) -> Result<RenderOutput> {
        let mut out = RenderOutput::new(camera.width().max(1), camera.height().max(1))?;
        self.forward(map, camera, options, &mut out)?;
        Ok(out)
    }
}

/// The error of a backward with no successful forward before it.
pub(crate) fn no_forward_error() -> Error {
    Error::InvalidState("rasterizer backward called without a successful forward".into())
}

/// Checks that the map's parameter arrays agree in length and that indices fit in 32 bits;
/// returns the number of Gaussians.
pub(crate) fn validate_map(map: &GaussianMap) -> Result<usize> {
    let n = map.means.len();
    let lens = [
        ("rotations", map.rotations.len()),
        ("log_scales", map.log_scales.len()),
        ("opacity_logits", map.opacity_logits.len()),
        ("colors", map.colors.len()),
    ];
    for (name, len) in lens {
        if len != n {
            return Err(Error::size_mismatch(
                format!("gaussian map {name} (against means)"),
                n,
                len,
            ));
        }
    }
    if n >= u32::MAX as usize {
        return Err(Error::invalid(
            "gaussian map",
            format!("{n} Gaussians do not fit 32-bit indices"),
        ));
    }
    Ok(n)
}
