//! The refinement on small inputs: the L1 gradient against finite differences, an empty map
//! (the prior comes back and the gate calls it lost), invalid configurations.

use super::*;

#[test]
fn the_l1_gradient_matches_finite_differences() {
    let street = street(12);
    let (map, median) = map_from_depths(&street, &[9]);
    let truth = scaled_t_cw(&street, 10, median);
    let frame = prepare(&street, 10, 2);
    // A generic point off the optimum: a small pose offset and exposure (0.05, 0.02).
    let start = truth.left_update(&Vector6::new(0.004, -0.003, 0.005, 0.002, -0.003, 0.001));
    let (a, b) = (0.05, 0.02);
    let masks = level_masks(&frame, 2).expect("masks");
    let level = frame.level(1).expect("level");
    let mut data = LevelData::new(&level.image, level.intrinsics, masks[1].clone()).expect("data");
    let mut raster = CpuRasterizer::new();
    let opts = PhotometricConfig::default().render;
    data.render(&mut raster, &map, &start, &opts)
        .expect("forward");
    let grad = data.l1_gradient(&mut raster, a, b).expect("gradient");
    let mut cost_at = |t: &Se3, a: f64, b: f64| {
        data.render(&mut raster, &map, t, &opts).expect("forward");
        data.cost(a, b)
    };
    // The rasterizer's gradient is exact for a piecewise-smooth forward; the forward's cut-offs
    // (the 3-sigma footprint, alpha < 1/255, early termination) add small jumps that a
    // difference sees and no derivative does, worth a few per cent here. So each component is
    // held to 8 % (plus 1 % of the norm) and the whole vector's direction to cos > 0.995.
    let mut fd = Vector6::zeros();
    for j in 0..6 {
        let h = 2e-4;
        let mut e = Vector6::zeros();
        e[j] = h;
        fd[j] = (cost_at(&start.left_update(&e), a, b) - cost_at(&start.left_update(&-e), a, b))
            / (2.0 * h);
        eprintln!(
            "dL/dtau[{j}]: analytic {:.5e}, central difference {:.5e}",
            grad[j], fd[j]
        );
    }
    let analytic = Vector6::from_column_slice(&grad[..6]);
    for j in 0..6 {
        assert!(
            (grad[j] - fd[j]).abs() <= 0.08 * fd[j].abs() + 0.01 * fd.norm(),
            "tau[{j}]: {} vs {}",
            grad[j],
            fd[j]
        );
    }
    let cos = analytic.dot(&fd) / (analytic.norm() * fd.norm());
    assert!(cos > 0.995, "direction cosine {cos}");
    let h = 1e-4;
    let fa = (cost_at(&start, a + h, b) - cost_at(&start, a - h, b)) / (2.0 * h);
    let fb = (cost_at(&start, a, b + h) - cost_at(&start, a, b - h)) / (2.0 * h);
    eprintln!(
        "dL/da {:.5e} vs {fa:.5e}; dL/db {:.5e} vs {fb:.5e}",
        grad[6], grad[7]
    );
    assert!((grad[6] - fa).abs() <= 0.02 * fa.abs() + 1e-6);
    assert!((grad[7] - fb).abs() <= 0.02 * fb.abs() + 1e-6);
}

#[test]
fn an_empty_map_returns_the_prior_and_the_gate_calls_it_lost() {
    let frame = textured_frame(32, 24);
    let prior = Se3::new(
        So3::exp(&Vector3::new(0.1, 0.0, 0.0)),
        Vector3::new(0.0, 0.0, 1.0),
    );
    let map = GaussianMap::new();
    for cfg in [
        PhotometricConfig::default(),
        PhotometricConfig::gauss_newton(&SceneScale::monocular()),
    ] {
        let res = refine(&map, &prior, &frame, &mut CpuRasterizer::new(), &cfg).expect("refine");
        assert_eq!(res.coverage, 0.0);
        assert_eq!(res.final_cost, 0.0);
        let d = gate(&prior, &prior, &res, &GateConfig::default());
        assert_eq!(d.state, TrackingState::Lost);
        assert_eq!(d.t_cw, prior);
    }
}

#[test]
fn invalid_configurations_are_errors() {
    let frame = textured_frame(32, 24);
    let map = GaussianMap::new();
    let mut bad = PhotometricConfig::default();
    bad.adam.lr_rho = -1.0;
    assert!(
        refine(
            &map,
            &Se3::identity(),
            &frame,
            &mut CpuRasterizer::new(),
            &bad
        )
        .is_err()
    );
    let mut bad = PhotometricConfig::default();
    bad.lm.huber_delta = Some(0.0);
    assert!(bad.validate().is_err());
    let mut bad = PhotometricConfig::default();
    bad.render.near = f32::NAN;
    assert!(bad.validate().is_err());
    // More levels than the frame has are clamped, not an error.
    let deep = PhotometricConfig {
        coarsest_level: 7,
        ..PhotometricConfig::default()
    };
    let res = refine(
        &map,
        &Se3::identity(),
        &frame,
        &mut CpuRasterizer::new(),
        &deep,
    )
    .expect("clamped");
    assert_eq!(res.levels.len(), 2);
}
