//! `frames.csv`, the per-frame diagnostics of `opengs run`: checked against the files the same
//! run writes beside it (the trajectory and keyframe lists in TUM format, `metrics.json`), so that
//! the columns are tested against an independent reading of the run, not against themselves.

use std::collections::BTreeMap;
use std::path::Path;

use opengs_slam::experiment::FRAMES_CSV_HEADER;

const FRAMES: usize = 12;

/// The rows of `frames.csv` as column name -> cell (a quoted cell may hold commas).
fn read_csv(path: &Path) -> (String, Vec<BTreeMap<String, String>>) {
    let text = std::fs::read_to_string(path).expect("frames.csv");
    let mut lines = text.lines();
    let header = lines.next().expect("header").to_string();
    let names: Vec<&str> = header.split(',').collect();
    let rows = lines
        .map(|line| {
            let mut cells = Vec::new();
            let (mut cell, mut quoted) = (String::new(), false);
            let mut chars = line.chars().peekable();
            while let Some(c) = chars.next() {
                match c {
                    '"' if quoted && chars.peek() == Some(&'"') => {
                        cell.push('"');
                        chars.next();
                    }
                    '"' => quoted = !quoted,
                    ',' if !quoted => cells.push(std::mem::take(&mut cell)),
                    c => cell.push(c),
                }
            }
            cells.push(cell);
            assert_eq!(cells.len(), names.len(), "{line}");
            names
                .iter()
                .map(|n| n.to_string())
                .zip(cells)
                .collect::<BTreeMap<_, _>>()
        })
        .collect();
    (header, rows)
}

/// `(timestamp, centre)` per line of a TUM file.
fn read_tum(path: &Path) -> Vec<(f64, [f64; 3])> {
    std::fs::read_to_string(path)
        .expect("TUM file")
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            (v[0], [v[1], v[2], v[3]])
        })
        .collect()
}

fn num(row: &BTreeMap<String, String>, column: &str) -> Option<f64> {
    let cell = &row[column];
    (!cell.is_empty()).then(|| {
        cell.parse()
            .unwrap_or_else(|e| panic!("{column} {cell:?}: {e}"))
    })
}

#[cfg(feature = "cli")]
#[test]
fn frames_csv_has_a_row_per_frame_that_agrees_with_the_trajectory_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_opengs"))
        .args(["run", "synthetic", "--preset", "ci", "--backend", "cpu"])
        .args(["--synthetic-frames", &FRAMES.to_string()])
        .args(["--synthetic-size", "160x96", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // A run this short may score fewer than the 10 frames image metrics need: the command
    // then fails after writing every file.
    assert!(
        out.status.success() || stderr.contains("frames could be scored"),
        "{stderr}"
    );
    let (header, rows) = read_csv(&dir.path().join("frames.csv"));
    assert_eq!(header, FRAMES_CSV_HEADER);
    assert_eq!(rows.len(), FRAMES, "one row per pushed frame");

    // The keyframe column against keyframes_tum.txt (by timestamp).
    let keyframe_times: Vec<f64> = read_tum(&dir.path().join("keyframes_tum.txt"))
        .iter()
        .map(|k| k.0)
        .collect();
    let marked: Vec<f64> = rows
        .iter()
        .filter(|r| r["keyframe"] == "1")
        .map(|r| num(r, "timestamp_s").unwrap())
        .collect();
    assert!(keyframe_times.len() >= 2, "{keyframe_times:?}");
    assert_eq!(
        marked.len(),
        keyframe_times.len(),
        "{marked:?} {keyframe_times:?}"
    );
    for (a, b) in marked.iter().zip(&keyframe_times) {
        assert!((a - b).abs() < 1e-6, "{marked:?} {keyframe_times:?}");
    }

    // final_step against the distance of consecutive poses of trajectory_tum.txt.
    let poses = read_tum(&dir.path().join("trajectory_tum.txt"));
    assert_eq!(poses.len(), FRAMES);
    assert!(rows[0]["final_step"].is_empty());
    for (i, row) in rows.iter().enumerate().skip(1) {
        let (a, b) = (poses[i - 1].1, poses[i].1);
        let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        let step = num(row, "final_step").unwrap();
        assert!(
            (step - d).abs() <= 1e-9 * (1.0 + d),
            "frame {i}: final_step {step}, trajectory {d}"
        );
    }

    // Every frame has a path; tracked ones have the tracker's figures.
    let sources = [
        "map_pnp",
        "pointmap_pnp",
        "constant_velocity",
        "constant_position",
        "init",
        "init_two_view",
        "tracked",
        "blind",
        "external",
    ];
    let (mut tracked, mut map_pnp) = (0, 0);
    for row in &rows {
        let source = row["prior_source"].as_str();
        assert!(sources.contains(&source), "{source}");
        if !row["gate_verdict"].is_empty() {
            tracked += 1;
            assert!(num(row, "refine_iterations").is_some(), "{row:?}");
            assert!(num(row, "tracked_step").is_some(), "{row:?}");
            assert!(
                ["0", "1"].contains(&row["second_hypothesis"].as_str()),
                "{row:?}"
            );
        } else {
            assert!(row["second_hypothesis"].is_empty(), "{row:?}");
        }
        if !row["pnp_failure"].is_empty() {
            assert!(row["pnp_inliers"].is_empty(), "{row:?}");
        }
        if source == "map_pnp" {
            map_pnp += 1;
            let inliers = num(row, "pnp_inliers").unwrap();
            let candidates = num(row, "pnp_candidates").unwrap();
            let coverage = num(row, "pnp_inlier_coverage").unwrap();
            assert!(inliers >= 4.0 && inliers <= candidates, "{row:?}");
            assert!(coverage > 0.0 && coverage <= 1.0, "{row:?}");
            assert!(num(row, "cost_after").is_some() && !row["gate_reason"].is_empty());
        }
        if source.starts_with("init") {
            assert!(row["pnp_inliers"].is_empty() && row["gate_verdict"].is_empty());
        }
    }
    // Measured: 8 of 12 frames tracked (4 at the start posed by the two-view initialiser), 3 of
    // them from map PnP (at 160x96 the first map is too sparse to lift 12 points for PnP).
    assert!(tracked >= FRAMES / 2, "{tracked} frames tracked");
    assert!(map_pnp >= 1, "no frame tracked from map PnP");

    // The step ratios on the synthetic street: sane and near 1 in the median.
    let mut ratios: Vec<f64> = rows.iter().filter_map(|r| num(r, "step_ratio")).collect();
    assert_eq!(ratios.len(), FRAMES - 1, "a ratio for every step");
    ratios.sort_by(f64::total_cmp);
    let median = ratios[ratios.len() / 2];
    eprintln!("step ratios {ratios:?}");
    assert!(ratios.iter().all(|&r| r > 0.0 && r < 5.0), "{ratios:?}");
    assert!((0.7..1.3).contains(&median), "median step ratio {median}");

    // metrics.json's path lengths agree with the per-frame steps.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap())
            .unwrap();
    let true_sum: f64 = rows.iter().filter_map(|r| num(r, "true_step_m")).sum();
    let est_sum: f64 = rows.iter().filter_map(|r| num(r, "final_step")).sum();
    let path = json["path_length_m"].as_f64().unwrap();
    assert!(
        path > 0.0 && (path - true_sum).abs() <= 1e-9 * path,
        "{path} {true_sum}"
    );
    let estimated = json["path_length_estimated"].as_f64().unwrap();
    assert!((estimated - est_sum).abs() <= 1e-9 * estimated.max(1.0));
    let scaled = json["path_length_estimated_sim3_m"].as_f64().unwrap();
    assert!(
        (scaled / path - 1.0).abs() < 0.3,
        "{scaled} m against {path} m"
    );

    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("](tracking_steps.png)"), "{md}");
    assert!(
        std::fs::metadata(dir.path().join("tracking_steps.png"))
            .unwrap()
            .len()
            > 0
    );
}
