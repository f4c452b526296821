//! Tests of the system config: presets, TOML round trips, field-naming errors.

use super::*;

#[test]
fn presets_validate_and_round_trip_through_toml() {
    for name in PRESETS {
        let c = SlamConfig::preset(name, CameraSection::default()).unwrap();
        c.validate().unwrap();
        let text = c.to_toml_string().unwrap();
        let back = SlamConfig::from_toml_str(&text).unwrap();
        assert_eq!(back, c, "{name}");
        assert_eq!(back.hash(), c.hash());
    }
    assert!(SlamConfig::preset("fast", CameraSection::default()).is_err());
    let a = SlamConfig::preset("cpu", CameraSection::default()).unwrap();
    let b = SlamConfig::preset("ci", CameraSection::default()).unwrap();
    assert_ne!(a.hash(), b.hash());
}

#[test]
fn partial_files_take_defaults_and_errors_name_the_field() {
    let c = SlamConfig::from_toml_str(
        "[camera]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\n\
         [mapping]\nwindow_size = 6\n[tracking.frontend]\nkind = \"xfeat\"\nmodel = \"x.onnx\"\n",
    )
    .unwrap();
    assert_eq!(c.mapping.window_size, 6);
    assert_eq!(c.mapping.pose_window, 3);
    assert_eq!(
        c.tracking.frontend,
        FrontendKind::Xfeat {
            model: "x.onnx".into()
        }
    );
    let err = SlamConfig::from_toml_str("[mapping]\nwindow_size = 1\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("mapping.window_size"), "{err}");
    let err = SlamConfig::from_toml_str("[mapping]\nwindow = 8\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("window"), "{err}");
    let err = SlamConfig::from_toml_str("[frame]\ntracking_scale = 1.5\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("frame.tracking_scale"), "{err}");
    let err = SlamConfig::from_toml_str(
        "[runtime]\ndeterministic = true\nasync_mapping = true\nbackend = \"cpu\"\nthreads = 2\n",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("runtime.async_mapping"), "{err}");
    let c = SlamConfig::from_toml_str("[mapping]\nlocalisation_only = true\n").unwrap();
    assert!(c.mapping.localisation_only);
    assert!(!SlamConfig::default().mapping.localisation_only);
    let back = SlamConfig::from_toml_str(&c.to_toml_string().unwrap()).unwrap();
    assert_eq!(back, c);
    assert_ne!(c.hash(), SlamConfig::default().hash());
    let err = SlamConfig::from_toml_str("[mapping]\nlocalisation_only = 1\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("localisation_only"), "{err}");
    let err = SlamConfig::from_toml_str(
        "[camera]\nwidth = 0\nheight = 1\nfx = 1.0\nfy = 1.0\ncx = 0.0\ncy = 0.0\n",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("camera"), "{err}");
}

#[test]
fn prior_modes_keep_their_toml_spelling() {
    for (text, mode) in [
        ("map", PriorMode::Map),
        ("pointmap", PriorMode::Pointmap),
        ("motion", PriorMode::MotionOnly),
    ] {
        let c = SlamConfig::from_toml_str(&format!("[tracking]\nprior = \"{text}\"\n")).unwrap();
        assert_eq!(c.tracking.prior, mode);
        let toml = c.to_toml_string().unwrap();
        assert!(toml.contains(&format!("prior = \"{text}\"")), "{toml}");
        let scale = crate::gaussians::SceneScale::monocular();
        assert_eq!(c.tracker_config(&scale).unwrap().prior_mode, mode);
    }
    assert!(SlamConfig::from_toml_str("[tracking]\nprior = \"motion_only\"\n").is_err());
}

/// The paper's and the reference's bundle-adjustment schedule: every window view in every
/// iteration and no convergence stop, down to the mapper's config.
#[test]
fn paper_presets_keep_the_full_ba_schedule() {
    let scale = crate::gaussians::SceneScale::monocular();
    for name in ["paper", "reference"] {
        let c = SlamConfig::preset(name, CameraSection::default()).unwrap();
        assert_eq!(c.mapping.views_per_iteration, 0, "{name}");
        assert_eq!(c.mapping.early_stop_window, 0, "{name}");
        let m = c.mapper_config(&scale, false).unwrap();
        assert_eq!(m.ba.views_per_iteration, 0, "{name}");
        assert_eq!(m.ba.early_stop, None, "{name}");
        assert_eq!(m.ba.iterations_per_keyframe, 150, "{name}");
        assert_eq!(m.ba.random_older_views, 2, "{name}");
    }
    // The knobs reach the mapper and are checked.
    let c = SlamConfig::from_toml_str(
        "[mapping]\nviews_per_iteration = 3\nearly_stop_window = 5\n\
         early_stop_min_decrease = 0.01\nearly_stop_min_iterations = 12\n",
    )
    .unwrap();
    let m = c.mapper_config(&scale, false).unwrap();
    assert_eq!(m.ba.views_per_iteration, 3);
    let e = m.ba.early_stop.unwrap();
    assert_eq!(
        (e.window, e.min_relative_decrease, e.min_iterations),
        (5, 0.01, 12)
    );
    let err = SlamConfig::from_toml_str("[mapping]\nearly_stop_min_decrease = -1.0\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("mapping.early_stop_min_decrease"), "{err}");
}

#[test]
fn camera_height_is_optional_checked_and_derives_the_road_plane_setup() {
    let base =
        "[camera]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\n";
    let off = SlamConfig::from_toml_str(base).unwrap();
    assert_eq!(off.camera_height_m(), None);
    // Absent, the TOML (and so the config hash) is as before the field existed.
    assert!(!off.to_toml_string().unwrap().contains("height_m"));
    let scale = SceneScale::monocular();
    assert!(
        off.mapper_config(&scale, false)
            .unwrap()
            .road_plane
            .is_none()
    );
    let zero = SlamConfig::from_toml_str(&format!("{base}height_m = 0.0\n")).unwrap();
    assert_eq!(zero.camera_height_m(), None, "0 switches it off");
    let on = SlamConfig::from_toml_str(&format!("{base}height_m = 1.65\n")).unwrap();
    assert_eq!(on.camera_height_m(), Some(1.65));
    let setup = on.mapper_config(&scale, false).unwrap().road_plane.unwrap();
    assert_eq!(setup.up_c, [0.0, -1.0, 0.0]);
    // External poses are metric already: no road plane then.
    assert!(on.mapper_config(&scale, true).unwrap().road_plane.is_none());
    for bad in ["-1.0", "nan", "1000.0"] {
        let err = SlamConfig::from_toml_str(&format!("{base}height_m = {bad}\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("camera.height_m"), "{bad}: {err}");
    }
    // With a vehicle extrinsic, up is the vehicle's +z in camera axes: a camera looking along
    // the vehicle's x (forward) with OpenCV axes has R_vc = [[0,0,1],[-1,0,0],[0,-1,0]].
    let mut c = on.clone();
    c.camera.t_vehicle_camera = Some([
        0.0, 0.0, 1.0, 1.5, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.4, 0.0, 0.0, 0.0, 1.0,
    ]);
    let up = c.camera_up();
    assert!(
        (up - nalgebra::Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12,
        "{up}"
    );
}

#[test]
fn keyframe_thresholds_reach_the_policy_and_are_checked() {
    let d = SlamConfig::default().policy_config();
    assert_eq!(d, KeyframePolicyConfig::default());
    let c = SlamConfig::from_toml_str(
        "[tracking.keyframe]\ntranslation_fraction = 0.12\nmin_translation_fraction = 0.08\n",
    )
    .unwrap();
    let p = c.policy_config();
    assert_eq!(p.translation_fraction, 0.12);
    assert_eq!(p.min_translation_fraction, 0.08);
    assert_eq!(p.max_iou, d.max_iou);
    assert_eq!(p.window_size, c.mapping.window_size);
    let back = SlamConfig::from_toml_str(&c.to_toml_string().unwrap()).unwrap();
    assert_eq!(back, c);
    assert_ne!(c.hash(), SlamConfig::default().hash());
    let err = SlamConfig::from_toml_str(
        "[tracking.keyframe]\ntranslation_fraction = 0.04\nmin_translation_fraction = 0.05\n",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("min_translation_fraction"), "{err}");
    let err = SlamConfig::from_toml_str("[tracking.keyframe]\nmax_iou = 1.5\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("tracking.keyframe.max_iou"), "{err}");
    let err = SlamConfig::from_toml_str("[tracking.keyframe]\ninterval = 3\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("interval"), "{err}");
}

#[test]
fn motion_steps_reach_the_tracker_and_are_checked() {
    let scale = crate::gaussians::SceneScale::monocular();
    let d = SlamConfig::default();
    assert_eq!(d.tracking.motion_steps, 1);
    assert_eq!(d.tracker_config(&scale).unwrap().motion_steps, 1);
    let c = SlamConfig::from_toml_str("[tracking]\nmotion_steps = 3\n").unwrap();
    assert_eq!(c.tracker_config(&scale).unwrap().motion_steps, 3);
    let back = SlamConfig::from_toml_str(&c.to_toml_string().unwrap()).unwrap();
    assert_eq!(back, c);
    for bad in ["0", "31"] {
        let err = SlamConfig::from_toml_str(&format!("[tracking]\nmotion_steps = {bad}\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("tracking.motion_steps"), "{bad}: {err}");
    }
}

#[test]
fn the_triangulation_parallax_threshold_reaches_the_mapper_and_is_checked() {
    let scale = crate::gaussians::SceneScale::monocular();
    let d = SlamConfig::default();
    assert_eq!(
        d.mapper_config(&scale, false)
            .unwrap()
            .triangulation
            .min_parallax_deg,
        crate::mapping::triangulate::TriangulationConfig::default().min_parallax_deg
    );
    let c = SlamConfig::from_toml_str("[mapping]\nmin_parallax_deg = 3.0\n").unwrap();
    assert_eq!(
        c.mapper_config(&scale, false)
            .unwrap()
            .triangulation
            .min_parallax_deg,
        3.0
    );
    for bad in ["0.0", "-1.0", "45.0", "nan"] {
        let err = SlamConfig::from_toml_str(&format!("[mapping]\nmin_parallax_deg = {bad}\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("mapping.min_parallax_deg"), "{bad}: {err}");
    }
}
