use super::super::triangulation::{TriangulationMethod, parallax_angle, triangulate_two_view};
use super::*;
use crate::rng::Pcg32;

fn kitti() -> Intrinsics {
    Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).expect("k")
}

fn normalised(k: &Intrinsics, p: &Vector2<f64>) -> Vector2<f64> {
    Vector2::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy)
}

fn rotation_error_deg(a: &So3, b: &So3) -> f64 {
    (*a * b.inverse()).angle().to_degrees()
}

fn direction_error_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

/// Fits the sign/scale of `e` to `truth` and returns the residual norm.
fn essential_distance(e: &Matrix3<f64>, truth: &Matrix3<f64>) -> f64 {
    let t = truth / truth.norm();
    let e = e / e.norm();
    (e - t).norm().min((e + t).norm())
}

#[test]
fn five_point_noise_free_contains_the_truth() {
    let mut rng = Pcg32::new(31);
    let (mut worst, mut total) = (0.0f64, 0usize);
    for trial in 0..100 {
        let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.3;
        let t = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let t_21 = Se3::new(So3::exp(&w), t);
        let truth = essential_from_pose(&t_21);
        let mut x1 = Vec::new();
        let mut x2 = Vec::new();
        while x1.len() < 5 {
            let p1 = Vector3::new(
                rng.normal() * 3.0,
                rng.normal() * 3.0,
                4.0 + 10.0 * rng.next_f64(),
            );
            let p2 = t_21.transform_point(&p1);
            if p2.z > 0.5 {
                x1.push(Vector2::new(p1.x / p1.z, p1.y / p1.z));
                x2.push(Vector2::new(p2.x / p2.z, p2.y / p2.z));
            }
        }
        let es = five_point(&x1, &x2).expect("five point");
        assert!(
            !es.is_empty() && es.len() <= 10,
            "trial {trial}: {} solutions",
            es.len()
        );
        for e in &es {
            // Every solution is an essential matrix satisfying the five constraints.
            assert!(
                e.determinant().abs() < 1e-10,
                "trial {trial}: det {}",
                e.determinant()
            );
            let c = 2.0 * e * e.transpose() * e - (e * e.transpose()).trace() * e;
            assert!(
                c.norm() < 1e-10,
                "trial {trial}: trace constraint {}",
                c.norm()
            );
            for (a, b) in x1.iter().zip(&x2) {
                let r = Vector3::new(b.x, b.y, 1.0).dot(&(e * Vector3::new(a.x, a.y, 1.0)));
                assert!(r.abs() < 1e-10, "trial {trial}: epipolar residual {r}");
            }
        }
        let best = es
            .iter()
            .map(|e| essential_distance(e, &truth))
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-6, "trial {trial}: best distance {best}");
        worst = worst.max(best);
        total += es.len();
    }
    println!(
        "5-point, 100 noise-free trials: worst distance of the best solution to the truth {worst:.2e}, {:.1} solutions on average",
        total as f64 / 100.0
    );
}

#[test]
fn bad_input_gives_errors_not_poses() {
    let k = kitti();
    let cfg = EssentialConfig::default();
    let p: Vec<Vector2<f64>> = (0..20)
        .map(|i| Vector2::new(100.0 + 37.0 * i as f64, 50.0 + 13.0 * (i % 7) as f64))
        .collect();
    let q: Vec<Vector2<f64>> = p.iter().map(|v| v + Vector2::new(3.0, 1.0)).collect();
    for n in 0..5 {
        assert!(matches!(
            estimate_relative_pose(&p[..n], &q[..n], &k, &cfg),
            Err(Error::Degenerate { .. })
        ));
        assert!(matches!(
            five_point(&p[..n], &q[..n]),
            Err(Error::Degenerate { .. })
        ));
    }
    assert!(matches!(
        estimate_relative_pose(&p[..10], &q[..9], &k, &cfg),
        Err(Error::SizeMismatch { .. })
    ));
    let mut bad = q.clone();
    bad[3].y = f64::NAN;
    assert!(matches!(
        estimate_relative_pose(&p, &bad, &k, &cfg),
        Err(Error::InvalidInput { .. })
    ));
    assert!(matches!(
        estimate_relative_pose(
            &p,
            &q,
            &k,
            &EssentialConfig {
                threshold_px: -1.0,
                ..cfg
            }
        ),
        Err(Error::InvalidInput { .. })
    ));
    // Coincident correspondences: every E through one epipolar constraint fits them all.
    let same_p = vec![Vector2::new(400.0, 200.0); 30];
    let same_q = vec![Vector2::new(410.0, 203.0); 30];
    assert!(matches!(
        estimate_relative_pose(&same_p, &same_q, &k, &cfg),
        Err(Error::Degenerate { .. })
    ));
    // Points on one line in both images (a plane through both camera centres).
    let t_21 = Se3::new(
        So3::exp(&Vector3::new(0.0, 0.02, 0.0)),
        Vector3::new(-1.0, 0.0, 0.0),
    );
    let (mut lp, mut lq) = (Vec::new(), Vec::new());
    for i in 0..40 {
        let p1 = Vector3::new(-4.0 + 0.2 * i as f64, 0.0, 8.0 + 0.3 * i as f64);
        lp.push(k.project(&p1).expect("front"));
        lq.push(k.project(&t_21.transform_point(&p1)).expect("front"));
    }
    let r = estimate_relative_pose(&lp, &lq, &k, &cfg);
    assert!(matches!(r, Err(Error::Degenerate { .. })), "{r:?}");
}

#[test]
fn decomposition_has_the_truth_and_cheirality_picks_it() {
    let mut rng = Pcg32::new(8);
    let t_21 = Se3::new(
        So3::exp(&Vector3::new(0.05, -0.2, 0.03)),
        Vector3::new(0.3, 0.1, -0.9).normalize(),
    );
    let e = essential_from_pose(&t_21) * -2.5; // any scale and sign
    let cands = decompose_essential(&e).expect("decompose");
    let found = cands.iter().any(|c| {
        rotation_error_deg(&c.rotation, &t_21.rotation) < 1e-9
            && (c.translation - t_21.translation).norm() < 1e-9
    });
    assert!(found);
    let (mut x1, mut x2) = (Vec::new(), Vec::new());
    for _ in 0..20 {
        let p1 = Vector3::new(rng.normal(), rng.normal(), 5.0 + rng.next_f64());
        let p2 = t_21.transform_point(&p1);
        x1.push(Vector2::new(p1.x / p1.z, p1.y / p1.z));
        x2.push(Vector2::new(p2.x / p2.z, p2.y / p2.z));
    }
    let (best, count) = choose_by_cheirality(&e, &x1, &x2, &[true; 20]).expect("choose");
    assert_eq!(count, 20);
    assert!(rotation_error_deg(&best.rotation, &t_21.rotation) < 1e-9);
    assert!((best.translation - t_21.translation).norm() < 1e-9);
    assert!(decompose_essential(&Matrix3::identity()).is_err());
    assert!(decompose_essential(&Matrix3::from_element(f64::NAN)).is_err());
}

#[test]
fn sampson_gradient_and_pose_jacobian_match_finite_differences() {
    let k = kitti();
    let kinv = k_inverse(&k);
    let t_21 = Se3::new(
        So3::exp(&Vector3::new(0.02, 0.1, -0.04)),
        Vector3::new(0.2, -0.1, 1.0).normalize(),
    );
    let p1 = Vector2::new(400.0, 120.0);
    let p2 = Vector2::new(431.0, 140.0);
    let f = kinv.transpose() * essential_from_pose(&t_21) * kinv;
    let (_, g) = sampson_with_gradient(&f, &p1, &p2);
    let h = 1e-7 * f.norm();
    for i in 0..3 {
        for j in 0..3 {
            let mut fp = f;
            fp[(i, j)] += h;
            let mut fm = f;
            fm[(i, j)] -= h;
            let fd =
                (sampson_distance(&fp, &p1, &p2) - sampson_distance(&fm, &p1, &p2)) / (2.0 * h);
            assert!(
                (fd - g[(i, j)]).abs() < 1e-5 * (1.0 + g[(i, j)].abs()),
                "dF {i}{j}: {} vs {fd}",
                g[(i, j)]
            );
        }
    }
    let (_, jac) = residual_and_jacobian(&t_21, &kinv, &p1, &p2);
    let res = |t: &Se3| {
        let f = kinv.transpose() * essential_from_pose(t) * kinv;
        sampson_distance(&f, &p1, &p2)
    };
    let h = 1e-6;
    for d in 0..5 {
        let mut s = SMatrix::<f64, 5, 1>::zeros();
        s[d] = h;
        let rp = res(&apply_step(&t_21, &s));
        s[d] = -h;
        let rm = res(&apply_step(&t_21, &s));
        let fd = (rp - rm) / (2.0 * h);
        assert!(
            (fd - jac[d]).abs() < 1e-5 * (1.0 + jac[d].abs()),
            "param {d}: {} vs {fd}",
            jac[d]
        );
    }
}

/// A scene for the RANSAC tests: world points (in frame 1), the true relative pose, noise and
/// outliers; returns the pixels and the truth mask.
struct Scene {
    p1: Vec<Vector3<f64>>,
    px1: Vec<Vector2<f64>>,
    px2: Vec<Vector2<f64>>,
    inlier: Vec<bool>,
}

fn make_scene(
    rng: &mut Pcg32,
    k: &Intrinsics,
    t_21: &Se3,
    points: impl Fn(&mut Pcg32) -> Vector3<f64>,
    n: usize,
    noise_px: f64,
    outlier_ratio: f64,
) -> Scene {
    let in_image = |p: &Vector2<f64>| {
        p.x >= 0.0 && p.y >= 0.0 && p.x <= k.width as f64 - 1.0 && p.y <= k.height as f64 - 1.0
    };
    let mut s = Scene {
        p1: vec![],
        px1: vec![],
        px2: vec![],
        inlier: vec![],
    };
    while s.p1.len() < n {
        let p1 = points(rng);
        let (Some(a), Some(b)) = (k.project(&p1), k.project(&t_21.transform_point(&p1))) else {
            continue;
        };
        if !in_image(&a) || !in_image(&b) {
            continue;
        }
        let noise = |rng: &mut Pcg32| Vector2::new(rng.normal(), rng.normal()) * noise_px;
        s.p1.push(p1);
        s.px1.push(a + noise(rng));
        if rng.next_f64() < outlier_ratio {
            // A wrong match: a random pixel at least 10 px from the right one.
            loop {
                let o = Vector2::new(
                    rng.next_f64() * (k.width as f64 - 1.0),
                    rng.next_f64() * (k.height as f64 - 1.0),
                );
                if (o - b).norm() > 10.0 {
                    s.px2.push(o);
                    break;
                }
            }
            s.inlier.push(false);
        } else {
            s.px2.push(b + noise(rng));
            s.inlier.push(true);
        }
    }
    s
}

/// Runs the estimator on a scene and checks the accuracy targets (rotation and translation
/// direction errors, inlier depth errors), printing them.
///
/// The depth check is over the inliers whose (estimated) parallax is at least
/// `min_parallax_deg`: two views fix a point's depth only as well as its parallax allows
/// (`dz / z ~ sigma / parallax`), so for forward motion the points near the epipole cannot meet
/// 1% at 0.5 px whatever the solver; the all-inlier figures are printed beside.
fn check_scene(
    name: &str,
    k: &Intrinsics,
    t_21: &Se3,
    scene: &Scene,
    seed: u64,
    min_parallax_deg: f64,
) {
    let config = EssentialConfig {
        seed,
        ..Default::default()
    };
    let start = std::time::Instant::now();
    let rel = estimate_relative_pose(&scene.px1, &scene.px2, k, &config).expect(name);
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let dr = rotation_error_deg(&rel.t_21.rotation, &t_21.rotation);
    let dt = direction_error_deg(&rel.t_21.translation, &t_21.translation);
    // Depth on the inliers, with the (unobservable) scale taken from the true baseline.
    let scaled = Se3::new(
        rel.t_21.rotation,
        rel.t_21.translation * t_21.translation.norm(),
    );
    let mut all_err: Vec<f64> = Vec::new();
    let mut gated_err: Vec<f64> = Vec::new();
    let mut wrong = 0;
    for i in 0..scene.p1.len() {
        if !rel.inliers[i] {
            continue;
        }
        if !scene.inlier[i] {
            wrong += 1;
            continue;
        }
        let p = triangulate_two_view(
            &scaled,
            &normalised(k, &scene.px1[i]),
            &normalised(k, &scene.px2[i]),
            TriangulationMethod::Dlt,
        )
        .expect("triangulate");
        let err = (p.z - scene.p1[i].z).abs() / scene.p1[i].z;
        all_err.push(err);
        if parallax_angle(&[Se3::identity(), scaled], &p).to_degrees() >= min_parallax_deg {
            gated_err.push(err);
        }
    }
    let quantile = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    let (all_med, all_p90) = (quantile(&mut all_err, 0.5), quantile(&mut all_err, 0.9));
    let (med, p90) = (quantile(&mut gated_err, 0.5), quantile(&mut gated_err, 0.9));
    let true_inliers = scene.inlier.iter().filter(|&&b| b).count();
    println!(
        "{name} (seed {seed}): rotation error {dr:.4} deg, translation direction error {dt:.4} deg, \
         inliers {}/{} (true {true_inliers}, {wrong} false), {} iterations, {ms:.1} ms; depth error: all inliers \
         median {:.2}% p90 {:.2}%, {} with parallax >= {min_parallax_deg} deg median {:.2}% p90 {:.2}%",
        rel.num_inliers,
        scene.p1.len(),
        rel.ransac_iterations,
        all_med * 100.0,
        all_p90 * 100.0,
        gated_err.len(),
        med * 100.0,
        p90 * 100.0,
    );
    assert!(dr < 0.1, "{name}: rotation error {dr} deg");
    assert!(dt < 1.0, "{name}: translation direction error {dt} deg");
    assert!(med < 0.01, "{name}: median depth error {med}");
    assert!(
        gated_err.len() >= 100,
        "{name}: too few points pass the parallax gate"
    );
    assert!(
        rel.num_inliers as f64 > 0.9 * true_inliers as f64,
        "{name}: inliers"
    );
    // A random match falls within 1 px of its epipolar line, in front of both views, with a
    // probability of about 0.3% in a 1226x370 image.
    let outliers = scene.p1.len() - true_inliers;
    assert!(
        wrong as f64 <= 0.02 * outliers as f64,
        "{name}: {wrong} of {outliers} outliers accepted"
    );
}

/// `T_21` of a camera that moves by `c2` (in frame 1) and turns by `yaw_deg` about its y axis.
fn motion(c2: Vector3<f64>, yaw_deg: f64) -> Se3 {
    let r_21 = So3::exp(&Vector3::new(0.0, yaw_deg.to_radians(), 0.0)).inverse();
    Se3::new(r_21, -r_21.act(&c2))
}

#[test]
fn relative_pose_general_rotations_of_5_degrees_and_more() {
    let k = kitti();
    for (seed, deg) in [(1u64, 5.0f64), (2, 10.0), (3, 15.0), (4, 20.0)] {
        let mut rng = Pcg32::new(seed);
        let axis = Vector3::new(rng.normal(), 3.0 * rng.normal(), rng.normal()).normalize();
        let r_21 = So3::exp(&(axis * deg.to_radians()));
        // A sideways-and-forward step of 2 m (a keyframe baseline at road speed).
        let c2 = Vector3::new(1.8, 0.1, 0.8);
        let t_21 = Se3::new(r_21, -r_21.act(&c2));
        let scene = make_scene(
            &mut rng,
            &k,
            &t_21,
            |r| {
                let z = 4.0 + 16.0 * r.next_f64();
                Vector3::new(
                    (r.next_f64() - 0.5) * 1.7 * z,
                    (r.next_f64() - 0.5) * 0.5 * z,
                    z,
                )
            },
            1000,
            0.5,
            0.3,
        );
        check_scene(&format!("rotation {deg} deg"), &k, &t_21, &scene, seed, 3.0);
    }
}

#[test]
fn relative_pose_forward_motion_epipole_in_image() {
    let k = kitti();
    for (seed, yaw) in [(11u64, 0.0f64), (12, 5.0), (13, -8.0)] {
        let mut rng = Pcg32::new(seed);
        let t_21 = motion(Vector3::new(0.05, 0.0, 2.0), yaw);
        // The epipole in image 1 is the projection of camera 2's centre: near the principal point.
        let epipole = k.project(&Vector3::new(0.05, 0.0, 2.0)).expect("ahead");
        assert!(epipole.x > 0.0 && epipole.x < 1225.0 && epipole.y > 0.0 && epipole.y < 369.0);
        // A street: facades 4-9 m either side, the road 1.65 m below the camera, 4-30 m ahead.
        let scene = make_scene(
            &mut rng,
            &k,
            &t_21,
            |r| {
                let z = 4.0 + 26.0 * r.next_f64();
                if r.next_f64() < 0.6 {
                    let side = if r.next_f64() < 0.5 { -1.0 } else { 1.0 };
                    Vector3::new(
                        side * (4.0 + 5.0 * r.next_f64()),
                        1.65 - 8.0 * r.next_f64(),
                        z,
                    )
                } else {
                    Vector3::new((r.next_f64() - 0.5) * 8.0, 1.65, z)
                }
            },
            1000,
            0.5,
            0.3,
        );
        check_scene(
            &format!("forward, yaw {yaw} deg"),
            &k,
            &t_21,
            &scene,
            seed,
            3.0,
        );
    }
}

#[test]
fn relative_pose_road_plane_dominated() {
    let k = kitti();
    for (seed, yaw) in [(21u64, 5.0f64), (22, -5.0), (23, 10.0)] {
        let mut rng = Pcg32::new(seed);
        let t_21 = motion(Vector3::new(0.1, -0.02, 2.0), yaw);
        // 85% of the points on the road plane (y = 1.65 m, the 8-point solver's degenerate
        // case), the rest on a few poles and a facade.
        let scene = make_scene(
            &mut rng,
            &k,
            &t_21,
            |r| {
                let z = 3.0 + 22.0 * r.next_f64();
                if r.next_f64() < 0.85 {
                    Vector3::new((r.next_f64() - 0.5) * 14.0, 1.65, z)
                } else {
                    Vector3::new(
                        -6.0 + 12.0 * (r.below(4) as f64 / 3.0),
                        1.65 - 4.0 * r.next_f64(),
                        z,
                    )
                }
            },
            1000,
            0.5,
            0.3,
        );
        let on_plane = scene
            .p1
            .iter()
            .filter(|p| (p.y - 1.65).abs() < 1e-9)
            .count();
        assert!(on_plane as f64 > 0.8 * scene.p1.len() as f64);
        check_scene(
            &format!("road plane, yaw {yaw} deg"),
            &k,
            &t_21,
            &scene,
            seed,
            3.0,
        );
    }
}
