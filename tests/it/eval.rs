//! Golden tests of the trajectory metrics against evo's published values on real TUM RGB-D
//! trajectories (`../shared/data/trajectories`, GPL-3 data read in place, never copied).

use opengs_slam::eval::{AlignMode, Association, AteOptions, ate, read_tum};

/// `evo_ape tum GT EST -as` (max time difference 0.01 s): (files, ATE RMSE [m] as published,
/// matched poses, estimated poses, Sim(3) scale).
const GOLDEN: [(&str, &str, f64, usize, usize, f64); 2] = [
    (
        "freiburg1_xyz-groundtruth.txt",
        "freiburg1_xyz-ORB_kf_mono.txt",
        0.009755,
        32,
        32,
        1.105_622_363_737_034_2,
    ),
    (
        "fr2_desk_groundtruth.txt",
        "fr2_desk_ORB_kf_mono.txt",
        0.007729,
        118,
        157,
        2.228_021_753_589_329,
    ),
];

#[test]
fn ate_sim3_matches_evo_on_tum_trajectories() {
    let Some(dir) = crate::prereq::shared_path("data/trajectories") else {
        return;
    };
    for (gt_file, est_file, rmse, matched, est_poses, scale) in GOLDEN {
        let gt = read_tum(&dir.join(gt_file)).unwrap();
        let est = read_tum(&dir.join(est_file)).unwrap();
        let opts = AteOptions {
            association: Association::Timestamp { max_diff_s: 0.01 },
            align: AlignMode::Sim3,
        };
        let r = ate(&gt, &est, &opts).unwrap();
        eprintln!(
            "{est_file}: ATE {:.9} m (evo {rmse}), {} of {} matched, scale {:.16}",
            r.rmse(),
            r.matched(),
            r.est_poses,
            r.scale()
        );
        assert_eq!(r.est_poses, est_poses, "{est_file}");
        assert_eq!(r.matched(), matched, "{est_file}");
        // evo publishes the ATE to 6 decimals.
        assert!((r.rmse() - rmse).abs() <= 1e-6, "{est_file}: {}", r.rmse());
        assert!(
            (r.scale() - scale).abs() <= 1e-9,
            "{est_file}: {}",
            r.scale()
        );
        // One-to-one, in estimate order.
        assert!(
            r.pairs
                .windows(2)
                .all(|w| w[0].est < w[1].est && w[0].gt < w[1].gt)
        );
    }
}

#[test]
fn ate_se3_and_unaligned_are_worse_than_sim3_on_monocular_estimates() {
    let Some(dir) = crate::prereq::shared_path("data/trajectories") else {
        return;
    };
    let (gt_file, est_file, rmse, ..) = GOLDEN[1];
    let gt = read_tum(&dir.join(gt_file)).unwrap();
    let est = read_tum(&dir.join(est_file)).unwrap();
    let with = |align| {
        let opts = AteOptions {
            align,
            ..AteOptions::default()
        };
        ate(&gt, &est, &opts).unwrap()
    };
    // A monocular estimate at scale ~1/2.2: only Sim(3) removes the scale.
    let se3 = with(AlignMode::Se3);
    let none = with(AlignMode::None);
    assert_eq!(se3.scale(), 1.0);
    assert!(se3.rmse() > 10.0 * rmse, "SE(3) ATE {}", se3.rmse());
    assert!(
        none.rmse() > se3.rmse(),
        "{} vs {}",
        none.rmse(),
        se3.rmse()
    );
}

/// The CLI prints evo's figure (the README's first command).
#[cfg(feature = "cli")]
#[test]
fn cli_eval_ate_prints_evo_value() {
    let Some(dir) = crate::prereq::shared_path("data/trajectories") else {
        return;
    };
    let run = |extra: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_opengs"))
            .args(["eval", "ate", "--gt"])
            .arg(dir.join("freiburg1_xyz-groundtruth.txt"))
            .arg("--est")
            .arg(dir.join("freiburg1_xyz-ORB_kf_mono.txt"))
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let text = run(&[]);
    assert!(text.contains("ATE RMSE: 0.009755 m"), "{text}");
    let json: serde_json::Value = serde_json::from_str(&run(&["--json"])).unwrap();
    assert_eq!(json["matched"], 32);
    let rmse = json["rmse"].as_f64().unwrap();
    let scale = json["scale"].as_f64().unwrap();
    assert!((rmse - 0.009755).abs() <= 1e-6, "{rmse}");
    assert!((scale - 1.105_622_363_737_034_2).abs() <= 1e-9, "{scale}");
    // A bad argument combination is an error naming the option, not a panic.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_opengs"))
        .args([
            "eval", "ate", "--gt", "a", "--est", "b", "--format", "kitti",
        ])
        .args(["--t-max-diff", "0.1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--t-max-diff"));
}
