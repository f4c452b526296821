use super::*;

#[test]
fn letterbox_maps_content_edges_to_frame_edges() {
    let lb = Letterbox::new(1226, 370, 640);
    assert_eq!((lb.width, lb.height), (640, 193));
    // The left edge of network pixel 0 is the left edge of frame pixel 0 (-0.5), and the
    // right edge of the last content pixel is the frame's right edge.
    let [u0, v0] = lb.to_frame(-0.5, -0.5);
    assert!((u0 + 0.5).abs() < 1e-5 && (v0 + 0.5).abs() < 1e-5);
    let [u1, v1] = lb.to_frame(639.5, 192.5);
    assert!((u1 - 1225.5).abs() < 1e-3 && (v1 - 369.5).abs() < 1e-3);
}

#[test]
fn bilinear_taps_follow_xfeats_grid_and_sum_to_one() {
    // x = 0 sits at feature coordinate -0.5 (clamped to 0); x = S - 1 at cells - 0.5.
    let t = bilinear_taps(80, 640, 0.0, 0.0);
    assert_eq!(t[0], (0, 1.0));
    let x = 100.0;
    let g = x * 80.0 / 639.0 - 0.5;
    let t = bilinear_taps(80, 640, x, 0.0);
    let centroid: f64 = t.iter().map(|&(i, w)| f64::from(w) * (i % 80) as f64).sum();
    assert!((centroid - g).abs() < 1e-5, "{centroid} vs {g}");
    assert!((t.iter().map(|t| t.1).sum::<f32>() - 1.0).abs() < 1e-6);
}

#[test]
fn mutual_matches_are_mutual_and_thresholded() {
    let unit = |v: [f32; 2]| {
        let n = (v[0] * v[0] + v[1] * v[1]).sqrt();
        [v[0] / n, v[1] / n]
    };
    let kp = |ds: &[[f32; 2]]| Keypoints {
        positions: vec![[0.0, 0.0]; ds.len()],
        scores: vec![1.0; ds.len()],
        descriptors: ds.iter().flat_map(|d| unit(*d)).collect(),
        dim: 2,
    };
    // a0 and a1 both prefer b0, which prefers a0; a2 is far from everything in b but b1 is
    // its nearest (and a2 is b1's nearest) with a similarity below the threshold.
    let a = kp(&[[1.0, 0.0], [1.0, 0.2], [-1.0, 0.3]]);
    let b = kp(&[[1.0, 0.01], [0.0, 1.0]]);
    let m = mutual_matches(&a, &b, 0.5).expect("matches");
    assert_eq!(m.len(), 1);
    assert_eq!((m[0].0, m[0].1), (0, 0));
    let m = mutual_matches(&a, &b, -1.0).expect("matches");
    assert_eq!(
        m.iter().map(|m| (m.0, m.1)).collect::<Vec<_>>(),
        vec![(0, 0), (2, 1)]
    );
    let mut c = b.clone();
    c.dim = 1;
    c.descriptors.truncate(2);
    assert!(mutual_matches(&a, &c, 0.5).is_err());
}

#[test]
fn config_validation_names_the_field() {
    let mut c = XFeatConfig::new("x.onnx");
    c.top_k = 0;
    assert!(matches!(c.validate(), Err(Error::InvalidInput { what, .. }) if what == "xfeat.top_k"));
    let mut c = XFeatConfig::new("x.onnx");
    c.min_cosine_similarity = 1.5;
    assert!(c.validate().is_err());
    let mut c = XFeatConfig::new("x.onnx");
    c.two_view.min_matches_for_geometry = 3;
    assert!(
        matches!(c.validate(), Err(Error::InvalidInput { what, .. }) if what.starts_with("xfeat.two_view"))
    );
}
