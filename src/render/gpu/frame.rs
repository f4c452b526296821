//! What the host writes for the stages to read: the `Frame` uniform of `common.wgsl` (camera,
//! options and sizes of one forward, in the CPU rasterizer's rounding) and the packed
//! per-Gaussian parameter buffer.

use std::ops::Range;

use bytemuck::{Pod, Zeroable};

use crate::gaussians::GaussianMap;
use crate::render::{Camera, RenderOptions, TILE_SIZE};

/// Floats per Gaussian in the parameter buffer (4 x vec4).
pub(crate) const PARAM_FLOATS: usize = 16;

/// The `Frame` uniform of `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct Frame {
    pub r0: [f32; 4],
    pub r1: [f32; 4],
    pub r2: [f32; 4],
    pub intr: [f32; 4],
    pub lim: [f32; 4],
    pub bg: [f32; 4],
    /// Width, height, tiles in x, tiles in y.
    pub size: [u32; 4],
    /// Gaussians, tangent clamp on, deterministic, intersections (set after the projection).
    pub size2: [u32; 4],
    /// `mode[0]`: the backward computes per-Gaussian gradients (the forward leaves it 0).
    pub mode: [u32; 4],
}

/// Packs Gaussians `range` of `map` (lengths validated) as the parameter buffer's layout.
pub(crate) fn pack_params(map: &GaussianMap, range: Range<usize>, out: &mut Vec<f32>) {
    out.clear();
    out.reserve(range.len() * PARAM_FLOATS);
    for i in range {
        let (m, q, s, c) = (
            map.means[i],
            map.rotations[i],
            map.log_scales[i],
            map.colors[i],
        );
        out.extend_from_slice(&[
            m[0],
            m[1],
            m[2],
            map.opacity_logits[i],
            q[0],
            q[1],
            q[2],
            q[3],
            s[0],
            s[1],
            s[2],
            0.0,
            c[0],
            c[1],
            c[2],
            0.0,
        ]);
    }
}

/// The uniform for `camera` and `options` (both validated), in the CPU's rounding: camera
/// values are `f64` rounded once to `f32`, as `cpu::projection::CameraF::new` does.
pub(crate) fn frame_uniform(
    camera: &Camera,
    options: &RenderOptions,
    n: u32,
    deterministic: bool,
) -> Frame {
    let k = &camera.intrinsics;
    let r = camera.t_cw.rotation.matrix();
    let t = camera.t_cw.translation;
    let row = |i: usize| {
        [
            r[(i, 0)] as f32,
            r[(i, 1)] as f32,
            r[(i, 2)] as f32,
            t[i] as f32,
        ]
    };
    let (wd, ht) = (f64::from(k.width), f64::from(k.height));
    let (lim, clamp_on) = match options.fov_clamp_margin {
        Some(m) => {
            let mx = f64::from(m) * wd / (2.0 * k.fx);
            let my = f64::from(m) * ht / (2.0 * k.fy);
            (
                [
                    ((-0.5 - k.cx) / k.fx - mx) as f32,
                    ((wd - 0.5 - k.cx) / k.fx + mx) as f32,
                    ((-0.5 - k.cy) / k.fy - my) as f32,
                    ((ht - 0.5 - k.cy) / k.fy + my) as f32,
                ],
                1,
            )
        }
        None => ([0.0; 4], 0),
    };
    let tiles_x = k.width.div_ceil(TILE_SIZE);
    let tiles_y = k.height.div_ceil(TILE_SIZE);
    let bg = options.background;
    Frame {
        r0: row(0),
        r1: row(1),
        r2: row(2),
        intr: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
        lim,
        bg: [bg[0], bg[1], bg[2], options.near],
        size: [k.width, k.height, tiles_x, tiles_y],
        size2: [n, clamp_on, u32::from(deterministic), 0],
        mode: [0; 4],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The value of `const NAME: f32 = EXPR;` in `common.wgsl`, for a plain number or `1.0 / x`.
    fn wgsl_const(name: &str) -> Option<f32> {
        let source = include_str!("../../../shaders/common.wgsl");
        let line = source
            .lines()
            .find(|l| l.starts_with(&format!("const {name}: f32 =")))?;
        let rhs = line.split('=').nth(1)?.trim().trim_end_matches(';');
        match rhs.split_once('/') {
            Some((a, b)) => Some(a.trim().parse::<f32>().ok()? / b.trim().parse::<f32>().ok()?),
            None => rhs.parse().ok(),
        }
    }

    #[test]
    fn wgsl_rule_constants_are_the_rust_ones() {
        use crate::render::{
            ALPHA_MAX, ALPHA_MIN, COV2D_DILATION, MIN_QUATERNION_NORM2, TOUCHED_TRANSMITTANCE,
            TRANSMITTANCE_MIN,
        };
        for (name, want) in [
            ("ALPHA_MAX", ALPHA_MAX),
            ("ALPHA_MIN", ALPHA_MIN),
            ("TRANSMITTANCE_MIN", TRANSMITTANCE_MIN),
            ("TOUCHED_TRANSMITTANCE", TOUCHED_TRANSMITTANCE),
            ("COV2D_DILATION", COV2D_DILATION),
            ("MIN_QUATERNION_NORM2", MIN_QUATERNION_NORM2),
        ] {
            let got = wgsl_const(name);
            assert_eq!(
                got.map(f32::to_bits),
                Some(want.to_bits()),
                "{name}: {got:?}"
            );
        }
    }

    #[test]
    fn frame_uniform_rounds_the_camera_like_the_cpu() {
        use crate::geometry::{Intrinsics, Se3};
        let k = Intrinsics::new(500.0, 480.0, 320.5, 190.25, 640, 384).expect("intrinsics");
        let tau = nalgebra::Vector6::new(0.1, -0.2, 0.3, 0.05, -0.02, 0.01);
        let cam = Camera::new(Se3::exp(&tau), k);
        let opts = RenderOptions::default();
        let f = frame_uniform(&cam, &opts, 7, true);
        let r = cam.t_cw.rotation.matrix();
        assert_eq!(f.r1[2], r[(1, 2)] as f32);
        assert_eq!(f.r2[3], cam.t_cw.translation.z as f32);
        let mx = 0.3f64 * 640.0 / (2.0 * 500.0);
        assert_eq!(f.lim[1], ((640.0 - 0.5 - 320.5) / 500.0 + mx) as f32);
        assert_eq!(f.size, [640, 384, 40, 24]);
        assert_eq!(f.size2, [7, 1, 1, 0]);
        assert_eq!(f.bg[3], opts.near);
        let no_clamp = RenderOptions {
            fov_clamp_margin: None,
            ..opts
        };
        assert_eq!(frame_uniform(&cam, &no_clamp, 7, false).size2, [7, 0, 0, 0]);
    }

    #[test]
    fn frame_uniform_has_the_wgsl_size() {
        use crate::render::gpu::pipelines::{FRAME_BYTES, REDUCE_PARAMS_BYTES};
        use crate::render::gpu::reduce::ReduceParams;
        assert_eq!(std::mem::size_of::<Frame>() as u64, FRAME_BYTES);
        assert_eq!(
            std::mem::size_of::<ReduceParams>() as u64,
            REDUCE_PARAMS_BYTES
        );
    }
}
