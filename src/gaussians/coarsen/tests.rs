use super::*;
use crate::gaussians::MapBudget;
use crate::rng::SplitMix64;

fn g(mean: [f32; 3], log_scale: [f32; 3], q: [f32; 4], alpha: f32, c: f32) -> Gaussian {
    Gaussian {
        mean,
        rotation_wxyz: q,
        log_scale,
        opacity_logit: logit(alpha),
        color: [c, 0.5 * c, 1.0 - c],
    }
}

#[test]
fn merge_matches_monte_carlo_moments_of_the_mixture() {
    let s = 0.5f32.sqrt();
    let members = [
        g(
            [0.0, 0.0, 1.0],
            [-1.0, -2.0, -3.0],
            [1.0, 0.0, 0.0, 0.0],
            0.8,
            0.2,
        ),
        g(
            [0.4, 0.1, 1.2],
            [-1.5, -1.2, -2.5],
            [s, 0.0, s, 0.0],
            0.5,
            0.9,
        ),
        g(
            [0.1, -0.3, 0.9],
            [-2.0, -2.0, -0.8],
            [0.9, 0.3, -0.2, 0.1],
            0.3,
            0.5,
        ),
    ];
    let merged = merge_gaussians(&members).unwrap();
    // Independent reference: sample the weighted mixture.
    let w: Vec<f64> = members
        .iter()
        .map(|m| f64::from(sigmoid(m.opacity_logit)) * area(&m.log_scale))
        .collect();
    let total: f64 = w.iter().sum();
    let chol: Vec<_> = members
        .iter()
        .map(|m| covariance(m).unwrap().cholesky().unwrap().l())
        .collect();
    let mut rng = SplitMix64::from_state(5);
    let n = 400_000;
    let mut sum = Vector3::zeros();
    let mut sum2 = Matrix3::zeros();
    for _ in 0..n {
        let mut pick = rng.uniform() * total;
        let mut k = 0;
        while k + 1 < members.len() && pick >= w[k] {
            pick -= w[k];
            k += 1;
        }
        let z = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let x = Vector3::from(members[k].mean.map(f64::from)) + chol[k] * z;
        sum += x;
        sum2 += x * x.transpose();
    }
    let mean = sum / n as f64;
    let cov = sum2 / n as f64 - mean * mean.transpose();
    let got_mean = Vector3::from(merged.mean.map(f64::from));
    let got_cov = covariance(&merged).unwrap();
    println!(
        "merge vs Monte-Carlo ({n} samples): |dmean| {:.2e}, max |dcov| {:.2e} (cov max {:.2e})",
        (got_mean - mean).norm(),
        (got_cov - cov).abs().max(),
        cov.abs().max()
    );
    assert!((got_mean - mean).norm() < 2e-3);
    assert!((got_cov - cov).abs().max() < 0.01 * cov.abs().max());
    // Colour is the weighted mean.
    let c0: f64 = members
        .iter()
        .zip(&w)
        .map(|(m, w)| f64::from(m.color[0]) * w / total)
        .sum();
    assert!((f64::from(merged.color[0]) - c0).abs() < 1e-6);
}

#[test]
fn merging_copies_keeps_the_shape_and_composes_opacity() {
    let s = 0.5f32.sqrt();
    let a = g(
        [1.0, 2.0, 3.0],
        [-1.0, -2.0, -3.0],
        [s, 0.0, 0.0, s],
        0.6,
        0.3,
    );
    let m = merge_gaussians(&[a, a]).unwrap();
    let (ca, cm) = (covariance(&a).unwrap(), covariance(&m).unwrap());
    assert!((ca - cm).abs().max() < 1e-6 * ca.abs().max());
    assert_eq!(m.mean, a.mean);
    let alpha = sigmoid(m.opacity_logit);
    assert!((alpha - (1.0 - 0.4 * 0.4)).abs() < 1e-5, "{alpha}");
    // A single member is reproduced.
    let one = merge_gaussians(&[a]).unwrap();
    assert!((sigmoid(one.opacity_logit) - 0.6).abs() < 1e-5);
    assert!((covariance(&one).unwrap() - ca).abs().max() < 1e-6 * ca.abs().max());
}

#[test]
fn tiling_pieces_keep_their_opacity() {
    // Two flat discs side by side (sigma 1 x 1 x 0.01, 2 apart): the merged footprint is about
    // twice the area, so the opacity stays near the members'.
    let id = [1.0, 0.0, 0.0, 0.0];
    let ls = [0.0, 0.0, (0.01f32).ln()];
    let a = g([-1.0, 0.0, 0.0], ls, id, 0.5, 0.5);
    let b = g([1.0, 0.0, 0.0], ls, id, 0.5, 0.5);
    let m = merge_gaussians(&[a, b]).unwrap();
    let alpha = sigmoid(m.opacity_logit);
    // Merged sigmas sqrt(2) x 1: area ratio 1/sqrt(2) per member, alpha = 1 - 0.5^sqrt(2).
    let want = 1.0 - 0.5f32.powf(2.0f32.sqrt());
    assert!((alpha - want).abs() < 1e-4, "{alpha} vs {want}");
    let mut s = m.log_scale.map(|v| v.exp());
    s.sort_by(f32::total_cmp);
    assert!((s[2] - 2.0f32.sqrt()).abs() < 1e-4 && (s[1] - 1.0).abs() < 1e-4);
    assert!(merge_gaussians(&[]).is_err());
}

fn grid_map(n_side: usize) -> GaussianMap {
    let mut map = GaussianMap::new();
    for i in 0..n_side {
        for j in 0..n_side {
            let gs = g(
                [i as f32 * 0.1, j as f32 * 0.1, 5.0],
                [-3.0; 3],
                [1.0, 0.0, 0.0, 0.0],
                0.2 + 0.6 * ((i * 7 + j * 3) % 10) as f32 / 10.0,
                0.5,
            );
            map.push(gs, (i % 5) as u32).unwrap();
        }
    }
    map
}

#[test]
fn coarsen_removes_exactly_and_prefers_useless_and_far() {
    let mut map = grid_map(20);
    for (i, o) in map.observation_count.iter_mut().enumerate() {
        *o = (i % 4) as u32;
    }
    let before = map.clone();
    let centres = [[0.0, 0.0, 5.0]];
    let inputs = CoarsenInputs {
        window_centres_w: &centres,
        distance_scale: 1.0,
    };
    let u = usefulness(&before, &inputs).unwrap();
    let report = coarsen(&mut map, 150, &inputs, &CoarsenConfig::default()).unwrap();
    assert_eq!(map.len(), 250);
    assert_eq!(report.removed, 150);
    assert_eq!(report.merged_away + report.dropped, 150);
    assert!(report.merged_groups > 0 && report.merged_away > 0);
    map.validate().unwrap();
    // Everything removed came from the least useful pool (4 x 150 = 600 > 400: all), but the
    // removed ones are on average far less useful than the kept ones.
    let mean = |keep: bool| {
        let v: Vec<f32> = (0..400)
            .filter(|&i| report.keep[i] == keep)
            .map(|i| u[i])
            .collect();
        v.iter().sum::<f32>() / v.len() as f32
    };
    assert!(
        mean(false) < 0.7 * mean(true),
        "{} vs {}",
        mean(false),
        mean(true)
    );
    // Unchanged survivors are bit-identical; changed ones are listed.
    let mut w = 0;
    for i in 0..400 {
        if report.keep[i] {
            if !report.changed.contains(&w) {
                assert_eq!(map.get(w), before.get(i));
            }
            w += 1;
        }
    }
    assert!(!report.changed.is_empty() && report.changed.len() <= report.merged_groups);
}

#[test]
fn drop_only_and_fit_to_gate() {
    let mut map = grid_map(10);
    let inputs = CoarsenInputs {
        window_centres_w: &[],
        distance_scale: 1.0,
    };
    let cfg = CoarsenConfig {
        merge: false,
        ..CoarsenConfig::default()
    };
    let u = usefulness(&map, &inputs).unwrap();
    let mut sorted = u.clone();
    sorted.sort_by(f32::total_cmp);
    let r = coarsen(&mut map.clone(), 30, &inputs, &cfg).unwrap();
    assert_eq!((r.dropped, r.merged_away), (30, 0));
    for (i, &k) in r.keep.iter().enumerate() {
        if !k {
            assert!(u[i] <= sorted[29]);
        }
    }
    // 100 Gaussians, 64 + 80 extra bytes each, a budget of 90 by bytes: 25 incoming need 35 out.
    let gate = BudgetGate::new(MapBudget::new(1000, 90 * 144)).with_extra_bytes(80);
    let r = coarsen_to_fit(&mut map, &gate, 25, &inputs, &CoarsenConfig::default()).unwrap();
    assert_eq!(r.removed, 35);
    assert_eq!(map.len(), 65);
    gate.check_insert(&map, 25).unwrap();
    assert!(gate.check_insert(&map, 26).is_err());
    // Nothing to do when it fits; an impossible batch is an error and changes nothing.
    let r = coarsen_to_fit(&mut map, &gate, 25, &inputs, &cfg).unwrap();
    assert_eq!(r.removed, 0);
    let before = map.clone();
    assert!(coarsen_to_fit(&mut map, &gate, 91, &inputs, &cfg).is_err());
    assert_eq!(map, before);
    assert!(
        usefulness(
            &map,
            &CoarsenInputs {
                window_centres_w: &[],
                distance_scale: 0.0
            }
        )
        .is_err()
    );
}

#[test]
fn coarsen_is_deterministic() {
    let inputs = CoarsenInputs {
        window_centres_w: &[[1.0, 1.0, 4.0]],
        distance_scale: 2.0,
    };
    let mut a = grid_map(15);
    let mut b = grid_map(15);
    let ra = coarsen(&mut a, 77, &inputs, &CoarsenConfig::default()).unwrap();
    let rb = coarsen(&mut b, 77, &inputs, &CoarsenConfig::default()).unwrap();
    assert_eq!(a, b);
    assert_eq!(ra, rb);
}
