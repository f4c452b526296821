use super::*;

fn gaussian(k: f32) -> Gaussian {
    Gaussian {
        mean: [k, 2.0 * k, -k],
        rotation_wxyz: [1.0, 0.1 * k, 0.0, -0.2],
        log_scale: [-2.0, -1.5 + 0.01 * k, -3.0],
        opacity_logit: 0.5 - k,
        color: [0.1, 0.5, 0.01 * k],
    }
}

fn map_of(n: usize) -> GaussianMap {
    let mut map = GaussianMap::new();
    let gs: Vec<_> = (0..n).map(|i| gaussian(i as f32)).collect();
    map.extend_from_slice(&gs, 7).unwrap();
    map
}

#[test]
fn push_and_get_round_trip() {
    let mut map = GaussianMap::new();
    assert_eq!(map.push(gaussian(1.0), 3).unwrap(), 0);
    assert_eq!(map.push(gaussian(2.0), 4).unwrap(), 1);
    assert_eq!(map.len(), 2);
    assert_eq!(map.get(1), Some(gaussian(2.0)));
    assert_eq!(map.created_by_keyframe, vec![3, 4]);
    assert_eq!(map.observation_count, vec![0, 0]);
    assert!(map.get(2).is_none());
    map.validate().unwrap();
}

#[test]
fn push_rejects_invalid_and_leaves_map_unchanged() {
    let mut map = map_of(2);
    let before = map.clone();
    let mut bad = Vec::new();
    let mut g = gaussian(0.0);
    g.mean[1] = f32::NAN;
    bad.push(("mean[1]", g));
    let mut g = gaussian(0.0);
    g.opacity_logit = f32::INFINITY;
    bad.push(("opacity_logit[0]", g));
    let mut g = gaussian(0.0);
    g.rotation_wxyz = [0.0, 1e-7, 0.0, 0.0];
    bad.push(("rotation_wxyz", g));
    let mut g = gaussian(0.0);
    g.log_scale[2] = 31.0;
    bad.push(("log_scale[2]", g));
    let mut g = gaussian(0.0);
    g.color[0] = f32::NEG_INFINITY;
    bad.push(("color[0]", g));
    for (field, g) in bad {
        let err = map.push(g, 0).unwrap_err().to_string();
        assert!(err.contains("gaussian 2") && err.contains(field), "{err}");
        assert_eq!(map, before);
    }
    // A tiny but not degenerate quaternion and an out-of-[0,1] colour are accepted.
    let mut g = gaussian(0.0);
    g.rotation_wxyz = [0.0, 0.0, 2e-6, 0.0];
    g.color = [-0.2, 1.3, 0.5];
    map.push(g, 0).unwrap();
}

#[test]
fn extend_is_all_or_nothing() {
    let mut map = map_of(3);
    let before = map.clone();
    let mut gs = vec![gaussian(10.0), gaussian(11.0), gaussian(12.0)];
    gs[2].log_scale[0] = f32::NAN;
    let err = map.extend_from_slice(&gs, 1).unwrap_err().to_string();
    assert!(err.contains("gaussian 5 log_scale[0]"), "{err}");
    assert_eq!(map, before);
    gs[2].log_scale[0] = 0.0;
    assert_eq!(map.extend_from_slice(&gs, 1).unwrap(), 3..6);
    assert_eq!(map.get(5), Some(gs[2]));
}

#[test]
fn extend_from_slices_matches_extend_from_slice() {
    let gs: Vec<_> = (0..5).map(|i| gaussian(i as f32)).collect();
    let mut a = GaussianMap::new();
    a.extend_from_slice(&gs, 2).unwrap();
    let means: Vec<_> = gs.iter().map(|g| g.mean).collect();
    let rotations: Vec<_> = gs.iter().map(|g| g.rotation_wxyz).collect();
    let log_scales: Vec<_> = gs.iter().map(|g| g.log_scale).collect();
    let opacity_logits: Vec<_> = gs.iter().map(|g| g.opacity_logit).collect();
    let colors: Vec<_> = gs.iter().map(|g| g.color).collect();
    let parts = GaussianSlices {
        means: &means,
        rotations: &rotations,
        log_scales: &log_scales,
        opacity_logits: &opacity_logits,
        colors: &colors,
    };
    let mut b = GaussianMap::new();
    assert_eq!(b.extend_from_slices(parts, 2).unwrap(), 0..5);
    assert_eq!(a, b);

    let short = GaussianSlices {
        colors: &colors[..4],
        ..parts
    };
    let err = b.extend_from_slices(short, 2).unwrap_err().to_string();
    assert!(err.contains("colors"), "{err}");
    assert_eq!(a, b);
}

#[test]
fn retain_keeps_arrays_in_sync_and_order() {
    let mut map = map_of(6);
    for (i, c) in map.observation_count.iter_mut().enumerate() {
        *c = 100 + i as u32;
    }
    map.created_by_keyframe[4] = 99;
    let keep = [true, false, false, true, true, false];
    assert_eq!(map.retain(&keep).unwrap(), 3);
    map.check_lengths().unwrap();
    assert_eq!(map.len(), 3);
    assert_eq!(map.get(0), Some(gaussian(0.0)));
    assert_eq!(map.get(1), Some(gaussian(3.0)));
    assert_eq!(map.get(2), Some(gaussian(4.0)));
    assert_eq!(map.observation_count, vec![100, 103, 104]);
    assert_eq!(map.created_by_keyframe, vec![7, 7, 99]);
    let err = map.retain(&[true]).unwrap_err();
    assert!(matches!(err, Error::SizeMismatch { .. }));
}

#[test]
fn remove_indices_with_duplicates_and_bad_index() {
    let mut map = map_of(5);
    let keep = map.remove_indices(&[3, 0, 3]).unwrap();
    assert_eq!(keep, vec![false, true, true, false, true]);
    assert_eq!(map.len(), 3);
    assert_eq!(map.get(0), Some(gaussian(1.0)));
    assert_eq!(map.get(2), Some(gaussian(4.0)));
    let before = map.clone();
    let err = map.remove_indices(&[1, 3]).unwrap_err().to_string();
    assert!(err.contains("3 is out of range"), "{err}");
    assert_eq!(map, before);
}

#[test]
fn validate_finds_nan_written_in_place_and_desync() {
    let mut map = map_of(4);
    map.validate().unwrap();
    map.group_mut(ParamGroup::LogScales)[3 * 2 + 1] = f32::NAN;
    map.rotations[3] = [0.0; 4];
    let err = map.validate().unwrap_err().to_string();
    assert!(err.contains("gaussian 2 log_scale[1]"), "{err}");
    assert_eq!(map.invalid_indices().unwrap(), vec![2, 3]);
    map.observation_count.pop();
    let err = map.validate().unwrap_err().to_string();
    assert!(err.contains("observation_count"), "{err}");
}

#[test]
fn flat_groups_alias_the_fields() {
    let mut map = map_of(3);
    for g in ParamGroup::ALL {
        assert_eq!(map.group(g).len(), 3 * g.width());
    }
    assert_eq!(
        ParamGroup::ALL.iter().map(|g| g.width()).sum::<usize>(),
        ParamGroup::FLOATS_PER_GAUSSIAN
    );
    assert_eq!(map.group(ParamGroup::Rotations)[4..8], map.rotations[1]);
    map.group_mut(ParamGroup::Colors)[7] = 0.75;
    assert_eq!(map.colors[2][1], 0.75);
    let [m, _, _, o, _] = map.groups_mut();
    m[5] = -4.0;
    o[0] = 9.0;
    assert_eq!(map.means[1][2], -4.0);
    assert_eq!(map.opacity_logits[0], 9.0);
    for (k, g) in ParamGroup::ALL.iter().enumerate() {
        assert_eq!(g.index(), k);
    }
}

#[test]
fn size_in_bytes_counts_own_and_stated_bytes() {
    let map = map_of(10);
    assert_eq!(GaussianMap::BYTES_PER_GAUSSIAN, 64);
    assert_eq!(map.bytes_per_gaussian(), 64);
    assert_eq!(map.size_in_bytes(0), 640);
    assert_eq!(map.size_in_bytes(116), 10 * 180);
    assert_eq!(map.size_in_bytes(u64::MAX), u64::MAX);
}
