use super::*;
use crate::rng::Pcg32;

fn kitti() -> Intrinsics {
    Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).expect("k")
}

fn random_pose(rng: &mut Pcg32) -> Se3 {
    let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.2;
    let t = Vector3::new(rng.normal(), rng.normal(), rng.normal());
    Se3::new(So3::exp(&w), t)
}

fn rotation_error_deg(a: &Se3, b: &Se3) -> f64 {
    (a.rotation * b.rotation.inverse()).angle().to_degrees()
}

/// Points seen by camera `t_cw` at depths 8..12 m (about 10 m), anywhere in the image.
fn scene(
    rng: &mut Pcg32,
    k: &Intrinsics,
    t_cw: &Se3,
    n: usize,
    noise_px: f64,
    outlier_ratio: f64,
) -> (Vec<Vector3<f64>>, Vec<Vector2<f64>>, Vec<bool>) {
    let t_wc = t_cw.inverse();
    let (mut pw, mut px, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let uv = Vector2::new(
            rng.next_f64() * (k.width as f64 - 1.0),
            rng.next_f64() * (k.height as f64 - 1.0),
        );
        let depth = 8.0 + 4.0 * rng.next_f64();
        let p_w = t_wc.transform_point(&k.unproject(&uv, depth));
        pw.push(p_w);
        if rng.next_f64() < outlier_ratio {
            px.push(Vector2::new(
                rng.next_f64() * (k.width as f64 - 1.0),
                rng.next_f64() * (k.height as f64 - 1.0),
            ));
            truth.push(false);
        } else {
            px.push(uv + Vector2::new(rng.normal(), rng.normal()) * noise_px);
            truth.push(true);
        }
    }
    (pw, px, truth)
}

#[test]
fn p3p_noise_free_contains_the_truth() {
    let k = kitti();
    let mut rng = Pcg32::new(5);
    for _ in 0..50 {
        let t_cw = random_pose(&mut rng);
        let (pw, px, _) = scene(&mut rng, &k, &t_cw, 3, 0.0, 0.0);
        let f = [
            bearing(&k, &px[0]),
            bearing(&k, &px[1]),
            bearing(&k, &px[2]),
        ];
        let sols = p3p(&f, &[pw[0], pw[1], pw[2]]).expect("p3p");
        assert!(!sols.is_empty() && sols.len() <= 4);
        let best = sols
            .iter()
            .map(|s| (s.translation - t_cw.translation).norm() + rotation_error_deg(s, &t_cw))
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-6, "best solution error {best}");
    }
}

#[test]
fn p3p_rejects_collinear_points() {
    let f = [
        Vector3::z(),
        Vector3::new(0.1, 0.0, 1.0).normalize(),
        Vector3::new(0.2, 0.0, 1.0).normalize(),
    ];
    let p = [
        Vector3::new(0.0, 0.0, 5.0),
        Vector3::new(1.0, 0.0, 5.0),
        Vector3::new(2.0, 0.0, 5.0),
    ];
    assert!(matches!(p3p(&f, &p), Err(Error::Degenerate { .. })));
}

#[test]
fn jacobian_matches_finite_differences() {
    let k = kitti();
    let mut rng = Pcg32::new(9);
    let t_cw = random_pose(&mut rng);
    let p_w = t_cw
        .inverse()
        .transform_point(&Vector3::new(1.5, -0.7, 9.0));
    let px = Vector2::new(640.0, 200.0);
    let (r0, jr, jt) = reprojection_residual_jacobian(&k, &t_cw, &p_w, &px).expect("in front");
    let h = 1e-6;
    for d in 0..6 {
        let mut tau = Vector6::zeros();
        tau[d] = h;
        let rp = reprojection_residual_jacobian(&k, &t_cw.left_update(&tau), &p_w, &px)
            .expect("front")
            .0;
        tau[d] = -h;
        let rm = reprojection_residual_jacobian(&k, &t_cw.left_update(&tau), &p_w, &px)
            .expect("front")
            .0;
        let fd = (rp - rm) / (2.0 * h);
        let an = if d < 3 {
            jr.column(d).into_owned()
        } else {
            jt.column(d - 3).into_owned()
        };
        assert!(
            (fd - an).norm() < 1e-5 * (1.0 + an.norm()),
            "column {d}: analytic {an:?} vs fd {fd:?}"
        );
    }
    assert!(r0.iter().all(|v| v.is_finite()));
}

#[test]
fn ransac_pnp_recovers_pose_at_10m_with_noise_and_half_outliers() {
    let k = kitti();
    for seed in [1u64, 2, 3, 4, 5, 6] {
        let mut rng = Pcg32::new(100 + seed);
        let t_cw = random_pose(&mut rng);
        let (pw, px, truth) = scene(&mut rng, &k, &t_cw, 400, 0.5, 0.5);
        let config = PnpConfig {
            seed,
            ..Default::default()
        };
        let start = std::time::Instant::now();
        let sol = solve_pnp_ransac(&pw, &px, &k, &config).expect("pnp");
        let ms = start.elapsed().as_secs_f64() * 1e3;
        // Translation error of the camera centre, in metres.
        let c_est = sol.t_cw.inverse().translation;
        let c_true = t_cw.inverse().translation;
        let dt = (c_est - c_true).norm();
        let dr = rotation_error_deg(&sol.t_cw, &t_cw);
        let true_inliers = truth.iter().filter(|&&b| b).count();
        println!(
            "seed {seed}: centre error {:.2} mm, rotation error {:.4} deg, inliers {}/{} (true {}), rms {:.3} px, {} iterations, {ms:.2} ms",
            dt * 1e3,
            dr,
            sol.num_inliers,
            pw.len(),
            true_inliers,
            sol.rms_px,
            sol.ransac_iterations
        );
        assert!(dt < 0.01, "seed {seed}: centre error {dt} m");
        assert!(dr < 0.1, "seed {seed}: rotation error {dr} deg");
        let false_pos = sol
            .inliers
            .iter()
            .zip(truth.iter())
            .filter(|(a, b)| **a && !**b)
            .count();
        // A random outlier lands within 2 px of its reprojection with probability ~3e-5.
        assert!(false_pos <= 2, "seed {seed}: {false_pos} outliers accepted");
    }
}

#[test]
fn ransac_pnp_on_a_road_plane() {
    // Map-mode 3D points come from rendered depth, much of it road: all points coplanar.
    let k = kitti();
    for seed in [31u64, 32, 33] {
        let mut rng = Pcg32::new(seed);
        let t_cw = random_pose(&mut rng);
        let t_wc = t_cw.inverse();
        let (mut pw, mut px) = (Vec::new(), Vec::new());
        while pw.len() < 300 {
            // Road 1.65 m below the camera (y down), 4-30 m ahead, +-8 m across.
            let p_c = Vector3::new(
                (rng.next_f64() - 0.5) * 16.0,
                1.65,
                4.0 + 26.0 * rng.next_f64(),
            );
            let Some(uv) = k.project(&p_c) else { continue };
            if uv.x < 0.0 || uv.y < 0.0 || uv.x > 1225.0 || uv.y > 369.0 {
                continue;
            }
            pw.push(t_wc.transform_point(&p_c));
            if rng.next_f64() < 0.5 {
                px.push(Vector2::new(
                    rng.next_f64() * 1225.0,
                    rng.next_f64() * 369.0,
                ));
            } else {
                px.push(uv + Vector2::new(rng.normal(), rng.normal()) * 0.5);
            }
        }
        let config = PnpConfig {
            seed,
            ..Default::default()
        };
        let sol = solve_pnp_ransac(&pw, &px, &k, &config).expect("pnp");
        let dt = (sol.t_cw.inverse().translation - t_wc.translation).norm();
        let dr = rotation_error_deg(&sol.t_cw, &t_cw);
        println!(
            "road plane seed {seed}: centre error {:.2} mm, rotation error {dr:.4} deg, {} inliers",
            dt * 1e3,
            sol.num_inliers
        );
        assert!(dt < 0.01, "seed {seed}: centre error {dt} m");
        assert!(dr < 0.1, "seed {seed}: rotation error {dr} deg");
    }
}

#[test]
fn same_seed_gives_bitwise_same_pose() {
    let k = kitti();
    let mut rng = Pcg32::new(77);
    let t_cw = random_pose(&mut rng);
    let (pw, px, _) = scene(&mut rng, &k, &t_cw, 200, 0.5, 0.4);
    let a = solve_pnp_ransac(&pw, &px, &k, &PnpConfig::default()).expect("a");
    let b = solve_pnp_ransac(&pw, &px, &k, &PnpConfig::default()).expect("b");
    assert_eq!(a.t_cw, b.t_cw);
    assert_eq!(a.inliers, b.inliers);
}

#[test]
fn bad_input_gives_errors_not_poses() {
    let k = kitti();
    let mut rng = Pcg32::new(3);
    let t_cw = random_pose(&mut rng);
    let (pw, px, _) = scene(&mut rng, &k, &t_cw, 50, 0.0, 0.0);
    let cfg = PnpConfig::default();
    // Fewer than four points.
    for n in 0..4 {
        assert!(matches!(
            solve_pnp_ransac(&pw[..n], &px[..n], &k, &cfg),
            Err(Error::Degenerate { .. })
        ));
    }
    // Mismatched lengths.
    assert!(matches!(
        solve_pnp_ransac(&pw[..10], &px[..9], &k, &cfg),
        Err(Error::SizeMismatch { .. })
    ));
    // Non-finite input.
    let mut bad = pw.clone();
    bad[4].y = f64::NAN;
    assert!(matches!(
        solve_pnp_ransac(&bad, &px, &k, &cfg),
        Err(Error::InvalidInput { .. })
    ));
    let mut bad_px = px.clone();
    bad_px[1].x = f64::INFINITY;
    assert!(matches!(
        solve_pnp_ransac(&pw, &bad_px, &k, &cfg),
        Err(Error::InvalidInput { .. })
    ));
    // Collinear and coincident points (projected exactly: a pose would "fit").
    let t_wc = t_cw.inverse();
    let line: Vec<Vector3<f64>> = (0..20)
        .map(|i| t_wc.transform_point(&Vector3::new(-2.0 + 0.2 * i as f64, 0.1 * i as f64, 10.0)))
        .collect();
    let line_px: Vec<Vector2<f64>> = line
        .iter()
        .map(|p| k.project(&t_cw.transform_point(p)).expect("front"))
        .collect();
    assert!(matches!(
        solve_pnp_ransac(&line, &line_px, &k, &cfg),
        Err(Error::Degenerate { .. })
    ));
    let same = vec![pw[0]; 10];
    assert!(matches!(
        solve_pnp_ransac(&same, &px[..10], &k, &cfg),
        Err(Error::Degenerate { .. })
    ));
    // Invalid threshold.
    assert!(matches!(
        solve_pnp_ransac(
            &pw,
            &px,
            &k,
            &PnpConfig {
                threshold_px: 0.0,
                ..cfg
            }
        ),
        Err(Error::InvalidInput { .. })
    ));
}

#[test]
fn refinement_reduces_a_perturbed_pose_to_the_truth() {
    let k = kitti();
    let mut rng = Pcg32::new(21);
    let t_cw = random_pose(&mut rng);
    let (pw, px, _) = scene(&mut rng, &k, &t_cw, 60, 0.0, 0.0);
    let start = t_cw.left_update(&Vector6::new(0.05, -0.03, 0.1, 0.01, -0.02, 0.005));
    let idx: Vec<usize> = (0..pw.len()).collect();
    let refined = refine_pose(&pw, &px, &idx, &k, &start, 20).expect("refine");
    assert!((refined.translation - t_cw.translation).norm() < 1e-8);
    assert!(rotation_error_deg(&refined, &t_cw) < 1e-7);
}
