use super::*;
use crate::gaussians::Gaussian;
use crate::optim::ExponLr;
use crate::rng::Lcg64;

fn random_map(n: usize, seed: u64) -> GaussianMap {
    let mut rng = Lcg64::from_state(seed);
    let mut map = GaussianMap::new();
    for _ in 0..n {
        let mut r = || rng.symmetric_f32();
        let g = Gaussian {
            mean: [r(), r(), 2.0 + r()],
            rotation_wxyz: [1.5 + r(), r(), r(), r()],
            log_scale: [r() - 3.0, r() - 3.0, r() - 3.0],
            opacity_logit: r(),
            color: [0.5 + 0.4 * r(), 0.5 + 0.4 * r(), 0.5 + 0.4 * r()],
        };
        map.push(g, 0).unwrap();
    }
    map
}

/// Owned gradient storage for tests.
struct Grads([Vec<f32>; 5]);

impl Grads {
    fn random(n: usize, seed: u64) -> Self {
        let mut rng = Lcg64::from_state(seed);
        Grads(ParamGroup::ALL.map(|g| (0..n * g.width()).map(|_| rng.symmetric_f32()).collect()))
    }
    /// The gradient of `sum (p - target)^2 / 2` over every parameter.
    fn quadratic(map: &GaussianMap, target: &GaussianMap) -> Self {
        Grads(ParamGroup::ALL.map(|g| {
            map.group(g)
                .iter()
                .zip(target.group(g))
                .map(|(p, t)| p - t)
                .collect()
        }))
    }
    fn view(&self) -> GaussianGrads<'_> {
        GaussianGrads {
            means: &self.0[0],
            rotations: &self.0[1],
            log_scales: &self.0[2],
            opacity_logits: &self.0[3],
            colors: &self.0[4],
        }
    }
}

fn config(mode: AdamMode) -> GaussianAdamConfig {
    GaussianAdamConfig {
        lrs: GaussianLrs {
            means: 0.01,
            rotations: 0.002,
            log_scales: 0.006,
            opacity_logits: 0.05,
            colors: 0.001,
        },
        hyper: AdamHyper::GAUSSIANS,
        mode,
    }
}

fn all(n: usize) -> Vec<u32> {
    (0..n as u32).collect()
}

#[test]
fn first_step_moves_each_parameter_by_its_lr() {
    // Bias-corrected Adam's first step is lr * g / (|g| + eps), i.e. lr * sign(g).
    let mut map = random_map(4, 1);
    let before = map.clone();
    let grads = Grads::random(4, 2);
    let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), 4).unwrap();
    adam.step(&mut map, &grads.view(), &all(4)).unwrap();
    for g in ParamGroup::ALL {
        let lr = adam.config().lrs.get(g);
        for ((a, b), gr) in map
            .group(g)
            .iter()
            .zip(before.group(g))
            .zip(grads.view().group(g))
        {
            let expected = b - lr * gr.signum();
            assert!(
                (a - expected).abs() <= 1e-6 * b.abs().max(1.0),
                "{g:?}: {a} vs {expected}"
            );
        }
    }
}

#[test]
fn adam_on_a_quadratic_converges() {
    let mut map = random_map(50, 3);
    let target = random_map(50, 4);
    let mut cfg = config(AdamMode::VisibleOnly);
    cfg.lrs = GaussianLrs {
        means: 0.05,
        rotations: 0.05,
        log_scales: 0.05,
        opacity_logits: 0.05,
        colors: 0.05,
    };
    let mut adam = GaussianAdam::new(cfg, 50).unwrap();
    // Constant-lr Adam jitters at about lr; decay all rates log-linearly to 1e-4 of themselves
    // (the steps still add up to ~11 units, more than the largest distance).
    let base = adam.config().lrs;
    let sched = ExponLr::new(1.0, 1e-4, 2000).unwrap();
    let visible = all(50);
    let initial = max_error(&map, &target);
    for step in 0..2000 {
        let f = sched.lr(step);
        for g in ParamGroup::ALL {
            adam.set_lr(g, base.get(g) * f).unwrap();
        }
        let grads = Grads::quadratic(&map, &target);
        adam.step(&mut map, &grads.view(), &visible).unwrap();
    }
    let err = max_error(&map, &target);
    eprintln!("quadratic: max |p - p*| {initial} -> {err:e} after 2000 steps");
    assert!(initial > 0.5 && err < 1e-4, "max error {initial} -> {err}");
}

fn max_error(a: &GaussianMap, b: &GaussianMap) -> f32 {
    ParamGroup::ALL
        .iter()
        .flat_map(|&g| {
            a.group(g)
                .iter()
                .zip(b.group(g))
                .map(|(x, y)| (x - y).abs())
        })
        .fold(0.0, f32::max)
}

#[test]
fn visible_only_with_all_visible_equals_dense_bit_for_bit() {
    let n = 37;
    let mut dense_map = random_map(n, 5);
    let mut vis_map = dense_map.clone();
    let mut dense = GaussianAdam::new(config(AdamMode::Dense), n).unwrap();
    let mut vis = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
    for step in 0..25 {
        let grads = Grads::random(n, 100 + step);
        dense.step(&mut dense_map, &grads.view(), &[]).unwrap();
        vis.step(&mut vis_map, &grads.view(), &all(n)).unwrap();
    }
    for g in ParamGroup::ALL {
        let a: Vec<u32> = dense_map.group(g).iter().map(|v| v.to_bits()).collect();
        let b: Vec<u32> = vis_map.group(g).iter().map(|v| v.to_bits()).collect();
        assert_eq!(a, b, "{g:?}");
        for i in 0..n {
            assert_eq!(dense.moments(g, i), vis.moments(g, i));
        }
    }
    assert_ne!(dense_map, random_map(n, 5));
    assert_eq!(dense.step_count(3), Some(25));
    assert_eq!(vis.step_count(3), Some(25));
}

#[test]
fn invisible_gaussians_are_untouched() {
    let n = 10;
    let mut map = random_map(n, 6);
    let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
    // A few steps with everything visible so the moments are non-zero.
    for s in 0..3 {
        adam.step(&mut map, &Grads::random(n, s).view(), &all(n))
            .unwrap();
    }
    let map_before = map.clone();
    let adam_before = adam.clone();
    let visible = [1u32, 4, 5, 9];
    for s in 0..4 {
        adam.step(&mut map, &Grads::random(n, 50 + s).view(), &visible)
            .unwrap();
    }
    for i in 0..n {
        let seen = visible.contains(&(i as u32));
        assert_eq!(adam.step_count(i), Some(if seen { 7 } else { 3 }));
        for g in ParamGroup::ALL {
            let w = g.width();
            let now = &map.group(g)[i * w..(i + 1) * w];
            let then = &map_before.group(g)[i * w..(i + 1) * w];
            assert_eq!(now == then, !seen, "Gaussian {i} {g:?}");
            assert_eq!(adam.moments(g, i) == adam_before.moments(g, i), !seen);
        }
    }
    assert_eq!(adam.global_step(), 7);
}

#[test]
fn per_gaussian_bias_correction_and_dense_inheritance() {
    // A Gaussian appended after 10 steps: visible-only gives it a fresh first step (lr sign g);
    // dense gives it torch's shared count, so its first step uses t = 11 with zero moments,
    // which is about 0.48 lr. Both against the closed form in f64.
    let lr = 0.01f64;
    for mode in [AdamMode::VisibleOnly, AdamMode::Dense] {
        let mut map = random_map(2, 7);
        let mut cfg = config(mode);
        cfg.lrs.means = lr as f32;
        let mut adam = GaussianAdam::new(cfg, 2).unwrap();
        for s in 0..10 {
            adam.step(&mut map, &Grads::random(2, s).view(), &all(2))
                .unwrap();
        }
        let new = random_map(1, 8).get(0).unwrap();
        map.push(new, 1).unwrap();
        adam.append(1);
        let expected_t = if mode == AdamMode::Dense { 10 } else { 0 };
        assert_eq!(adam.step_count(2), Some(expected_t));
        assert_eq!(
            adam.moments(ParamGroup::Means, 2),
            Some((&[0.0; 3][..], &[0.0; 3][..]))
        );
        let grads = Grads::random(3, 99);
        adam.step(&mut map, &grads.view(), &all(3)).unwrap();
        let t = (expected_t + 1) as i32;
        let g = f64::from(grads.0[0][6]);
        let m_hat = 0.1 * g / (1.0 - 0.9f64.powi(t));
        let v_hat = 0.001 * g * g / (1.0 - 0.999f64.powi(t));
        let step = lr * m_hat / v_hat.sqrt();
        let moved = f64::from(new.mean[0]) - f64::from(map.means[2][0]);
        assert!(
            (moved - step).abs() < 1e-7,
            "{mode:?}: moved {moved}, expected {step}"
        );
        if mode == AdamMode::VisibleOnly {
            assert!((moved.abs() - lr).abs() < 1e-7);
        } else {
            assert!(moved.abs() < 0.9 * lr);
        }
    }
}

#[test]
fn state_follows_retain_and_append() {
    // Adam is element-wise, so optimising 6 Gaussians and then dropping 3 must equal having
    // optimised only the 3 kept ones, bit for bit.
    let n = 6;
    let keep = [true, false, true, true, false, false];
    let kept: Vec<usize> = (0..n).filter(|&i| keep[i]).collect();
    let mut full = random_map(n, 9);
    let mut small = GaussianMap::new();
    for &i in &kept {
        small.push(full.get(i).unwrap(), 0).unwrap();
    }
    let mut a_full = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
    let mut a_small = GaussianAdam::new(config(AdamMode::VisibleOnly), kept.len()).unwrap();
    let sub = |gr: &Grads| {
        Grads(ParamGroup::ALL.map(|g| {
            let w = g.width();
            kept.iter()
                .flat_map(|&i| gr.0[g.index()][i * w..(i + 1) * w].to_vec())
                .collect()
        }))
    };
    for s in 0..5 {
        let gr = Grads::random(n, 200 + s);
        a_full.step(&mut full, &gr.view(), &[0, 2, 3, 5]).unwrap();
        a_small.step(&mut small, &sub(&gr).view(), &all(3)).unwrap();
    }
    assert_eq!(full.retain(&keep).unwrap(), 3);
    assert_eq!(a_full.retain(&keep).unwrap(), 3);
    assert_eq!(a_full.len(), 3);
    // Grow both by one new Gaussian, then continue.
    let extra = random_map(1, 10).get(0).unwrap();
    full.push(extra, 2).unwrap();
    small.push(extra, 2).unwrap();
    a_full.append(1);
    a_small.append(1);
    for s in 0..5 {
        let gr = Grads::random(4, 300 + s);
        a_full.step(&mut full, &gr.view(), &all(4)).unwrap();
        a_small.step(&mut small, &gr.view(), &all(4)).unwrap();
    }
    for g in ParamGroup::ALL {
        assert_eq!(full.group(g), small.group(g), "{g:?}");
        for i in 0..4 {
            assert_eq!(a_full.moments(g, i), a_small.moments(g, i));
            assert_eq!(a_full.step_count(i), a_small.step_count(i));
        }
    }
    assert!(a_full.retain(&[true]).is_err());
}

#[test]
fn zero_lr_freezes_a_group_exactly() {
    let mut map = random_map(5, 11);
    let before = map.clone();
    let mut cfg = config(AdamMode::Dense);
    cfg.lrs.means = 0.0;
    cfg.lrs.rotations = 0.0;
    cfg.lrs.log_scales = 0.0;
    let mut adam = GaussianAdam::new(cfg, 5).unwrap();
    for s in 0..5 {
        adam.step(&mut map, &Grads::random(5, s).view(), &[])
            .unwrap();
    }
    assert_eq!(map.means, before.means);
    assert_eq!(map.rotations, before.rotations);
    assert_eq!(map.log_scales, before.log_scales);
    assert_ne!(map.colors, before.colors);
    assert_ne!(map.opacity_logits, before.opacity_logits);
}

#[test]
fn bad_input_is_an_error_and_changes_nothing() {
    let n = 4;
    let mut map = random_map(n, 12);
    let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
    adam.step(&mut map, &Grads::random(n, 1).view(), &all(n))
        .unwrap();
    let (map0, adam0) = (map.clone(), adam.clone());
    let good = Grads::random(n, 2);

    let mut nan = Grads::random(n, 2);
    nan.0[2][3 * 3 + 1] = f32::NAN;
    let err = adam
        .step(&mut map, &nan.view(), &[0, 3])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("log_scales") && err.contains("Gaussian 3 component 1"),
        "{err}"
    );
    // The same NaN on an invisible Gaussian is never read.
    adam.clone()
        .step(&mut map.clone(), &nan.view(), &[0, 2])
        .unwrap();

    let mut short = Grads::random(n, 2);
    short.0[4].pop();
    assert!(matches!(
        adam.step(&mut map, &short.view(), &all(n)),
        Err(Error::SizeMismatch { .. })
    ));
    for bad in [&[0u32, 4][..], &[2, 1], &[1, 1]] {
        assert!(
            matches!(
                adam.step(&mut map, &good.view(), bad),
                Err(Error::InvalidInput { .. })
            ),
            "{bad:?}"
        );
    }
    map.push(random_map(1, 13).get(0).unwrap(), 0).unwrap();
    let err = adam
        .step(&mut map, &Grads::random(n + 1, 3).view(), &[])
        .unwrap_err();
    assert!(err.to_string().contains("append/retain"), "{err}");
    map.truncate(n);
    assert_eq!(map, map0);
    assert_eq!(adam, adam0);

    let mut dense = GaussianAdam::new(config(AdamMode::Dense), n).unwrap();
    assert!(dense.step(&mut map, &nan.view(), &[]).is_err());
    assert_eq!(map, map0);
    assert!(dense.set_lr(ParamGroup::Colors, f32::NAN).is_err());
    let mut cfg = config(AdamMode::Dense);
    cfg.lrs.opacity_logits = -1.0;
    assert!(GaussianAdam::new(cfg, 1).is_err());
}

/// Timing figure, not asserted: `cargo test --lib step_timing -- --ignored --nocapture`.
#[test]
#[ignore = "a timing figure, not a check: run with --ignored --nocapture"]
fn step_timing() {
    let n = 300_000;
    let mut map = random_map(n, 14);
    let grads = Grads::random(n, 15);
    let visible: Vec<u32> = (0..n as u32).filter(|i| i % 10 == 0).collect();
    for (mode, vis, label) in [
        (AdamMode::Dense, &[][..], "dense, all 300k"),
        (AdamMode::VisibleOnly, &all(n)[..], "visible-only, all 300k"),
        (
            AdamMode::VisibleOnly,
            &visible[..],
            "visible-only, 30k visible",
        ),
    ] {
        let mut adam = GaussianAdam::new(config(mode), n).unwrap();
        adam.step(&mut map, &grads.view(), vis).unwrap();
        let t0 = std::time::Instant::now();
        for _ in 0..10 {
            adam.step(&mut map, &grads.view(), vis).unwrap();
        }
        eprintln!("{label}: {:.2} ms/step", t0.elapsed().as_secs_f64() * 100.0);
    }
}

#[test]
fn visible_indices_from_radii_and_counts() {
    let mut out = vec![99];
    visible_indices(&[0.0f32, 2.5, 0.0, 1e-3], &mut out);
    assert_eq!(out, vec![1, 3]);
    visible_indices(&[0u32, 0, 7], &mut out);
    assert_eq!(out, vec![2]);
    check_visible(&out, 3).unwrap();
}

#[test]
fn reference_lrs_and_state_size() {
    let lrs = GaussianLrs::reference(&SceneScale::monocular());
    assert!((lrs.means - 0.0096).abs() < 1e-9);
    assert!((lrs.log_scales - 0.006).abs() < 1e-9);
    assert!((f64::from(lrs.colors) - 0.0025 * SH_C0).abs() < 1e-10);
    assert_eq!(GaussianAdam::BYTES_PER_GAUSSIAN, 116);
}
