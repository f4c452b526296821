//! Closed forms through the production (`f32`) path.

use nalgebra::Vector3;

use super::camera;
use crate::gaussians::GaussianMap;
use crate::geometry::Se3;
use crate::render::cpu::CpuRasterizer;
use crate::render::{ALPHA_MIN, Camera, Rasterizer, RenderOptions, RenderOutput};

const W: u32 = 48;
const H: u32 = 40;
const F: f64 = 50.0;

fn centred_camera() -> Camera {
    // Integer principal point: a mean on the optical axis projects onto pixel (24, 20).
    camera(Se3::identity(), F, 24.0, 20.0, W, H)
}

fn logit(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

fn push(map: &mut GaussianMap, mean: [f32; 3], q: [f32; 4], s: [f32; 3], o: f32, c: [f32; 3]) {
    map.means.push(mean);
    map.rotations.push(q);
    map.log_scales.push(s);
    map.opacity_logits.push(o);
    map.colors.push(c);
    map.created_by_keyframe.push(0);
    map.observation_count.push(0);
}

fn render(map: &GaussianMap, opts: &RenderOptions) -> RenderOutput {
    let mut r = CpuRasterizer::new();
    r.render(map, &centred_camera(), opts)
        .expect("closed-form render")
}

#[test]
fn single_isotropic_gaussian_peak_and_falloff() {
    let (z, s, o) = (2.0f64, 0.04f64, 0.8f64);
    let color = [0.9f32, 0.5, 0.2];
    let bg = [0.1f32, 0.2, 0.3];
    let mut map = GaussianMap::new();
    // Unnormalised quaternion: only its direction matters.
    push(
        &mut map,
        [0.0, 0.0, z as f32],
        [3.0, 0.0, 0.0, 0.0],
        [(s.ln()) as f32; 3],
        logit(o),
        color,
    );
    let opts = RenderOptions {
        background: bg,
        ..RenderOptions::default()
    };
    let out = render(&map, &opts);
    // Sigma_2D = (f s / z)^2 I + 0.3 I.
    let var = (F * s / z).powi(2) + 0.3;
    assert_eq!(out.radii[0], (3.0 * var.sqrt()).ceil() as u32);
    let mut touched = 0;
    let mut max_err = 0.0f64;
    for y in 0..H as usize {
        for x in 0..W as usize {
            let d2 = (x as f64 - 24.0).powi(2) + (y as f64 - 20.0).powi(2);
            let mut a = o * (-0.5 * d2 / var).exp();
            if a < f64::from(ALPHA_MIN) {
                a = 0.0;
            } else if 1.0 - a > 0.5 {
                touched += 1;
            }
            for c in 0..3 {
                let want = f64::from(color[c]) * a + (1.0 - a) * f64::from(bg[c]);
                max_err = max_err.max((f64::from(out.color.get(x, y, c)) - want).abs());
            }
            max_err = max_err.max((f64::from(out.depth.get(x, y, 0)) - z * a).abs());
            max_err = max_err.max((f64::from(out.opacity.get(x, y, 0)) - a).abs());
        }
    }
    assert!(max_err < 2e-6, "max error {max_err}");
    // The peak is exact at the centre pixel.
    assert!((f64::from(out.opacity.get(24, 20, 0)) - o).abs() < 1e-6);
    assert_eq!(out.touched[0], touched);
    assert_eq!(out.stats.visible, 1);
    assert_eq!(out.stats.intersections, 1);
}

#[test]
fn anisotropic_gaussian_matches_rotated_covariance() {
    // Rotation by 2 * 15 degrees about the optical axis; scales 0.08 and 0.04 in the image plane.
    let half = 15f64.to_radians();
    let (z, o) = (2.0f64, 0.7f64);
    let (s1, s2) = (0.08f64, 0.04f64);
    let mut map = GaussianMap::new();
    push(
        &mut map,
        [0.0, 0.0, z as f32],
        [half.cos() as f32, 0.0, 0.0, half.sin() as f32],
        [s1.ln() as f32, s2.ln() as f32, (0.01f64).ln() as f32],
        logit(o),
        [1.0, 1.0, 1.0],
    );
    let out = render(&map, &RenderOptions::default());
    let (c, sn) = ((2.0 * half).cos(), (2.0 * half).sin());
    let k = (F / z).powi(2);
    let (v1, v2) = (k * s1 * s1, k * s2 * s2);
    let a = c * c * v1 + sn * sn * v2 + 0.3;
    let b = c * sn * (v1 - v2);
    let cc = sn * sn * v1 + c * c * v2 + 0.3;
    let det = a * cc - b * b;
    let mut max_err = 0.0f64;
    for y in 0..H as usize {
        for x in 0..W as usize {
            let (dx, dy) = (x as f64 - 24.0, y as f64 - 20.0);
            let q = (cc * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
            let mut al = o * (-0.5 * q).exp();
            if al < f64::from(ALPHA_MIN) {
                al = 0.0;
            }
            // (The tile rectangle here holds every pixel where alpha passes 1/255.)
            max_err = max_err.max((f64::from(out.opacity.get(x, y, 0)) - al).abs());
        }
    }
    assert!(max_err < 2e-6, "max error {max_err}");
}

#[test]
fn opaque_front_gaussian_hides_the_one_behind() {
    let front_c = [1.0f32, 0.0, 0.0];
    let back_c = [0.0f32, 1.0, 0.0];
    let bg = [0.0f32, 0.0, 1.0];
    let o_back = 0.6f64;
    // The back Gaussian comes first in the map: the sort must put it behind.
    let mut map = GaussianMap::new();
    push(
        &mut map,
        [0.0, 0.0, 4.0],
        [1.0, 0.0, 0.0, 0.0],
        [(0.3f32).ln(); 3],
        logit(o_back),
        back_c,
    );
    push(
        &mut map,
        [0.0, 0.0, 2.0],
        [1.0, 0.0, 0.0, 0.0],
        [(0.3f32).ln(); 3],
        10.0,
        front_c,
    );
    let opts = RenderOptions {
        background: bg,
        ..RenderOptions::default()
    };
    let out = render(&map, &opts);
    // Centre pixel: the front alpha is clamped at 0.99, the back one is o_back (d = 0).
    let t1 = 1.0 - 0.99;
    for c in 0..3 {
        let want = 0.99 * f64::from(front_c[c])
            + t1 * o_back * f64::from(back_c[c])
            + t1 * (1.0 - o_back) * f64::from(bg[c]);
        let got = f64::from(out.color.get(24, 20, c));
        assert!((got - want).abs() < 1e-6, "channel {c}: {got} vs {want}");
    }
    let want_depth = 0.99 * 2.0 + t1 * o_back * 4.0;
    assert!((f64::from(out.depth.get(24, 20, 0)) - want_depth).abs() < 1e-5);
    // The back Gaussian's colour moves the centre pixel by at most 1% of its change.
    let mut map2 = map.clone();
    map2.colors[0] = [1.0, 0.0, 0.0];
    let out2 = render(&map2, &opts);
    let delta = (out2.color.get(24, 20, 1) - out.color.get(24, 20, 1)).abs();
    assert!(
        (f64::from(delta) - t1 * o_back).abs() < 1e-6,
        "delta {delta}"
    );
}

#[test]
fn transmittance_cut_off_stops_before_the_gaussian_that_crosses_it() {
    // Five Gaussians stacked on the axis, alpha 0.95 each at the centre pixel: T goes
    // 1, 0.05, 2.5e-3, 1.25e-4 and the fourth would take it to 6.25e-6 < 1e-4.
    let o = 0.95f64;
    let colors = [
        [1.0f32, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 1.0],
    ];
    let bg = [0.5f32, 0.25, 0.125];
    let mut map = GaussianMap::new();
    for (k, c) in colors.iter().enumerate() {
        push(
            &mut map,
            [0.0, 0.0, 2.0 + k as f32],
            [1.0, 0.0, 0.0, 0.0],
            [(0.3f32 * (1.0 + k as f32)).ln(); 3],
            logit(o),
            *c,
        );
    }
    let opts = RenderOptions {
        background: bg,
        ..RenderOptions::default()
    };
    let out = render(&map, &opts);
    let t3 = (1.0 - o).powi(3);
    for ch in 0..3 {
        let mut want = t3 * f64::from(bg[ch]);
        for (k, c) in colors.iter().take(3).enumerate() {
            want += f64::from(c[ch]) * o * (1.0 - o).powi(k as i32);
        }
        let got = f64::from(out.color.get(24, 20, ch));
        assert!((got - want).abs() < 2e-6, "channel {ch}: {got} vs {want}");
    }
    let opacity = f64::from(out.opacity.get(24, 20, 0));
    assert!((opacity - (1.0 - t3)).abs() < 1e-6, "opacity {opacity}");
    // The Gaussians past the cut-off do not reach the centre pixel at all.
    let mut map2 = map.clone();
    map2.colors[3] = [0.0, 0.0, 0.0];
    map2.colors[4] = [1.0, 0.0, 1.0];
    let out2 = render(&map2, &opts);
    for ch in 0..3 {
        assert_eq!(out.color.get(24, 20, ch), out2.color.get(24, 20, ch));
    }
}

#[test]
fn equal_depths_composite_in_index_order() {
    let o = 0.5f64;
    let mk = |first: [f32; 3], second: [f32; 3]| {
        let mut map = GaussianMap::new();
        for c in [first, second] {
            push(
                &mut map,
                [0.0, 0.0, 2.0],
                [1.0, 0.0, 0.0, 0.0],
                [(0.1f32).ln(); 3],
                logit(o),
                c,
            );
        }
        render(&map, &RenderOptions::default())
    };
    let red = [1.0f32, 0.0, 0.0];
    let green = [0.0f32, 1.0, 0.0];
    let a = mk(red, green);
    assert!((a.color.get(24, 20, 0) - 0.5).abs() < 1e-6);
    assert!((a.color.get(24, 20, 1) - 0.25).abs() < 1e-6);
    let b = mk(green, red);
    assert!((b.color.get(24, 20, 0) - 0.25).abs() < 1e-6);
    assert!((b.color.get(24, 20, 1) - 0.5).abs() < 1e-6);
}

#[test]
fn near_plane_culls_at_and_behind_it() {
    let opts = RenderOptions {
        near: 0.5,
        ..RenderOptions::default()
    };
    let mut map = GaussianMap::new();
    for z in [0.5f32, 0.5001, -3.0, 1.0] {
        push(
            &mut map,
            [0.0, 0.0, z],
            [1.0, 0.0, 0.0, 0.0],
            [(0.01f32).ln(); 3],
            0.0,
            [1.0; 3],
        );
    }
    let out = render(&map, &opts);
    assert_eq!(out.stats.visible, 3 - 1);
    assert_eq!(out.radii[0], 0);
    assert!(out.radii[1] > 0);
    assert_eq!(out.radii[2], 0);
    assert!(out.radii[3] > 0);
    assert_eq!(out.stats.culled_invalid, 0);
}

#[test]
fn empty_map_renders_the_background() {
    let opts = RenderOptions {
        background: [0.25, 0.5, 0.75],
        ..RenderOptions::default()
    };
    let out = render(&GaussianMap::new(), &opts);
    for c in 0..3 {
        assert!(out.color.plane(c).iter().all(|&v| v == opts.background[c]));
    }
    assert!(out.depth.data().iter().all(|&v| v == 0.0));
    assert!(out.opacity.data().iter().all(|&v| v == 0.0));
    assert_eq!(out.stats.intersections, 0);
}

#[test]
fn world_pose_moves_the_projection() {
    // A camera translated by +1 in x sees a world point at x = 1 on its axis.
    let t_cw = Se3::new(
        crate::geometry::So3::identity(),
        Vector3::new(-1.0, 0.0, 0.0),
    );
    let cam = camera(t_cw, F, 24.0, 20.0, W, H);
    let mut map = GaussianMap::new();
    push(
        &mut map,
        [1.0, 0.0, 2.0],
        [1.0, 0.0, 0.0, 0.0],
        [(0.02f32).ln(); 3],
        logit(0.9),
        [1.0; 3],
    );
    let out = CpuRasterizer::new()
        .render(&map, &cam, &RenderOptions::default())
        .expect("render");
    assert!((out.opacity.get(24, 20, 0) - 0.9).abs() < 1e-6);
}
