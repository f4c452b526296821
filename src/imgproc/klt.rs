//! Pyramidal Lucas-Kanade feature tracking (translation only), inverse-compositional, with a
//! forward-backward check.
//!
//! For each feature and pyramid level, coarsest first, the template is the `(2r+1)^2` window of the
//! previous image around the feature, sampled bilinearly at its sub-pixel position. The
//! inverse-compositional form (Baker & Matthews, IJCV 2004) linearises the template rather than the
//! new image, so the 2x2 system matrix `H = sum g g^T` (the Shi-Tomasi structure tensor of the
//! template) and the template gradients are computed once per level, not once per iteration:
//! with `e = I_next(x + d + o) - T(o)`, `delta = H^-1 sum g e` and `d <- d - delta`.
//! The displacement found on level `l` starts level `l - 1` doubled (see [`super::pyramid`] for the
//! coordinate convention `x_l = x_0 / 2^l`).
//!
//! With [`KltConfig::affine`] the level-0 result is refined once more as an affine warp of the
//! window (six parameters, the same inverse-compositional scheme): translation alone lags where
//! the window grows and shears between frames, as road close to a moving camera does.
//!
//! A track is kept when it converged, stayed inside the image, the window was textured (smaller
//! eigenvalue of `H / n` above `min_eigen`), the mean absolute intensity residual is small, and
//! tracking the result back to the previous image lands within `forward_backward_px` of the start
//! (Kalal et al., ICPR 2010).

use nalgebra::Vector2;

use super::ImageF32;
use super::pyramid::Pyramid;
use crate::error::{Error, Result};

/// Settings of [`track_features`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KltConfig {
    /// Half-size of the tracking window (side `2 r + 1`).
    pub window_radius: usize,
    /// Gauss-Newton iterations per level at most.
    pub max_iterations: usize,
    /// Convergence: stop a level when the update is below this many pixels (of that level).
    pub epsilon_px: f32,
    /// Lowest accepted smaller eigenvalue of the window's mean structure tensor (intensities in
    /// [0, 1], central-difference gradients).
    pub min_eigen: f32,
    /// Highest accepted mean absolute intensity residual over the window, at level 0.
    pub max_residual: f32,
    /// Forward-backward check: the largest accepted distance, in pixels, between a feature and
    /// its track tracked back; `None` skips the check (half the cost).
    pub forward_backward_px: Option<f32>,
    /// After the translation converges at level 0, refine an affine warp of the window (six
    /// parameters) and take its centre; where that refinement fails the translation stands.
    /// Why: a window of road near a moving camera grows by 15-35 % between frames and shears,
    /// and the translation that best matches a growing window lags the true motion (on the
    /// synthetic street the road tracks trailed by up to 11 % of their image motion).
    pub affine: bool,
}

impl Default for KltConfig {
    fn default() -> Self {
        Self {
            window_radius: 7,
            max_iterations: 30,
            epsilon_px: 0.01,
            min_eigen: 1e-5,
            max_residual: 0.1,
            forward_backward_px: Some(0.5),
            affine: false,
        }
    }
}

impl KltConfig {
    /// Checks the ranges; errors name the field.
    pub fn validate(&self) -> Result<()> {
        if self.window_radius == 0 {
            return Err(Error::invalid("klt.window_radius", "must be > 0"));
        }
        if self.max_iterations == 0 {
            return Err(Error::invalid("klt.max_iterations", "must be > 0"));
        }
        for (name, v) in [
            ("klt.epsilon_px", self.epsilon_px),
            ("klt.min_eigen", self.min_eigen),
            ("klt.max_residual", self.max_residual),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    name,
                    format!("{v} is not a finite value >= 0"),
                ));
            }
        }
        if let Some(fb) = self.forward_backward_px
            && !(fb.is_finite() && fb > 0.0)
        {
            return Err(Error::invalid(
                "klt.forward_backward_px",
                format!("{fb} is not a finite value > 0"),
            ));
        }
        Ok(())
    }
}

/// Why a track was kept or dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackStatus {
    /// Tracked and all checks passed.
    Tracked,
    /// The start's or the result's window is not wholly inside the image (or not finite).
    OutOfBounds,
    /// The window has too little texture in some direction (`min_eigen`).
    LowTexture,
    /// No convergence within `max_iterations` at level 0.
    NotConverged,
    /// The window's mean absolute residual exceeds `max_residual`.
    LargeResidual,
    /// Tracking back did not return to the start (`forward_backward_px`).
    ForwardBackward,
}

/// The result for one feature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// Position in the next image (meaningful when `status` is [`TrackStatus::Tracked`]; the
    /// last estimate otherwise).
    pub position: Vector2<f32>,
    /// Outcome.
    pub status: TrackStatus,
}

/// Tracks `points` of the previous image into the next one.
///
/// `guesses` (optional, one per point) are predicted positions in the next image (e.g. from a
/// motion model); without them the search starts at the points themselves. Both pyramids must be
/// single-channel with the same level sizes. Errors: mismatched pyramids or lengths, colour
/// images, invalid config.
pub fn track_features(
    prev: &Pyramid,
    next: &Pyramid,
    points: &[Vector2<f32>],
    guesses: Option<&[Vector2<f32>]>,
    config: &KltConfig,
) -> Result<Vec<Track>> {
    config.validate()?;
    if prev.num_levels() != next.num_levels() {
        return Err(Error::size_mismatch(
            "klt pyramid levels (next against previous)",
            prev.num_levels(),
            next.num_levels(),
        ));
    }
    for (l, (a, b)) in prev.levels().iter().zip(next.levels()).enumerate() {
        if a.channels() != 1 || b.channels() != 1 {
            return Err(Error::invalid(
                "klt pyramid",
                format!(
                    "needs single-channel grey images, got {} and {}",
                    a.channels(),
                    b.channels()
                ),
            ));
        }
        if a.width() != b.width() || a.height() != b.height() {
            return Err(Error::size_mismatch(
                format!("klt pyramid level {l}"),
                format!("{}x{}", a.width(), a.height()),
                format!("{}x{}", b.width(), b.height()),
            ));
        }
    }
    if let Some(g) = guesses
        && g.len() != points.len()
    {
        return Err(Error::size_mismatch(
            "klt guesses (one per point)",
            points.len(),
            g.len(),
        ));
    }
    let mut scratch = Scratch::new(config.window_radius);
    let mut out = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let guess = guesses.map_or(*p, |g| g[i]);
        let mut track = track_one(prev, next, p, &guess, config, &mut scratch);
        if track.status == TrackStatus::Tracked
            && let Some(fb) = config.forward_backward_px
        {
            let back = track_one(next, prev, &track.position, p, config, &mut scratch);
            if back.status != TrackStatus::Tracked || (back.position - p).norm() > fb {
                track.status = TrackStatus::ForwardBackward;
            }
        }
        out.push(track);
    }
    Ok(out)
}

/// Per-window buffers, allocated once per call.
struct Scratch {
    /// The previous image around the feature on a `(2r+3)^2` grid (one extra ring for gradients).
    grid: Vec<f32>,
    /// The next image's window, `(2r+1)^2`.
    window: Vec<f32>,
    template: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    radius: usize,
}

impl Scratch {
    fn new(radius: usize) -> Self {
        let n = (2 * radius + 1) * (2 * radius + 1);
        Self {
            grid: vec![0.0; (2 * radius + 3) * (2 * radius + 3)],
            window: vec![0.0; n],
            template: vec![0.0; n],
            gx: vec![0.0; n],
            gy: vec![0.0; n],
            radius,
        }
    }
}

/// True when the whole window of radius `r` around `p` lies in the image: a window that leaves
/// it would be filled by clamping, which biases the estimate.
fn window_inside(img: &ImageF32, p: &Vector2<f32>, r: f32) -> bool {
    p.x.is_finite()
        && p.y.is_finite()
        && p.x >= r
        && p.y >= r
        && p.x <= (img.width() - 1) as f32 - r
        && p.y <= (img.height() - 1) as f32 - r
}

/// Fills `out` ((2 half + 1)^2, row-major) with bilinear samples at `c + (dx, dy)` for integer
/// offsets in `-half..=half`. All samples share `c`'s fractional part, so they share the four
/// weights: four loads and three multiply-adds per sample where the grid is inside the image,
/// the clamped [`bilinear`] elsewhere (coarse levels, features near the border).
fn sample_grid(img: &ImageF32, c: &Vector2<f32>, half: usize, out: &mut [f32]) {
    let (w, h) = (img.width(), img.height());
    let hf = half as f32;
    let (fx0, fy0) = (c.x.floor(), c.y.floor());
    let side = 2 * half + 1;
    let fast = fx0 - hf >= 0.0
        && fy0 - hf >= 0.0
        && fx0 + hf + 1.0 <= (w - 1) as f32
        && fy0 + hf + 1.0 <= (h - 1) as f32;
    if !fast {
        let mut k = 0;
        for dy in 0..side {
            for dx in 0..side {
                out[k] = bilinear(img, c.x + dx as f32 - hf, c.y + dy as f32 - hf);
                k += 1;
            }
        }
        return;
    }
    let (ax, ay) = (c.x - fx0, c.y - fy0);
    let (w00, w01, w10, w11) = (
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    );
    let (x0, y0) = (fx0 as usize - half, fy0 as usize - half);
    let p = img.plane(0);
    for (dy, row_out) in out.chunks_exact_mut(side).take(side).enumerate() {
        let top = &p[(y0 + dy) * w + x0..(y0 + dy) * w + x0 + side + 1];
        let bottom = &p[(y0 + dy + 1) * w + x0..(y0 + dy + 1) * w + x0 + side + 1];
        for (dx, o) in row_out.iter_mut().enumerate() {
            *o = w00 * top[dx] + w01 * top[dx + 1] + w10 * bottom[dx] + w11 * bottom[dx + 1];
        }
    }
}

fn track_one(
    prev: &Pyramid,
    next: &Pyramid,
    p0: &Vector2<f32>,
    guess: &Vector2<f32>,
    config: &KltConfig,
    s: &mut Scratch,
) -> Track {
    let base = &prev.levels()[0];
    let fail = |status| Track {
        position: *guess,
        status,
    };
    let r = s.radius;
    if !window_inside(base, p0, r as f32) || !guess.x.is_finite() || !guess.y.is_finite() {
        return fail(TrackStatus::OutOfBounds);
    }
    let levels = prev.num_levels();
    let top_scale = (1u32 << (levels - 1)) as f32;
    // Displacement on the current level.
    let mut d = (guess - p0) / top_scale;
    let side = 2 * r + 1;
    let gside = side + 2;
    let n = (side * side) as f32;
    for l in (0..levels).rev() {
        let (a, b) = (&prev.levels()[l], &next.levels()[l]);
        let scale = (1u32 << l) as f32;
        let p = p0 / scale;
        // Template and its gradient (central differences of the bilinear interpolant), from one
        // grid with an extra ring.
        sample_grid(a, &p, r + 1, &mut s.grid);
        let (mut h00, mut h01, mut h11) = (0.0f32, 0.0f32, 0.0f32);
        let mut k = 0;
        for y in 1..=side {
            for x in 1..=side {
                let g = &s.grid;
                let gx = 0.5 * (g[y * gside + x + 1] - g[y * gside + x - 1]);
                let gy = 0.5 * (g[(y + 1) * gside + x] - g[(y - 1) * gside + x]);
                s.template[k] = g[y * gside + x];
                s.gx[k] = gx;
                s.gy[k] = gy;
                h00 += gx * gx;
                h01 += gx * gy;
                h11 += gy * gy;
                k += 1;
            }
        }
        let det = h00 * h11 - h01 * h01;
        let half_tr = 0.5 * (h00 + h11);
        let min_eig = (half_tr - (0.25 * (h00 - h11).powi(2) + h01 * h01).sqrt()) / n;
        if (l == 0 && min_eig < config.min_eigen) || det <= f32::MIN_POSITIVE {
            return fail(TrackStatus::LowTexture);
        }
        let inv_det = 1.0 / det;
        let mut converged = false;
        for _ in 0..config.max_iterations {
            sample_grid(b, &(p + d), r, &mut s.window);
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            for k in 0..s.window.len() {
                let e = s.window[k] - s.template[k];
                bx += s.gx[k] * e;
                by += s.gy[k] * e;
            }
            let delta = Vector2::new(
                inv_det * (h11 * bx - h01 * by),
                inv_det * (h00 * by - h01 * bx),
            );
            d -= delta;
            if !(d.x.is_finite() && d.y.is_finite()) {
                return fail(TrackStatus::NotConverged);
            }
            if delta.norm() < config.epsilon_px {
                converged = true;
                break;
            }
        }
        if l == 0 && !converged {
            return Track {
                position: p0 + d,
                status: TrackStatus::NotConverged,
            };
        }
        if l > 0 {
            d *= 2.0;
        }
    }
    let mut position = p0 + d;
    // `s.window` holds the affinely warped window when the refinement converged.
    let mut affine_window = false;
    if config.affine
        && let Some(t) = affine_refinement(&next.levels()[0], p0, d, config, s)
    {
        position = p0 + t;
        affine_window = true;
    }
    if !window_inside(&next.levels()[0], &position, r as f32) {
        return Track {
            position,
            status: TrackStatus::OutOfBounds,
        };
    }
    // Mean absolute residual at the final position.
    if !affine_window {
        sample_grid(&next.levels()[0], &position, r, &mut s.window);
    }
    let sad: f32 = s
        .window
        .iter()
        .zip(&s.template)
        .map(|(a, b)| (a - b).abs())
        .sum();
    if sad / n > config.max_residual {
        return Track {
            position,
            status: TrackStatus::LargeResidual,
        };
    }
    Track {
        position,
        status: TrackStatus::Tracked,
    }
}

/// The affine refinement at level 0 ([`KltConfig::affine`]): inverse compositional over the six
/// parameters of `x -> p0 + t + (I + A) x` for window offsets `x`, starting from the translation
/// `d` and `A = 0`, with the level-0 template and gradients left in `s` by the translation
/// stage. The steepest-descent images are `g^T dW/dp = (gx ox, gx oy, gy ox, gy oy, gx, gy)`;
/// each step composes the current warp with the inverse of the incremental one (Baker &
/// Matthews 2004, section 3.2). Returns the refined translation (the window centre's new
/// position less `p0`) and leaves the warped window in `s.window`; `None` when it did not
/// converge within `max_iterations`, the warp left the image, or it degenerated (its
/// determinant outside [0.5, 2]: the window would have halved or doubled in area in one frame).
fn affine_refinement(
    img: &ImageF32,
    p0: &Vector2<f32>,
    d: Vector2<f32>,
    config: &KltConfig,
    s: &mut Scratch,
) -> Option<Vector2<f32>> {
    use nalgebra::{Matrix2, Matrix6, Vector6};
    let r = s.radius as f32;
    let side = 2 * s.radius + 1;
    let offset = |k: usize| ((k % side) as f32 - r, (k / side) as f32 - r);
    let mut h = Matrix6::<f64>::zeros();
    for k in 0..s.template.len() {
        let (ox, oy) = offset(k);
        let (gx, gy) = (s.gx[k], s.gy[k]);
        let sd = Vector6::new(gx * ox, gx * oy, gy * ox, gy * oy, gx, gy).cast::<f64>();
        h += sd * sd.transpose();
    }
    let h_inv = h.try_inverse()?;
    let mut a = Matrix2::<f32>::identity();
    let mut t = d;
    let (w, hh) = (img.width() as f32, img.height() as f32);
    let mut converged = false;
    for _ in 0..config.max_iterations {
        let mut b = Vector6::<f64>::zeros();
        for k in 0..s.template.len() {
            let (ox, oy) = offset(k);
            let q = p0 + t + a * Vector2::new(ox, oy);
            if !(q.x >= 0.0 && q.y >= 0.0 && q.x <= w - 1.0 && q.y <= hh - 1.0) {
                return None;
            }
            let v = bilinear(img, q.x, q.y);
            s.window[k] = v;
            let e = f64::from(v - s.template[k]);
            let (gx, gy) = (f64::from(s.gx[k]), f64::from(s.gy[k]));
            let (ox, oy) = (f64::from(ox), f64::from(oy));
            b += Vector6::new(gx * ox, gx * oy, gy * ox, gy * oy, gx, gy) * e;
        }
        let dp = (h_inv * b).cast::<f32>();
        let da = Matrix2::new(1.0 + dp[0], dp[1], dp[2], 1.0 + dp[3]);
        let da_inv = da.try_inverse()?;
        let a_new = a * da_inv;
        t -= a_new * Vector2::new(dp[4], dp[5]);
        a = a_new;
        let det = a.determinant();
        if !(det > 0.5 && det < 2.0 && t.x.is_finite() && t.y.is_finite()) {
            return None;
        }
        // The largest displacement the increment gives a window pixel, bounded.
        let step = Vector2::new(dp[4], dp[5]).norm()
            + r * (dp[0].abs() + dp[1].abs() + dp[2].abs() + dp[3].abs());
        if step < config.epsilon_px {
            converged = true;
            break;
        }
    }
    if !converged {
        return None;
    }
    for k in 0..s.template.len() {
        let (ox, oy) = offset(k);
        let q = p0 + t + a * Vector2::new(ox, oy);
        s.window[k] = bilinear(img, q.x, q.y);
    }
    Some(t)
}

/// Bilinear sample of channel 0 at `(x, y)`, with coordinates clamped to the image (the border
/// pixel repeats).
pub(crate) fn bilinear(img: &ImageF32, x: f32, y: f32) -> f32 {
    let (w, h) = (img.width(), img.height());
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let p = img.plane(0);
    let top = p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx;
    let bottom = p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx;
    top * (1.0 - fy) + bottom * fy
}

#[cfg(test)]
mod tests {
    use super::super::corners::{CornerConfig, detect_corners};
    use super::*;

    /// A smooth textured function: a sum of Gaussian blobs of varied size and sign on grey.
    fn texture(x: f32, y: f32) -> f32 {
        let mut v = 0.5;
        for i in 0..40 {
            let fi = i as f32;
            let cx = (fi * 37.7) % 200.0 + 10.0;
            let cy = (fi * 23.3) % 130.0 + 10.0;
            let s = 2.5 + (fi * 1.7) % 4.0;
            let a = if i % 2 == 0 { 0.3 } else { -0.25 };
            v += a * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * s * s)).exp();
        }
        v
    }

    fn render(w: usize, h: usize, f: impl Fn(f32, f32) -> f32) -> ImageF32 {
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                data.push(f(x as f32, y as f32));
            }
        }
        ImageF32::from_planar(w, h, 1, data).expect("image")
    }

    /// Three-level pyramids of `a` and `b` and the corners of `a` at least `border` px inside.
    fn pyramids_and_corners(
        a: &ImageF32,
        b: &ImageF32,
        border: usize,
    ) -> (Pyramid, Pyramid, Vec<Vector2<f32>>) {
        let corners = detect_corners(
            a,
            &CornerConfig {
                border,
                ..Default::default()
            },
            &[],
        )
        .expect("corners");
        (
            Pyramid::new(a, 3).expect("a"),
            Pyramid::new(b, 3).expect("b"),
            corners.iter().map(|c| c.position).collect(),
        )
    }

    #[test]
    fn recovers_an_exact_subpixel_shift_of_a_smooth_image() {
        // The next image is the function itself rendered shifted by (4.3, -2.6): a feature at p
        // moves to p + shift exactly, with no resampling error in the data.
        let (w, h) = (220usize, 150usize);
        let shift = Vector2::new(4.3f32, -2.6);
        let a = render(w, h, texture);
        let b = render(w, h, |x, y| texture(x - shift.x, y - shift.y));
        let (pa, pb, pts) = pyramids_and_corners(&a, &b, 16);
        assert!(pts.len() >= 20, "{} corners", pts.len());
        let tracks = track_features(&pa, &pb, &pts, None, &KltConfig::default()).expect("track");
        let mut errs: Vec<f32> = pts
            .iter()
            .zip(&tracks)
            .filter(|(_, t)| t.status == TrackStatus::Tracked)
            .map(|(p, t)| (t.position - (p + shift)).norm())
            .collect();
        assert!(
            errs.len() as f32 >= 0.8 * pts.len() as f32,
            "{} of {} tracked",
            errs.len(),
            pts.len()
        );
        errs.sort_by(f32::total_cmp);
        let median = errs[errs.len() / 2];
        println!(
            "smooth shift: {} tracks, median error {median:.4} px, max {:.4} px",
            errs.len(),
            errs[errs.len() - 1]
        );
        assert!(median < 0.02, "median error {median}");
        assert!(
            errs[errs.len() - 1] < 0.1,
            "max error {}",
            errs[errs.len() - 1]
        );
    }

    /// The next image is the texture under a known affine map about the image centre (20 %
    /// growth, a shear and a shift, as road close to a moving camera changes between frames), so a
    /// feature at `p` moves exactly to `c + M (p - c) + s`. The affine refinement finds that
    /// position to a few hundredths of a pixel; translation alone, matching a window that grew,
    /// is off by several times more.
    #[test]
    fn the_affine_refinement_follows_a_window_that_grows_and_shears() {
        let (w, h) = (220usize, 150usize);
        let m = nalgebra::Matrix2::new(1.2f32, 0.08, -0.03, 1.17);
        let m_inv = m.try_inverse().expect("invertible");
        let c = Vector2::new(110.0f32, 75.0);
        let shift = Vector2::new(1.7f32, 2.4);
        let a = render(w, h, texture);
        let b = render(w, h, |x, y| {
            let q = m_inv * (Vector2::new(x, y) - c - shift) + c;
            texture(q.x, q.y)
        });
        let (pa, pb, pts) = pyramids_and_corners(&a, &b, 30);
        let truth: Vec<_> = pts.iter().map(|p| c + m * (p - c) + shift).collect();
        let median_error = |affine: bool| {
            let config = KltConfig {
                affine,
                forward_backward_px: None,
                max_residual: 1.0,
                ..KltConfig::default()
            };
            let tracks = track_features(&pa, &pb, &pts, Some(&truth), &config).expect("track");
            let mut errs: Vec<f32> = tracks
                .iter()
                .zip(&truth)
                .filter(|(t, _)| t.status == TrackStatus::Tracked)
                .map(|(t, q)| (t.position - q).norm())
                .collect();
            assert!(
                errs.len() * 10 >= pts.len() * 8,
                "{} of {}",
                errs.len(),
                pts.len()
            );
            errs.sort_by(f32::total_cmp);
            errs[errs.len() / 2]
        };
        assert!(pts.len() >= 15, "{} corners", pts.len());
        let (translation, affine) = (median_error(false), median_error(true));
        println!(
            "grown window: median error {translation:.4} px translation, {affine:.4} px affine"
        );
        assert!(affine < 0.05, "affine median error {affine}");
        assert!(
            translation > 3.0 * affine,
            "translation {translation}, affine {affine}"
        );
    }

    #[test]
    fn guesses_extend_the_basin_and_changed_content_is_rejected() {
        let (w, h) = (220usize, 150usize);
        let shift = Vector2::new(30.0f32, 12.0);
        let a = render(w, h, texture);
        // Shifted by 30 px, and the right third replaced by a different texture.
        let b = render(w, h, |x, y| {
            if x > 150.0 {
                0.5 + 0.3 * ((x * 0.7).sin() * (y * 0.9).cos())
            } else {
                texture(x - shift.x, y - shift.y)
            }
        });
        let (pa, pb) = (
            Pyramid::new(&a, 3).expect("a"),
            Pyramid::new(&b, 3).expect("b"),
        );
        let corners = detect_corners(
            &a,
            &CornerConfig {
                border: 16,
                ..Default::default()
            },
            &[],
        )
        .expect("corners");
        // Features that stay in the shifted part with their whole window, and features that move
        // into the replaced part.
        let kept: Vec<_> = corners
            .iter()
            .map(|c| c.position)
            .filter(|p| p.x + shift.x < 140.0 && p.y + shift.y < 140.0)
            .collect();
        let lost: Vec<_> = corners
            .iter()
            .map(|c| c.position)
            .filter(|p| p.x + shift.x > 165.0 && p.x + shift.x < 200.0)
            .collect();
        assert!(
            kept.len() >= 5 && !lost.is_empty(),
            "{} kept, {} lost",
            kept.len(),
            lost.len()
        );
        let pts: Vec<_> = kept.iter().chain(&lost).copied().collect();
        // Guesses 1.5 px off: a 30 px shift is beyond a 3-level pyramid's basin without them.
        let guesses: Vec<_> = pts
            .iter()
            .map(|p| p + shift + Vector2::new(1.5, -1.0))
            .collect();
        let tracks =
            track_features(&pa, &pb, &pts, Some(&guesses), &KltConfig::default()).expect("track");
        for (p, t) in pts.iter().zip(&tracks).take(kept.len()) {
            assert_eq!(t.status, TrackStatus::Tracked, "{p:?}");
            assert!((t.position - (p + shift)).norm() < 0.05, "{:?}", t.position);
        }
        for t in &tracks[kept.len()..] {
            assert_ne!(t.status, TrackStatus::Tracked, "{t:?}");
        }
    }

    #[test]
    fn flat_and_out_of_bounds_points_are_flagged() {
        let a = render(64, 64, |_, _| 0.5);
        let p = Pyramid::new(&a, 2).expect("p");
        let pts = [
            Vector2::new(30.0f32, 30.0),
            Vector2::new(-3.0, 10.0),
            Vector2::new(f32::NAN, 1.0),
        ];
        let t = track_features(&p, &p, &pts, None, &KltConfig::default()).expect("track");
        assert_eq!(t[0].status, TrackStatus::LowTexture);
        assert_eq!(t[1].status, TrackStatus::OutOfBounds);
        assert_eq!(t[2].status, TrackStatus::OutOfBounds);
    }

    #[test]
    fn input_errors() {
        let a = render(64, 64, texture);
        let pa = Pyramid::new(&a, 2).expect("a");
        let pb = Pyramid::new(&a, 3).expect("b");
        let pts = [Vector2::new(30.0f32, 30.0)];
        assert!(matches!(
            track_features(&pa, &pb, &pts, None, &KltConfig::default()),
            Err(Error::SizeMismatch { .. })
        ));
        let small = Pyramid::new(&render(60, 64, texture), 2).expect("s");
        assert!(matches!(
            track_features(&pa, &small, &pts, None, &KltConfig::default()),
            Err(Error::SizeMismatch { .. })
        ));
        assert!(matches!(
            track_features(&pa, &pa, &pts, Some(&[]), &KltConfig::default()),
            Err(Error::SizeMismatch { .. })
        ));
        let rgb = Pyramid::new(&ImageF32::zeros(64, 64, 3).expect("rgb"), 2).expect("p");
        assert!(matches!(
            track_features(&rgb, &rgb, &pts, None, &KltConfig::default()),
            Err(Error::InvalidInput { .. })
        ));
        let bad = KltConfig {
            window_radius: 0,
            ..Default::default()
        };
        assert!(matches!(
            track_features(&pa, &pa, &pts, None, &bad),
            Err(Error::InvalidInput { .. })
        ));
    }

    #[test]
    fn grid_sampling_matches_pointwise_bilinear() {
        let img = render(40, 30, texture);
        let mut grid = vec![0.0; 49];
        // Inside (fast path), straddling the border (clamped path).
        for c in [Vector2::new(17.3f32, 12.8), Vector2::new(1.6, 28.2)] {
            sample_grid(&img, &c, 3, &mut grid);
            for dy in 0..7 {
                for dx in 0..7 {
                    let v = bilinear(&img, c.x + dx as f32 - 3.0, c.y + dy as f32 - 3.0);
                    assert!((grid[dy * 7 + dx] - v).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn bilinear_is_exact_on_affine_functions() {
        let img = render(10, 8, |x, y| 0.1 * x - 0.05 * y + 0.3);
        for &(x, y) in &[(0.0f32, 0.0f32), (3.25, 4.75), (8.9, 6.1), (9.0, 7.0)] {
            let v = bilinear(&img, x, y);
            assert!((v - (0.1 * x - 0.05 * y + 0.3)).abs() < 1e-6);
        }
        // Clamped outside.
        assert!((bilinear(&img, -5.0, 0.0) - 0.3).abs() < 1e-6);
    }
}
