//! Bad input: a clear error or a documented cull, never a panic, never a NaN in the outputs.

use nalgebra::Vector3;

use super::camera;
use crate::error::Error;
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3, So3};
use crate::imgproc::ImageF32;
use crate::render::cpu::CpuRasterizer;
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
};

fn push(map: &mut GaussianMap, mean: [f32; 3], q: [f32; 4], s: [f32; 3], o: f32, c: [f32; 3]) {
    map.means.push(mean);
    map.rotations.push(q);
    map.log_scales.push(s);
    map.opacity_logits.push(o);
    map.colors.push(c);
    map.created_by_keyframe.push(0);
    map.observation_count.push(0);
}

fn good_camera() -> Camera {
    camera(Se3::identity(), 40.0, 23.5, 19.5, 48, 40)
}

const ID: [f32; 4] = [1.0, 0.0, 0.0, 0.0];
const S: [f32; 3] = [-3.0, -3.0, -3.0];

#[test]
fn non_finite_and_degenerate_gaussians_are_culled_and_counted() {
    let nan = f32::NAN;
    let inf = f32::INFINITY;
    let mut map = GaussianMap::new();
    // Two healthy Gaussians around the bad ones.
    push(&mut map, [0.0, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);
    push(&mut map, [nan, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);
    push(&mut map, [0.0, inf, 2.0], ID, S, 0.0, [0.5; 3]);
    push(&mut map, [0.0, 0.0, 2.0], [0.0; 4], S, 0.0, [0.5; 3]);
    push(
        &mut map,
        [0.0, 0.0, 2.0],
        [1e-13, 0.0, 0.0, 0.0],
        S,
        0.0,
        [0.5; 3],
    );
    push(
        &mut map,
        [0.0, 0.0, 2.0],
        [nan, 0.0, 0.0, 1.0],
        S,
        0.0,
        [0.5; 3],
    );
    push(
        &mut map,
        [0.0, 0.0, 2.0],
        ID,
        [inf, 0.0, 0.0],
        0.0,
        [0.5; 3],
    );
    push(
        &mut map,
        [0.0, 0.0, 2.0],
        ID,
        [-inf, -3.0, -3.0],
        0.0,
        [0.5; 3],
    );
    push(&mut map, [0.0, 0.0, 2.0], ID, S, nan, [0.5; 3]);
    push(&mut map, [0.0, 0.0, 2.0], ID, S, inf, [0.5; 3]);
    push(&mut map, [0.0, 0.0, 2.0], ID, S, 0.0, [0.5, nan, 0.5]);
    // Covariance overflows f32 (exp(60)^2 * (f/z)^2 > f32::MAX).
    push(&mut map, [0.0, 0.0, 2.0], ID, [60.0; 3], 0.0, [0.5; 3]);
    let invalid = 11;
    assert_eq!(map.len(), invalid + 1);
    // Valid edge cases: a zero-size (point) Gaussian is a 0.3 px-dilated dot; a tiny but
    // non-degenerate quaternion is normalised; extreme logits saturate the opacity; a mean at
    // f32::MAX projects to infinity and is off screen.
    push(&mut map, [0.1, 0.0, 2.0], ID, [-60.0; 3], 0.0, [0.5; 3]);
    push(
        &mut map,
        [0.0, 0.1, 2.0],
        [1e-6, 0.0, 1e-6, 0.0],
        S,
        0.0,
        [0.5; 3],
    );
    push(&mut map, [0.0, -0.1, 2.0], ID, S, 100.0, [0.5; 3]);
    push(&mut map, [-0.1, 0.0, 2.0], ID, S, -100.0, [0.5; 3]);
    push(&mut map, [f32::MAX, f32::MAX, 2.0], ID, S, 0.0, [0.5; 3]);
    let at_max = map.len() - 1;
    // A Gaussian far larger than the image (finite covariance) and one far off screen.
    let huge = map.len();
    push(&mut map, [0.0, 0.0, 3.0], ID, [8.0; 3], -2.0, [0.2; 3]);
    let off_screen = map.len();
    push(&mut map, [1e6, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);
    push(&mut map, [0.0, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);

    let mut r = CpuRasterizer::new();
    let cam = good_camera();
    let out = r
        .render(&map, &cam, &RenderOptions::default())
        .expect("render with bad Gaussians");
    assert_eq!(out.stats.culled_invalid, invalid);
    for i in 1..=invalid {
        assert_eq!(out.radii[i], 0, "invalid Gaussian {i} has a radius");
        assert_eq!(out.touched[i], 0);
    }
    assert_eq!(out.radii[off_screen], 0, "off-screen Gaussian has a radius");
    assert_eq!(out.radii[at_max], 0, "Gaussian at f32::MAX has a radius");
    assert!(
        out.radii[huge] > 1000,
        "huge Gaussian radius {}",
        out.radii[huge]
    );
    assert_eq!(out.stats.visible, map.len() - invalid - 2);
    for img in [&out.color, &out.depth, &out.opacity] {
        assert!(img.data().iter().all(|v| v.is_finite()));
    }
    assert!(out.opacity.data().iter().any(|&v| v > 0.1));

    let ones = ImageF32::filled(48, 40, 3, 1.0).expect("image");
    let one = ImageF32::filled(48, 40, 1, 1.0).expect("image");
    let up = OutputGradients {
        color: Some(&ones),
        depth: Some(&one),
        opacity: Some(&one),
    };
    let mut g = Gradients::default();
    r.backward(&up, GradientRequest::All, &mut g)
        .expect("backward with bad Gaussians");
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    assert!(finite(g.means.as_flattened()));
    assert!(finite(g.rotations.as_flattened()));
    assert!(finite(g.log_scales.as_flattened()));
    assert!(finite(&g.opacity_logits));
    assert!(finite(g.colors.as_flattened()));
    assert!(finite(&g.mean2d_ndc_norm));
    assert!(g.pose.iter().all(|v| v.is_finite()));
    for i in 1..=invalid {
        assert_eq!(g.means[i], [0.0; 3]);
        assert_eq!(g.rotations[i], [0.0; 4]);
        assert_eq!(g.opacity_logits[i], 0.0);
    }
    assert!(g.means[0].iter().any(|&v| v != 0.0));
}

#[test]
fn invalid_cameras_are_errors() {
    let map = GaussianMap::new();
    let opts = RenderOptions::default();
    let mut r = CpuRasterizer::new();
    let mut out = RenderOutput::new(4, 4).expect("output");
    let k = Intrinsics {
        fx: 40.0,
        fy: 40.0,
        cx: 2.0,
        cy: 2.0,
        width: 48,
        height: 40,
    };
    let bad = [
        Intrinsics { fx: 0.0, ..k },
        Intrinsics { fy: -1.0, ..k },
        Intrinsics { fx: f64::NAN, ..k },
        Intrinsics {
            cx: f64::INFINITY,
            ..k
        },
        Intrinsics { width: 0, ..k },
        Intrinsics { height: 0, ..k },
        Intrinsics {
            width: 100_000,
            ..k
        },
    ];
    for intr in bad {
        let cam = Camera::new(Se3::identity(), intr);
        let e = r.forward(&map, &cam, &opts, &mut out);
        assert!(
            matches!(e, Err(Error::InvalidInput { .. })),
            "{intr:?} gave {e:?}"
        );
    }
    let mut cam = Camera::new(Se3::identity(), k);
    cam.t_cw.translation = Vector3::new(0.0, f64::NAN, 0.0);
    assert!(matches!(
        r.forward(&map, &cam, &opts, &mut out),
        Err(Error::InvalidInput { .. })
    ));
    // A failed forward leaves no state for a backward to use, not even an older forward's.
    r.forward(&map, &Camera::new(Se3::identity(), k), &opts, &mut out)
        .expect("good forward");
    assert!(r.forward(&map, &cam, &opts, &mut out).is_err());
    let mut g = Gradients::default();
    assert!(matches!(
        r.backward(&OutputGradients::default(), GradientRequest::Pose, &mut g),
        Err(Error::InvalidState(_))
    ));
}

#[test]
fn invalid_options_are_errors() {
    let map = GaussianMap::new();
    let cam = good_camera();
    let mut r = CpuRasterizer::new();
    let d = RenderOptions::default();
    for opts in [
        RenderOptions {
            near: f32::NAN,
            ..d
        },
        RenderOptions { near: -0.1, ..d },
        RenderOptions {
            background: [0.0, f32::INFINITY, 0.0],
            ..d
        },
        RenderOptions {
            fov_clamp_margin: Some(f32::NAN),
            ..d
        },
        RenderOptions {
            fov_clamp_margin: Some(-1.0),
            ..d
        },
    ] {
        assert!(
            matches!(r.render(&map, &cam, &opts), Err(Error::InvalidInput { .. })),
            "{opts:?}"
        );
    }
    // near = 0 is allowed: everything strictly in front renders.
    let ok = RenderOptions { near: 0.0, ..d };
    assert!(r.render(&map, &cam, &ok).is_ok());
}

#[test]
fn inconsistent_map_storage_is_an_error() {
    let mut map = GaussianMap::new();
    push(&mut map, [0.0, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);
    map.colors.pop();
    let e = CpuRasterizer::new().render(&map, &good_camera(), &RenderOptions::default());
    assert!(matches!(e, Err(Error::SizeMismatch { .. })), "{e:?}");
}

#[test]
fn bad_upstream_gradients_are_errors() {
    let mut r = CpuRasterizer::new();
    let mut g = Gradients::default();
    let none = OutputGradients::default();
    assert!(matches!(
        r.backward(&none, GradientRequest::All, &mut g),
        Err(Error::InvalidState(_))
    ));
    let mut map = GaussianMap::new();
    push(&mut map, [0.0, 0.0, 2.0], ID, S, 0.0, [0.5; 3]);
    r.render(&map, &good_camera(), &RenderOptions::default())
        .expect("render");
    let wrong_size = ImageF32::zeros(40, 48, 3).expect("image");
    let wrong_channels = ImageF32::zeros(48, 40, 1).expect("image");
    let mut nan = ImageF32::zeros(48, 40, 1).expect("image");
    nan.set(3, 4, 0, f32::NAN);
    for up in [
        OutputGradients {
            color: Some(&wrong_size),
            ..none
        },
        OutputGradients {
            color: Some(&wrong_channels),
            ..none
        },
        OutputGradients {
            depth: Some(&wrong_size),
            ..none
        },
    ] {
        assert!(matches!(
            r.backward(&up, GradientRequest::All, &mut g),
            Err(Error::SizeMismatch { .. })
        ));
    }
    let up = OutputGradients {
        opacity: Some(&nan),
        ..none
    };
    assert!(matches!(
        r.backward(&up, GradientRequest::Pose, &mut g),
        Err(Error::InvalidInput { .. })
    ));
    // The normal-equations weights are checked the same way.
    for (weights, is_size) in [
        (
            crate::render::OutputWeights {
                color: Some(&wrong_size),
                ..Default::default()
            },
            true,
        ),
        (
            crate::render::OutputWeights {
                opacity: Some(&nan),
                ..Default::default()
            },
            false,
        ),
    ] {
        let e = r.backward(&none, GradientRequest::PoseNormalEquations(weights), &mut g);
        assert!(
            matches!(
                (&e, is_size),
                (Err(Error::SizeMismatch { .. }), true) | (Err(Error::InvalidInput { .. }), false)
            ),
            "{e:?}"
        );
    }
    // All-zero upstream gradients give all-zero gradients.
    r.backward(&none, GradientRequest::All, &mut g)
        .expect("zero backward");
    assert_eq!(g.means, vec![[0.0; 3]]);
    assert_eq!(g.pose, nalgebra::Vector6::zeros());
}

#[test]
fn camera_inside_a_gaussian_and_behind_everything() {
    // The camera sits inside a large Gaussian (its mean 0.05 in front of the camera, inside the
    // near plane) and looks away from the rest: everything culled, background only.
    let t_cw = Se3::new(
        So3::exp(&Vector3::new(0.0, std::f64::consts::PI, 0.0)),
        Vector3::zeros(),
    );
    let cam = Camera::new(t_cw, good_camera().intrinsics);
    let mut map = GaussianMap::new();
    push(&mut map, [0.0, 0.0, -0.05], ID, [1.0; 3], 3.0, [0.5; 3]);
    push(&mut map, [0.0, 0.0, 5.0], ID, S, 3.0, [0.5; 3]);
    let opts = RenderOptions {
        background: [0.3; 3],
        ..RenderOptions::default()
    };
    let out = CpuRasterizer::new()
        .render(&map, &cam, &opts)
        .expect("render");
    assert_eq!(out.stats.visible, 0);
    assert!(out.color.data().iter().all(|&v| v == 0.3));
}
