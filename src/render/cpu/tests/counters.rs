//! The CPU rasterizer's counters: calls counted one per successful pass, and pixel-Gaussian
//! pairs equal to a brute-force count on a scene where each pixel sees at most one Gaussian.

use nalgebra::Vector3;

use super::{MapF64, camera, gaussian_at};
use crate::geometry::Se3;
use crate::imgproc::ImageF32;
use crate::render::{
    CpuRasterizer, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions,
    RenderOutput,
};

/// 64x48 pixels (4x3 tiles); three small Gaussians, each well inside a tile of its own (3 sigma
/// of 2 px), at different depths, so every tile list holds at most one entry.
fn separated_scene() -> (crate::gaussians::GaussianMap, crate::render::Camera) {
    let t_cw = Se3::identity();
    let (f, cx, cy) = (50.0, 32.0, 24.0);
    let cam = camera(t_cw, f, cx, cy, 64, 48);
    let mut map = MapF64::default();
    for (u, v, z) in [(8.0, 8.0, 2.0), (40.0, 24.0, 3.0), (56.0, 40.0, 4.0)] {
        let p_c = Vector3::new((u - cx) * z / f, (v - cy) * z / f, z);
        let s: f64 = 2.0 * z / f;
        map.push(gaussian_at(
            &t_cw,
            p_c,
            [1.0, 0.0, 0.0, 0.0],
            [s.ln(); 3],
            2.0,
            [0.8, 0.4, 0.2],
        ));
    }
    (map.to_f32(), cam)
}

#[test]
fn counters_count_each_successful_pass_and_brute_force_pairs() {
    let (map, cam) = separated_scene();
    let opts = RenderOptions::default();
    let mut r = CpuRasterizer::new();
    let start = r.counters().expect("the CPU rasterizer counts");
    assert_eq!((start.forward_calls, start.backward_calls), (0, 0));
    assert_eq!(start.forward_pairs, Some(0));

    let mut out = RenderOutput::new(64, 48).unwrap();
    r.forward(&map, &cam, &opts, &mut out).unwrap();
    // Brute force: with one Gaussian per tile list, a pixel's loop visits one entry exactly
    // where that Gaussian was composited, i.e. where the opacity is not zero.
    let covered = out.opacity.data().iter().filter(|&&a| a > 0.0).count() as u64;
    assert!(covered > 0);
    let after_forward = r.counters().unwrap();
    assert_eq!(after_forward.forward_calls, 1);
    assert_eq!(after_forward.forward_pairs, Some(covered));
    assert_eq!(
        after_forward.tile_intersections,
        Some(out.stats.intersections as u64)
    );
    assert_eq!(out.stats.intersections, 3);

    // A backward whose upstream is non-zero on the left half only: the pairs of those pixels.
    let (w, h) = (64usize, 48usize);
    let mut up = vec![0.0f32; 3 * w * h];
    let mut left_covered = 0u64;
    for y in 0..h {
        for x in 0..w / 2 {
            up[y * w + x] = 1.0;
            left_covered += u64::from(out.opacity.data()[y * w + x] > 0.0);
        }
    }
    let up = ImageF32::from_planar(w, h, 3, up).unwrap();
    let upstream = OutputGradients {
        color: Some(&up),
        depth: None,
        opacity: None,
    };
    let mut grads = Gradients::default();
    r.backward(&upstream, GradientRequest::All, &mut grads)
        .unwrap();
    r.backward(&upstream, GradientRequest::Pose, &mut grads)
        .unwrap();
    let d = r.counters().unwrap() - after_forward;
    assert_eq!((d.forward_calls, d.backward_calls), (0, 2));
    assert_eq!(d.backward_pairs, Some(2 * left_covered));
    assert!(d.backward_seconds > 0.0);

    // A refused call counts nothing: a backward after a failed forward.
    let before = r.counters().unwrap();
    let bad = cam;
    let mut bad_opts = opts;
    bad_opts.near = -1.0;
    assert!(r.forward(&map, &bad, &bad_opts, &mut out).is_err());
    assert!(
        r.backward(&upstream, GradientRequest::All, &mut grads)
            .is_err()
    );
    assert_eq!(r.counters().unwrap(), before);

    // Three more forwards: three more calls, three times the pairs.
    for _ in 0..3 {
        r.forward(&map, &cam, &opts, &mut out).unwrap();
    }
    let d = r.counters().unwrap() - before;
    assert_eq!((d.forward_calls, d.backward_calls), (3, 0));
    assert_eq!(d.forward_pairs, Some(3 * covered));
}
