use super::*;
use crate::geometry::So3;

fn image() -> (ImageF32, Intrinsics) {
    (
        ImageF32::filled(4, 3, 3, 0.5).unwrap(),
        Intrinsics::new(4.0, 4.0, 1.5, 1.0, 4, 3).unwrap(),
    )
}

/// A keyframe at camera centre `(x, 0, 0)` looking down +z.
fn kf(id: KeyframeId, x: f64) -> Keyframe {
    let (img, k) = image();
    let t_cw = Se3::new(So3::identity(), Vector3::new(-x, 0.0, 0.0));
    Keyframe::new(
        id,
        u64::from(id) * 5,
        Timestamp(i64::from(id)),
        t_cw,
        img,
        k,
        1.0,
    )
    .unwrap()
}

fn vis(ids: std::ops::Range<u32>) -> Visibility {
    Visibility::from_sorted_indices(ids.collect()).unwrap()
}

#[test]
fn keyframe_validation() {
    let (img, k) = image();
    let t = Se3::identity();
    let mk = |img: ImageF32, d: f64| Keyframe::new(0, 0, Timestamp(0), t, img, k, d);
    assert!(mk(img.clone(), 1.0).is_ok());
    assert!(mk(img.clone(), 0.0).is_err());
    assert!(mk(img.clone(), f64::NAN).is_err());
    assert!(mk(ImageF32::filled(4, 3, 1, 0.5).unwrap(), 1.0).is_err());
    let e = mk(ImageF32::filled(5, 3, 3, 0.5).unwrap(), 1.0).unwrap_err();
    assert!(matches!(e, Error::SizeMismatch { .. }), "{e}");
    let bad_pose = Se3::new(So3::identity(), Vector3::new(f64::NAN, 0.0, 0.0));
    assert!(Keyframe::new(0, 0, Timestamp(0), bad_pose, img.clone(), k, 1.0).is_err());
    let ok = mk(img, 1.0).unwrap();
    assert!(
        ok.clone()
            .with_mask(ImageF32::filled(4, 2, 1, 1.0).unwrap())
            .is_err()
    );
    assert!(
        ok.clone()
            .with_mask(ImageF32::filled(4, 3, 1, 1.0).unwrap())
            .is_ok()
    );
    assert!(
        ok.clone()
            .with_exposure(Exposure::new(f64::INFINITY, 0.0))
            .is_err()
    );
}

#[test]
fn observations_are_sorted_and_looked_up() {
    let obs = vec![
        TrackObservation {
            track_id: 9,
            pixel: [1.0, 2.0],
        },
        TrackObservation {
            track_id: 3,
            pixel: [0.5, 0.25],
        },
    ];
    let k = kf(0, 0.0).with_observations(obs.clone()).unwrap();
    assert_eq!(k.observation(3), Some([0.5, 0.25]));
    assert_eq!(k.observation(9), Some([1.0, 2.0]));
    assert_eq!(k.observation(4), None);
    assert_eq!(k.observations().unwrap()[0].track_id, 3);
    let mut dup = obs;
    dup[1].track_id = 9;
    assert!(kf(0, 0.0).with_observations(dup).is_err());
    assert_eq!(kf(0, 0.0).observation(3), None);
}

#[test]
fn ids_must_increase_by_one() {
    let mut s = KeyframeStore::new(KeyframeStoreConfig::default()).unwrap();
    assert!(s.insert(kf(1, 0.0), vis(0..10)).is_err());
    assert!(s.is_empty());
    s.insert(kf(0, 0.0), vis(0..10)).unwrap();
    assert!(s.insert(kf(0, 0.0), vis(0..10)).is_err());
    assert_eq!(s.next_id(), Some(1));
}

/// Scripted covisibility: each keyframe sees a sliding range of 100 Gaussians shifted by 20 per
/// keyframe, on a straight line 1 unit apart. Overlap with the newest of member `i` steps back
/// `d` keyframes is `(100 - 20 d) / 100`: <= 0.3 from `d = 4` on, so the window stabilises at
/// the 4 newest keyframes, always evicting the one 4 steps back.
#[test]
fn eviction_order_on_a_sliding_covisibility_script() {
    let mut s = KeyframeStore::new(KeyframeStoreConfig::default()).unwrap();
    s.set_initialised();
    let mut evicted = Vec::new();
    for id in 0..10u32 {
        let r = s
            .insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
            .unwrap();
        if let Some((gone, reason)) = r.evicted {
            let EvictionReason::LowOverlap { overlap } = reason else {
                panic!("{reason:?}");
            };
            assert!((overlap - 0.2).abs() < 1e-12, "{overlap}");
            evicted.push(gone);
        }
    }
    assert_eq!(evicted, vec![0, 1, 2, 3, 4, 5]);
    assert_eq!(s.window_ids(), &[9, 8, 7, 6]);
    assert_eq!(s.outside_ids(), &[0, 1, 2, 3, 4, 5]);
    assert!(s.visibility(0).is_none());
    assert!(s.visibility(9).is_some());
}

/// Full covisibility (nothing is evicted for overlap): once the window exceeds 8, the distance
/// rule removes one member per insertion, checked against a brute-force argmax of the score.
/// Keyframes 2 and 3 sit 0.02 apart, so the first distance eviction takes one of them.
#[test]
fn a_full_window_evicts_by_distance_and_stays_bounded() {
    let mut s = KeyframeStore::new(KeyframeStoreConfig::default()).unwrap();
    let xs = [0.0, 1.0, 2.0, 2.02, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
    let mut evicted = Vec::new();
    for (id, &x) in xs.iter().enumerate() {
        let id = id as u32;
        let centres_before: Vec<f64> = std::iter::once(x)
            .chain(s.window_ids().iter().map(|k| s.get(*k).unwrap().centre().x))
            .collect();
        let r = s.insert(kf(id, x), vis(0..50)).unwrap();
        assert!(s.window_ids().len() <= 8);
        if centres_before.len() > 8 {
            // Brute force over the unprotected members.
            let score = |i: usize| {
                let sum: f64 = (2..centres_before.len())
                    .filter(|&j| j != i)
                    .map(|j| 1.0 / ((centres_before[i] - centres_before[j]).abs() + 1e-6))
                    .sum();
                (centres_before[i] - centres_before[0]).abs().sqrt() * sum
            };
            let best = (2..centres_before.len())
                .max_by(|&a, &b| score(a).total_cmp(&score(b)))
                .unwrap();
            let (gone, reason) = r.evicted.unwrap();
            assert!(matches!(reason, EvictionReason::Distance { .. }));
            assert_eq!(
                s.get(gone).unwrap().centre().x,
                centres_before[best],
                "keyframe {id}"
            );
            evicted.push(gone);
        } else {
            assert!(r.evicted.is_none());
        }
    }
    assert_eq!(evicted.len(), 3);
    assert!([2, 3].contains(&evicted[0]), "{evicted:?}");
}

/// Random covisibility and positions over 300 insertions: the window never exceeds its size,
/// the two newest keyframes are never evicted, every keyframe is either in the window or
/// outside it, and the outside list stays sorted.
#[test]
fn invariants_hold_on_random_scripts() {
    let mut rng = Pcg32::new(21);
    let mut s = KeyframeStore::new(KeyframeStoreConfig::default()).unwrap();
    for id in 0..300u32 {
        if id == 40 {
            s.set_initialised();
        }
        let lo = rng.below(200);
        let len = 1 + rng.below(150);
        let x = f64::from(id) + f64::from(rng.below(100)) / 50.0;
        let previous_newest = s.window_ids().first().copied();
        let r = s.insert(kf(id, x), vis(lo..lo + len)).unwrap();
        assert!(s.window_ids().len() <= 8);
        assert_eq!(s.window_ids()[0], id);
        if let Some((gone, _)) = r.evicted {
            assert_ne!(gone, id);
            assert_ne!(
                Some(gone),
                previous_newest,
                "the second newest is protected"
            );
            assert!(!s.window_ids().contains(&gone));
        }
        assert_eq!(s.window_ids().len() + s.outside_ids().len(), s.len());
        assert!(s.outside_ids().windows(2).all(|w| w[0] < w[1]));
        assert!(s.window_ids().iter().all(|k| s.visibility(*k).is_some()));
    }
    assert_eq!(s.window_keyframes().count(), s.window_ids().len());
}

#[test]
fn a_restored_store_matches_the_one_it_was_read_from() {
    let config = KeyframeStoreConfig {
        max_outside_window: 3,
        ..Default::default()
    };
    let mut s = KeyframeStore::new(config).unwrap();
    s.set_initialised();
    for id in 0..9u32 {
        s.insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
            .unwrap();
    }
    let keyframes: Vec<Keyframe> = s.iter().cloned().collect();
    let window = s.window_ids().to_vec();
    let r = KeyframeStore::restore(config, keyframes.clone(), window.clone(), true, s.next_id())
        .unwrap();
    assert_eq!(r.window_ids(), s.window_ids());
    assert_eq!(r.outside_ids(), s.outside_ids());
    assert_eq!(
        (r.len(), r.next_id(), r.is_initialised()),
        (s.len(), s.next_id(), true)
    );
    assert!(window.iter().all(|id| r.visibility(*id).is_some()));
    assert!(r.outside_ids().iter().all(|id| r.visibility(*id).is_none()));
    // Both continue alike.
    let (mut a, mut b) = (s.clone(), r);
    for id in 9..12u32 {
        for st in [&mut a, &mut b] {
            for w in st.window_ids().to_vec() {
                st.set_visibility(w, vis(20 * w..20 * w + 100)).unwrap();
            }
            st.insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
                .unwrap();
        }
        assert_eq!(a.window_ids(), b.window_ids());
        assert_eq!(a.outside_ids(), b.outside_ids());
    }

    let restore = |k: Vec<Keyframe>, w: Vec<u32>, next: Option<u32>| {
        KeyframeStore::restore(config, k, w, true, next)
    };
    let mut twice = keyframes.clone();
    twice.push(kf(3, 0.0));
    assert!(restore(twice, window.clone(), s.next_id()).is_err());
    assert!(restore(keyframes.clone(), vec![window[0], window[0]], s.next_id()).is_err());
    assert!(restore(keyframes.clone(), vec![40], s.next_id()).is_err());
    assert!(restore(keyframes.clone(), window.clone(), Some(3)).is_err());
    // Every keyframe outside the window: beyond the cap of 3.
    assert!(restore(keyframes.clone(), Vec::new(), s.next_id()).is_err());
    let long: Vec<u32> = (0..9).collect();
    assert!(restore(keyframes, long, s.next_id()).is_err());
}

#[test]
fn the_outside_cap_drops_the_oldest() {
    let config = KeyframeStoreConfig {
        max_outside_window: 2,
        ..Default::default()
    };
    let mut s = KeyframeStore::new(config).unwrap();
    s.set_initialised();
    let mut dropped = Vec::new();
    for id in 0..10u32 {
        let r = s
            .insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
            .unwrap();
        dropped.extend(r.archived);
    }
    assert_eq!(dropped, vec![0, 1, 2, 3]);
    // 6 keyframes of 4x3x3 f32 pixels, 4 window sets of 100 indices.
    assert_eq!(s.size_in_bytes(), 6 * 36 * 4 + 4 * 100 * 4);
    assert_eq!(s.outside_ids(), &[4, 5]);
    assert!(s.get(0).is_none());
    assert_eq!(s.len(), 6);
    // What left is archived, with the window members it shared Gaussians with when it left.
    let archived: Vec<_> = s.archive().map(|a| a.id).collect();
    assert_eq!(archived, vec![0, 1, 2, 3]);
    for a in s.archive() {
        assert_eq!(a.frame_id, u64::from(a.id) * 5);
        assert_eq!(a.t_cw, *kf(a.id, f64::from(a.id)).t_cw());
        assert!(
            !a.covisible.is_empty(),
            "keyframe {} has no covisibility",
            a.id
        );
        // Sets 20 id .. 20 id + 100 overlap by 100 - 20 |i - j| when closer than 5 ids.
        for c in &a.covisible {
            let gap = a.id.abs_diff(c.id);
            assert!(gap < 5, "{} and {}", a.id, c.id);
            assert_eq!(c.shared, 100 - 20 * gap);
        }
    }
    let f = s.footprint();
    assert_eq!((f.full, f.archived, f.forgotten), (6, 4, 0));
    assert_eq!(f.full_bytes, s.size_in_bytes() as u64);
    let each = ArchivedKeyframe::max_bytes_for(4, 3, config.window.size) as u64;
    assert!(f.archived_bytes > 0 && f.archived_bytes <= 4 * each);
}

#[test]
fn the_archive_forgets_the_oldest_beyond_its_cap() {
    let config = KeyframeStoreConfig {
        max_outside_window: 2,
        max_archived: 3,
        ..Default::default()
    };
    let mut s = KeyframeStore::new(config).unwrap();
    s.set_initialised();
    let mut forgotten = Vec::new();
    for id in 0..12u32 {
        let r = s
            .insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
            .unwrap();
        forgotten.extend(r.forgotten);
    }
    assert_eq!(forgotten, vec![0, 1, 2]);
    let archived: Vec<_> = s.archive().map(|a| a.id).collect();
    assert_eq!(archived, vec![3, 4, 5]);
    let f = s.footprint();
    assert_eq!((f.archived, f.forgotten), (3, 3));
    let bytes: usize = s.archive().map(|a| a.size_in_bytes()).sum();
    assert_eq!(f.archived_bytes, bytes as u64);
    // Restoring an archive: ids neither held in full nor repeated nor in the future.
    let saved: Vec<_> = s.archive().cloned().collect();
    let restore = |held: &[u32], next: u32, archive: Vec<ArchivedKeyframe>| {
        let keyframes = held.iter().map(|&i| kf(i, f64::from(i))).collect();
        let mut st = KeyframeStore::restore(config, keyframes, Vec::new(), true, Some(next))?;
        st.restore_archive(archive)?;
        Ok::<_, Error>(st.archive().count())
    };
    assert_eq!(restore(&[9, 10], 12, saved.clone()).unwrap(), 3);
    assert!(
        restore(&[4, 10], 12, saved.clone()).is_err(),
        "4 is held in full"
    );
    assert!(
        restore(&[9, 10], 5, saved.clone()).is_err(),
        "5 is not below the next id"
    );
    let mut twice = saved.clone();
    twice.push(saved[0].clone());
    assert!(restore(&[9, 10], 12, twice).is_err());
}

#[test]
fn sampling_is_seeded_distinct_and_covers_the_outside() {
    let run = |seed: u64| {
        let config = KeyframeStoreConfig {
            seed,
            ..Default::default()
        };
        let mut s = KeyframeStore::new(config).unwrap();
        s.set_initialised();
        for id in 0..14u32 {
            s.insert(kf(id, f64::from(id)), vis(20 * id..20 * id + 100))
                .unwrap();
        }
        let mut out = Vec::new();
        let mut draws = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..200 {
            s.sample_outside(2, &mut out);
            assert_eq!(out.len(), 2);
            assert_ne!(out[0], out[1]);
            for id in &out {
                assert!(s.outside_ids().contains(id));
                seen.insert(*id);
            }
            draws.extend_from_slice(&out);
        }
        assert_eq!(seen.len(), s.outside_ids().len(), "every keyframe drawn");
        // Asking for more than there are gives all of them.
        s.sample_outside(100, &mut out);
        assert_eq!(out, s.outside_ids());
        draws
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

#[test]
fn updates_and_gaussian_pruning() {
    let mut s = KeyframeStore::new(KeyframeStoreConfig::default()).unwrap();
    s.insert(kf(0, 0.0), vis(0..4)).unwrap();
    s.insert(kf(1, 1.0), vis(2..6)).unwrap();
    let t = Se3::new(So3::exp(&Vector3::new(0.0, 0.1, 0.0)), Vector3::zeros());
    s.set_pose(1, t).unwrap();
    assert_eq!(s.get(1).unwrap().t_cw(), &t);
    s.set_exposure(0, Exposure::new(0.1, -0.02)).unwrap();
    assert_eq!(s.get(0).unwrap().exposure(), Exposure::new(0.1, -0.02));
    s.set_median_depth(0, 2.5).unwrap();
    assert_eq!(s.get(0).unwrap().median_depth(), 2.5);
    assert!(s.set_pose(5, t).is_err());
    assert!(s.set_exposure(0, Exposure::new(f64::NAN, 0.0)).is_err());
    assert!(s.set_median_depth(0, -1.0).is_err());
    // Remove Gaussians 1 and 3 of 7.
    let keep = [true, false, true, false, true, true, true];
    s.retain_gaussians(&keep).unwrap();
    assert_eq!(s.visibility(0).unwrap().indices(), &[0, 1]);
    assert_eq!(s.visibility(1).unwrap().indices(), &[1, 2, 3]);
    // A mask shorter than what a set refers to is refused, and nothing changes.
    assert!(s.retain_gaussians(&[true, true]).is_err());
    assert_eq!(s.visibility(1).unwrap().indices(), &[1, 2, 3]);
    s.set_visibility(1, vis(0..1)).unwrap();
    assert_eq!(s.visibility(1).unwrap().len(), 1);
    assert!(s.set_visibility(7, vis(0..1)).is_err());
}
