//! Dataset readers on the real KITTI odometry sequence 06 (frames 0-50, `image_0` only) in
//! `../shared/data/kitti_odometry`.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector3};
use opengs_slam::Timestamp;
use opengs_slam::dataset::{
    DatasetFormat, FrameList, KittiCamera, Sequence, open_kitti, open_sequence,
};

fn kitti_root() -> Option<PathBuf> {
    crate::prereq::shared_path("data/kitti_odometry")
}

/// The poses file read independently of the reader: row-major 3x4 `T_world_cam0` per line.
fn reference_t_w_cam0(root: &Path) -> Vec<Matrix4<f64>> {
    std::fs::read_to_string(root.join("poses/06.txt"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 12);
            let mut m = Matrix4::identity();
            for r in 0..3 {
                for c in 0..4 {
                    m[(r, c)] = v[4 * r + c];
                }
            }
            m
        })
        .collect()
}

/// `times.txt` read independently: seconds through f64, rounded to ns (the values have 7
/// significant digits, far inside f64's exact range).
fn reference_times_ns(root: &Path) -> Vec<i64> {
    std::fs::read_to_string(root.join("sequences/06/times.txt"))
        .unwrap()
        .lines()
        .map(|l| (l.trim().parse::<f64>().unwrap() * 1e9).round() as i64)
        .collect()
}

#[test]
fn kitti_06_grey_camera_real_data() {
    let Some(root) = kitti_root() else { return };
    let seq = open_kitti(&root.join("sequences/06"), KittiCamera::Grey0).unwrap();
    assert_eq!(seq.len(), 51);
    let k = seq.intrinsics();
    assert_eq!((k.width, k.height), (1226, 370));
    assert_eq!(
        (k.fx, k.fy, k.cx, k.cy),
        (707.0912, 707.0912, 601.8873, 183.1104)
    );
    assert_eq!(seq.calibration().distortion, None);
    assert!(seq.has_ground_truth());

    let infos = seq.infos().unwrap();
    let times = reference_times_ns(&root);
    for (i, info) in infos.iter().enumerate() {
        assert_eq!(info.source_index, i);
        assert_eq!(info.timestamp.nanos(), times[i], "frame {i}");
    }
    assert_eq!(infos[1].timestamp, Timestamp(104_498_900));

    // Ground truth: T_cw is the inverse of the file's T_world_cam0 (camera 0 is read).
    let reference = reference_t_w_cam0(&root);
    for (i, info) in infos.iter().enumerate() {
        let t_cw = info.ground_truth_t_cw.unwrap();
        let err = (t_cw.matrix() * reference[i] - Matrix4::identity())
            .abs()
            .max();
        assert!(err < 1e-6, "frame {i}: |T_cw T_wc - I| = {err}");
    }
    let first = infos[0].ground_truth_t_cw.unwrap();
    assert!((first.matrix() - Matrix4::identity()).abs().max() < 1e-9);
    let centre = |i: usize| {
        let t = infos[i].ground_truth_t_cw.unwrap();
        -(t.rotation.inverse().act(&t.translation))
    };
    let c50 = centre(50);
    let path_m: f64 = (0..50).map(|i| (centre(i + 1) - centre(i)).norm()).sum();
    eprintln!(
        "KITTI 06: frame 50 at {:.4} m from frame 0, path {path_m:.4} m",
        c50.norm()
    );
    assert!((c50 - Vector3::new(-0.981436, -1.190278, 59.83857)).norm() < 1e-5);
    assert!((59.8..59.95).contains(&c50.norm()));
    assert!((59.8..59.95).contains(&path_m));

    // Grey images come back as RGB with the channel replicated, equal to the PNG's luma.
    let frame = seq.frame(17).unwrap();
    assert_eq!((frame.index, frame.source_index), (17, 17));
    assert_eq!(frame.image.dimensions(), (1226, 370));
    let luma = image::open(root.join("sequences/06/image_0/000017.png"))
        .unwrap()
        .into_luma8();
    let mut distinct = std::collections::BTreeSet::new();
    for (p, l) in frame.image.pixels().zip(luma.pixels()) {
        assert_eq!(p.0, [l.0[0]; 3]);
        distinct.insert(l.0[0]);
    }
    assert!(distinct.len() > 100, "a real image, not a flat one");

    // Auto-detection finds KITTI and the only camera present, image_0.
    let auto = open_sequence(&root.join("sequences/06"), None).unwrap();
    assert_eq!(auto.len(), 51);
    assert!(auto.description().contains("image_0"));
    assert_eq!(
        opengs_slam::dataset::detect_format(&root.join("sequences/06")).unwrap(),
        DatasetFormat::Kitti
    );
    // The shared copy has no colour camera: calib.txt has no P2, and the error says so.
    let e = open_kitti(&root.join("sequences/06"), KittiCamera::Colour2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("P2"), "{e}");
}

#[test]
fn kitti_06_frame_lists_replay_uniformly() {
    let Some(root) = kitti_root() else { return };
    let seq = open_kitti(&root.join("sequences/06"), KittiCamera::Grey0).unwrap();
    let times = reference_times_ns(&root);
    let mut gaps: Vec<i64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_unstable();
    // 50 gaps: the median is the midpoint of the two middle ones (rounded down).
    let median = (gaps[24] + gaps[25]) / 2;
    assert_eq!(median, 103_882_500);

    let reference = reference_t_w_cam0(&root);
    for seed in 1..=5 {
        let list_path = root.join(format!("frame_lists/06_stride1-3_seed{seed}.txt"));
        let list = FrameList::read(&list_path).unwrap();
        let indices: Vec<usize> = std::fs::read_to_string(&list_path)
            .unwrap()
            .lines()
            .map(|l| l.trim().parse().unwrap())
            .collect();
        assert_eq!(list.indices(), indices.as_slice());
        let replay = list.apply(&seq).unwrap();
        assert_eq!(replay.interval_ns(), median);
        assert_eq!(replay.len(), indices.len());
        for (i, &src) in indices.iter().enumerate() {
            let info = replay.info(i).unwrap();
            assert_eq!(info.source_index, src);
            assert_eq!(info.timestamp.nanos(), i as i64 * median);
            let t_cw = info.ground_truth_t_cw.unwrap();
            let err = (t_cw.matrix() * reference[src] - Matrix4::identity())
                .abs()
                .max();
            assert!(err < 1e-6, "seed {seed}, replay frame {i} (source {src})");
        }
        // The decoded frame is the listed source frame, with the replay's index and time.
        let last = replay.len() - 1;
        let f = replay.frame(last).unwrap();
        assert_eq!((f.index, f.source_index), (last, indices[last]));
        assert_eq!(f.timestamp.nanos(), last as i64 * median);
        assert_eq!(f.image, seq.image(indices[last]).unwrap());
        if seed == 1 {
            assert_eq!(indices.len(), 25);
            assert_eq!(&indices[..5], &[0, 2, 4, 7, 10]);
        }
    }
}
