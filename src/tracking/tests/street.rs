//! The tracker and both refinement solvers on the street's turn, slope and speed-change frames
//! (maps fitted from the neighbouring frames' ground-truth depth), and the per-frame deadline.

use super::*;

/// Frames inside the turn, on the slope and at a speed change are tracked to within
/// 0.2 % of the median depth and 0.2 degrees with the map PnP prior on and the constant-velocity
/// fallback off (the tracker is seeded at `k-1` with its true pose, the geometric front end
/// supplies the correspondences).
#[test]
fn the_tracker_tracks_turn_slope_and_speed_change_frames() {
    let (street, scenes) = scenes();
    let mut failures: Vec<String> = Vec::new();
    for scene in scenes {
        eprintln!("{}", describe(street, scene));
        let k = scene.k;
        let truth = scaled_t_cw(street, k, scene.median);
        let config = TrackerConfig {
            motion_fallback: false,
            ..TrackerConfig::default()
        };
        // The prior lifts at the default min_opacity 0.95: the fitted map saturates
        // between splat centres (39-68 points lift). The map as it was before the full fit
        // (opacity 0.95, colours only) saturated to 0.84-0.9 there and needed 0.8.
        assert_eq!(config.prior.min_opacity, 0.95);
        let mut tracker = Tracker::new(config).expect("tracker");
        tracker
            .seed(
                &prepare(street, k - 1, 3),
                (k - 1) as u64,
                street.timestamp(k - 1).expect("ts"),
                scaled_t_cw(street, k - 1, scene.median),
            )
            .expect("seed");
        let mut source = crate::pointmap::Geometric::new(geometric_config()).expect("source");
        let mut raster = CpuRasterizer::new();
        let out = tracker
            .track(
                &prepare(street, k, 3),
                k as u64,
                street.timestamp(k).expect("ts"),
                &scene.map,
                &mut raster,
                &mut source,
                None,
            )
            .expect("track");
        let (pt, pr) = errors(&out.prior_t_cw, &truth);
        let (et, er) = errors(&out.t_cw, &truth);
        let pnp = out.pnp.as_ref();
        let t = &out.timings;
        eprintln!(
            "  prior {:?}: {:.3}% / {pr:.3} deg ({} correspondences, {} lifted, {:?} inliers, dropped {:?}); \
             tracked {:?}: {:.3}% / {er:.3} deg; median depth {:?}; {:.2} s (front end {:.3}, \
             prior render {:.3}, pnp {:.3}, refine {:.2} {:?})",
            out.prior_source,
            100.0 * pt,
            out.pointmap.as_ref().map_or(0, |p| p.correspondences.len()),
            out.lifted.as_ref().map_or(0, |l| l.points_w.len()),
            pnp.map(|p| p.num_inliers),
            out.lifted.as_ref().map(|l| (
                l.rejected_confidence,
                l.rejected_outside,
                l.rejected_opacity,
                l.rejected_discontinuity
            )),
            out.state,
            100.0 * et,
            out.median_depth,
            t.total_s,
            t.front_end_s,
            t.prior_render_s,
            t.pnp_s,
            t.refine_s,
            t.refine_levels_s
        );
        if out.prior_source != PriorSource::MapPnp {
            failures.push(format!("{}: prior {:?}", scene.name, out.prior_source));
        }
        // Weak is allowed: when the refinement cannot lower the cost below the PnP prior's (the
        // coarse levels move off an already accurate prior), the gate keeps the prior.
        if out.state == TrackingState::Lost {
            failures.push(format!(
                "{}: state {:?} ({:?})",
                scene.name, out.state, out.gate
            ));
        }
        // Required: 0.2 % / 0.2 deg. Achieved (seed 0), turn / slope / speed change: PnP
        // prior 0.39 / 0.39 / 0.61 % (0.09 / 0.09 / 0.16 deg), tracked 0.042 / 0.083 / 0.092 %
        // (0.038 / 0.033 / 0.058 deg). With the map before the full fit (colours only, see
        // `map_from_depths`) the tracked error was 0.14 / 0.31 / 0.35 %, the map's own bias.
        if !(et < 0.002 && er < 0.2) {
            failures.push(format!(
                "{}: {:.3}% / {er:.3} deg is not within 0.2% / 0.2 deg",
                scene.name,
                100.0 * et
            ));
        }
        if out.touched.len() != scene.map.len() || !out.touched.iter().any(|&c| c > 0) {
            failures.push(format!("{}: no touched counts", scene.name));
        }
        // The median rendered depth of a map normalised to frame k-1's median depth.
        if !out.median_depth.is_some_and(|d| (0.7..1.3).contains(&d)) {
            failures.push(format!(
                "{}: median depth {:?}",
                scene.name, out.median_depth
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// From a start perturbed by 2 % of the median depth and 2 degrees, both solvers
/// converge back. The gate's trust region (2 degrees around the prior) rejects such a large
/// correction by design, so the refinement is tested here and the gate in `gate.rs`.
#[test]
fn both_solvers_converge_back_from_a_perturbed_start_on_the_synthetic_street() {
    let (street, scenes) = scenes();
    let dir = Vector3::new(0.6, -0.48, 0.64).normalize();
    let axis = Vector3::new(-0.3, 0.8, 0.52).normalize();
    let mut failures: Vec<String> = Vec::new();
    for scene in scenes {
        let k = scene.k;
        let truth = scaled_t_cw(street, k, scene.median);
        let frame = prepare(street, k, 3);
        // 2 % of the median depth (1 in these units) and 2 degrees.
        let r0 = So3::exp(&(axis * 2f64.to_radians())) * truth.rotation;
        let c0 = truth.camera_centre() + dir * 0.02;
        let prior = Se3::new(r0, -(r0.act(&c0)));
        let (pt, pr) = errors(&prior, &truth);
        eprintln!(
            "{}: prior error {:.3}% / {pr:.3} deg",
            describe(street, scene),
            100.0 * pt
        );
        let scale = SceneScale::monocular();
        let cases = [
            ("adam, level 0", PhotometricConfig::reference(&scale)),
            ("LM, levels 2..0", PhotometricConfig::gauss_newton(&scale)),
        ];
        // The cost at the true pose (full resolution, closed-form exposure): where a solver
        // ends below it, the map's optimum is not at the truth.
        let mut at_truth = PhotometricConfig::gauss_newton(&scale);
        at_truth.coarsest_level = 0;
        at_truth.lm.max_iterations = 0;
        let truth_cost = refine(
            &scene.map,
            &truth,
            &frame,
            &mut CpuRasterizer::new(),
            &at_truth,
        )
        .expect("refine")
        .final_cost;
        eprintln!("  cost at the true pose {truth_cost:.5}");
        for (label, cfg) in cases {
            let mut raster = CpuRasterizer::new();
            let started = Instant::now();
            let res = refine(&scene.map, &prior, &frame, &mut raster, &cfg).expect("refine");
            let secs = started.elapsed().as_secs_f64();
            let (et, er) = errors(&res.t_cw, &truth);
            let forwards: usize = res.levels.iter().map(|l| l.forwards).sum();
            eprintln!(
                "  {label}: error {:.3}% / {er:.3} deg; cost {:.5} -> {:.5}, exposure ({:.4}, \
                 {:.4}), {} iterations, {forwards} forwards, coverage {:.2}, {secs:.2} s",
                100.0 * et,
                res.initial_cost,
                res.final_cost,
                res.exposure.log_gain,
                res.exposure.bias,
                res.iterations,
                res.coverage
            );
            if res.final_cost.is_nan() || res.final_cost >= res.initial_cost {
                failures.push(format!("{} {label}: cost did not drop", scene.name));
            }
            // Required: 0.2 % / 0.2 deg. Achieved (seed 0), turn / slope / speed change: Adam
            // 0.045 / 0.059 / 0.070 % (0.015 / 0.016 / 0.034 deg), LM 0.034 / 0.083 / 0.092 %
            // (0.035 / 0.033 / 0.058 deg). With the map before the full fit (colours only): Adam
            // 0.09 / 0.35 / 0.26 %, LM 0.29-0.31 %, and Adam ended well below the cost at the true
            // pose (0.0193 vs 0.0195 on the slope: the map's optimum was off the truth). Adam
            // still ends slightly below it (0.0089 vs 0.0090): that cost uses LM's closed-form
            // (least-squares) exposure, not the L1-optimal one Adam fits, so it is no longer a
            // sign of a biased optimum.
            if !(et < 0.002 && er < 0.2) {
                failures.push(format!(
                    "{} {label}: {:.3}% / {er:.3} deg is not within 0.2% / 0.2 deg",
                    scene.name,
                    100.0 * et
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The per-frame time budget: a deadline that has already passed stops both solvers before
/// their first iteration (the prior comes back, both costs evaluated, `budget_exhausted` set);
/// a generous one changes nothing, bit for bit.
#[test]
fn a_passed_deadline_stops_the_refinement_and_a_far_one_changes_nothing() {
    let (street, scenes) = scenes();
    let scene = &scenes[0];
    let truth = scaled_t_cw(street, scene.k, scene.median);
    let frame = prepare(street, scene.k, 3);
    let r0 = So3::exp(&Vector3::new(0.0, 0.3f64.to_radians(), 0.0)) * truth.rotation;
    let c0 = truth.camera_centre() + Vector3::new(0.004, 0.0, 0.003);
    let prior = Se3::new(r0, -(r0.act(&c0)));
    let scale = SceneScale::monocular();
    for cfg in [
        PhotometricConfig::reference(&scale),
        PhotometricConfig::gauss_newton(&scale),
    ] {
        let mut raster = CpuRasterizer::new();
        let free = refine(&scene.map, &prior, &frame, &mut raster, &cfg).expect("refine");
        assert!(!free.budget_exhausted && free.iterations > 0);
        let far = refine_until(
            &scene.map,
            &prior,
            &frame,
            &mut raster,
            &cfg,
            Some(Instant::now() + std::time::Duration::from_secs(3600)),
        )
        .expect("refine");
        // Identical but for the levels' wall times.
        let untimed = |mut r: RefineResult| {
            r.levels.iter_mut().for_each(|l| l.seconds = 0.0);
            r
        };
        assert_eq!(untimed(far), untimed(free), "{:?}", cfg.solver);
        let cut = refine_until(
            &scene.map,
            &prior,
            &frame,
            &mut raster,
            &cfg,
            Some(Instant::now()),
        )
        .expect("refine");
        assert!(cut.budget_exhausted, "{:?}", cfg.solver);
        assert_eq!(cut.iterations, 0);
        assert!(cut.levels.is_empty());
        assert_eq!(cut.t_cw, prior);
        // Both full-resolution costs are real evaluations at the prior, for the gate.
        assert!(cut.initial_cost > 0.0 && cut.initial_cost == cut.final_cost);
        assert!(cut.coverage > 0.5, "coverage {}", cut.coverage);
        let decision = gate(&prior, &prior, &cut, &GateConfig::default());
        assert_eq!(decision.reason, GateReason::NoImprovement);
        assert_eq!(decision.t_cw, prior);
    }
}
