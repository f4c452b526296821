use nalgebra::Vector3;

use super::robust::WeakReason;
use super::*;
use crate::geometry::So3;
use crate::imgproc::ImageF32;
use crate::pointmap::DensePointmap;
use crate::rng::Pcg32;

/// Log-normal relative noise of ~`sigma`.
fn noisy(rng: &mut Pcg32, v: f64, sigma: f64) -> f64 {
    v * (sigma * rng.normal()).exp()
}

#[test]
fn depth_fit_recovers_a_known_scale_with_30_percent_outliers() {
    let mut rng = Pcg32::new(11);
    let truth = 3.7;
    let mut samples = Vec::new();
    for k in 0..600 {
        let src = 1.0 + 19.0 * rng.next_f64();
        let map = if k % 10 < 3 {
            // Gross outliers, biased to one side so that a mean would be far off.
            truth * src * (1.5 + 3.0 * rng.next_f64())
        } else {
            noisy(&mut rng, truth * src, 0.02)
        };
        samples.push(DepthSample {
            source_depth: src,
            map_depth: map,
            weight: 0.5 + 0.5 * rng.next_f64(),
        });
    }
    let e = fit_depth_scale(&samples, 1.0, &DepthScaleConfig::default().robust);
    assert_eq!(e.verdict, ScaleVerdict::Ok, "{e:?}");
    let err = (e.scale / truth - 1.0).abs();
    println!("depth fit, 30 % outliers: relative scale error {err:.2e}, {e:?}");
    assert!(err < 0.01, "relative error {err}: {e:?}");
    assert!(e.inliers >= 400 && e.inliers <= 440, "{e:?}");
    // The mean ratio (the reference's estimator) is far off on the same data.
    let mean: f64 = samples
        .iter()
        .map(|s| s.map_depth / s.source_depth)
        .sum::<f64>()
        / 600.0;
    assert!((mean / truth - 1.0).abs() > 0.3);
}

#[test]
fn depth_fit_guards() {
    let config = DepthScaleConfig::default().robust;
    let few: Vec<DepthSample> = (0..20)
        .map(|k| DepthSample {
            source_depth: 1.0 + k as f64,
            map_depth: 2.0 * (1.0 + k as f64),
            weight: 1.0,
        })
        .collect();
    let e = fit_depth_scale(&few, 0.8, &config);
    assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
    assert_eq!(e.scale, 0.8);
    // Non-finite and non-positive samples do not count as support.
    let mut junk = few.clone();
    junk.extend((0..100).map(|_| DepthSample {
        source_depth: f64::NAN,
        map_depth: 1.0,
        weight: 1.0,
    }));
    assert_eq!(fit_depth_scale(&junk, 0.8, &config).support, 20);
    // Pure noise: enough samples, but the spread guard refuses it.
    let mut rng = Pcg32::new(3);
    let noise: Vec<DepthSample> = (0..200)
        .map(|_| DepthSample {
            source_depth: 1.0 + rng.next_f64(),
            map_depth: 0.1 + 10.0 * rng.next_f64(),
            weight: 1.0,
        })
        .collect();
    let e = fit_depth_scale(&noise, 0.8, &config);
    assert!(matches!(e.verdict, ScaleVerdict::Weak(_)), "{e:?}");
    assert_eq!(e.scale, 0.8);
}

#[test]
fn dense_samples_select_opaque_confident_pixels() {
    let (w, h) = (4, 2);
    let pm = DensePointmap {
        width: w,
        height: h,
        points_a: (0..8).map(|i| [0.0, 0.0, 1.0 + i as f32]).collect(),
        confidence: vec![0.9, 0.0, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9],
    };
    let opacity =
        ImageF32::from_planar(w, h, 1, vec![1.0, 1.0, 0.5, 0.96, 1.0, 1.0, 1.0, 1.0]).unwrap();
    let depth =
        ImageF32::from_planar(w, h, 1, vec![2.0, 2.0, 2.0, 1.92, 0.0, 2.0, 2.0, 2.0]).unwrap();
    let mut out = Vec::new();
    collect_dense_depth_samples(
        &pm,
        &depth,
        &opacity,
        &DepthScaleConfig::default(),
        &mut out,
    )
    .unwrap();
    // Pixel 1: zero confidence; 2: transparent; 4: zero depth.
    assert_eq!(out.len(), 5);
    assert!((out[1].map_depth - 2.0).abs() < 1e-6 && out[1].source_depth == 4.0);
    let bad = ImageF32::zeros(3, 2, 1).unwrap();
    assert!(
        collect_dense_depth_samples(&pm, &bad, &opacity, &DepthScaleConfig::default(), &mut out)
            .is_err()
    );
    assert_eq!(
        rendered_depth_at(&depth, &opacity, [3.2, -0.3], 0.95),
        Some(2.0)
    );
    assert_eq!(rendered_depth_at(&depth, &opacity, [2.0, 0.0], 0.95), None);
    assert_eq!(rendered_depth_at(&depth, &opacity, [4.0, 0.0], 0.95), None);
}

/// Scene points and their coordinates in pair `k`'s camera frame and units.
struct Script {
    world: Vec<Vector3<f64>>,
}

impl Script {
    fn new(n: usize, rng: &mut Pcg32) -> Self {
        let world = (0..n)
            .map(|_| {
                Vector3::new(
                    20.0 * rng.next_f64() - 10.0,
                    4.0 * rng.next_f64() - 2.0,
                    5.0 + 30.0 * rng.next_f64(),
                )
            })
            .collect();
        Self { world }
    }

    /// Pair with scale `s`, pose `(rotation, t)`, tracks `ids`; with `bad`, the 30 % of
    /// tracks with `id % 10 < 3` are displaced by metres (differently in every pair: outliers),
    /// the rest get relative noise `noise`.
    #[allow(clippy::too_many_arguments)]
    fn pair(
        &self,
        s: f64,
        omega: Vector3<f64>,
        t: Vector3<f64>,
        ids: std::ops::Range<usize>,
        bad: bool,
        noise: f64,
        rng: &mut Pcg32,
    ) -> Vec<ScalePoint> {
        let r = So3::exp(&omega);
        ids.map(|id| {
            let mut x = r.act(&self.world[id]) + t;
            if bad && id % 10 < 3 {
                x += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 5.0;
            } else {
                x *= (noise * rng.normal()).exp();
            }
            let x = x * s;
            ScalePoint {
                track_id: id as u64 + 1000,
                point: [x.x, x.y, x.z],
                confidence: (0.5 + 0.5 * rng.next_f64()) as f32,
            }
        })
        .collect()
    }
}

#[test]
fn chained_mode_composes_over_three_pairs() {
    let mut rng = Pcg32::new(5);
    let script = Script::new(420, &mut rng);
    let scales = [1.0, 2.5, 0.7, 1.8];
    let pairs: Vec<Vec<ScalePoint>> = scales
        .iter()
        .enumerate()
        .map(|(k, &s)| {
            let kf = k as f64;
            // Tracks 40 k .. 40 k + 300: consecutive pairs share 260 points.
            script.pair(
                s,
                Vector3::new(0.01 * kf, 0.05 * kf, -0.02 * kf),
                Vector3::new(0.3 * kf, 0.0, -1.5 * kf),
                40 * k..40 * k + 300,
                false,
                0.0,
                &mut rng,
            )
        })
        .collect();
    let mut mapper = ChainedScaleMapper::new(ChainedScaleConfig::default(), 2.0).unwrap();
    for k in 1..4 {
        let e = mapper.update(&pairs[k - 1], &pairs[k]);
        assert_eq!(e.verdict, ScaleVerdict::Ok, "step {k}: {e:?}");
        // m_k = m_0 s_0 / s_k.
        let expected = 2.0 * scales[0] / scales[k];
        assert!(
            (e.scale / expected - 1.0).abs() < 1e-9,
            "step {k}: {} vs {expected}",
            e.scale
        );
        assert_eq!(mapper.scale(), e.scale);
    }
}

#[test]
fn chained_mode_is_robust_to_30_percent_bad_points() {
    let mut errors = Vec::new();
    for seed in 0..3 {
        let mut rng = Pcg32::new(100 + seed);
        let script = Script::new(500, &mut rng);
        let a = script.pair(
            1.3,
            Vector3::zeros(),
            Vector3::zeros(),
            0..400,
            true,
            0.005,
            &mut rng,
        );
        let b = script.pair(
            0.45,
            Vector3::new(0.0, 0.1, 0.0),
            Vector3::new(0.0, 0.0, -2.0),
            50..450,
            true,
            0.005,
            &mut rng,
        );
        let mut mapper = ChainedScaleMapper::new(
            ChainedScaleConfig {
                seed,
                ..Default::default()
            },
            1.0,
        )
        .unwrap();
        let e = mapper.update(&a, &b);
        assert_eq!(e.verdict, ScaleVerdict::Ok, "{e:?}");
        errors.push((e.scale / (1.3 / 0.45) - 1.0).abs());
    }
    println!("chained step, 30 % bad points: relative errors {errors:?}");
    assert!(errors.iter().all(|&e| e < 0.01), "{errors:?}");
}

#[test]
fn chained_guard_keeps_the_previous_scale() {
    let mut rng = Pcg32::new(9);
    let script = Script::new(100, &mut rng);
    let a = script.pair(
        1.0,
        Vector3::zeros(),
        Vector3::zeros(),
        0..50,
        false,
        0.0,
        &mut rng,
    );
    // Only 5 tracks in common.
    let b = script.pair(
        2.0,
        Vector3::zeros(),
        Vector3::zeros(),
        45..95,
        false,
        0.0,
        &mut rng,
    );
    let mut mapper = ChainedScaleMapper::new(ChainedScaleConfig::default(), 1.5).unwrap();
    let e = mapper.update(&a, &b);
    assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
    assert_eq!(e.support, 5);
    assert_eq!((e.scale, mapper.scale()), (1.5, 1.5));
    // No common point at all (the reference crashes here).
    let e = mapper.update(&a, &[]);
    assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
    // Repeated ids are ambiguous and ignored.
    let mut dup = a.clone();
    for p in dup.iter_mut() {
        p.track_id = 7;
    }
    assert_eq!(mapper.update(&dup, &a).support, 0);
}

#[test]
fn invalid_configs_name_their_field() {
    let c = ChainedScaleConfig {
        min_common_points: 1,
        ..Default::default()
    };
    assert!(
        c.validate()
            .unwrap_err()
            .to_string()
            .contains("min_common_points")
    );
    let c = ChainedScaleConfig {
        robust: RobustScaleConfig {
            huber_k: 0.0,
            ..RobustScaleConfig::with_min_support(20)
        },
        ..Default::default()
    };
    assert!(
        c.validate()
            .unwrap_err()
            .to_string()
            .contains("mapping.chained_scale.robust.huber_k")
    );
    let d = DepthScaleConfig {
        min_opacity: 0.0,
        ..Default::default()
    };
    assert!(
        d.validate()
            .unwrap_err()
            .to_string()
            .contains("min_opacity")
    );
    assert!(ChainedScaleMapper::new(ChainedScaleConfig::default(), 0.0).is_err());
    DepthScaleConfig::default().validate().unwrap();
    ChainedScaleConfig::default().validate().unwrap();
}
