use nalgebra::{Vector2, Vector3};

use super::*;
use crate::geometry::So3;
use crate::rng::SplitMix64;

/// A `w x h` keyframe whose pixels are seeded noise (or `flat`), at camera centre (x, 0, 0).
fn keyframe(w: usize, h: usize, seed: u64, flat: Option<f32>) -> Keyframe {
    let mut rng = SplitMix64::new(seed);
    let mut img = ImageF32::zeros(w, h, 3).unwrap();
    for v in img.data_mut() {
        *v = flat.unwrap_or_else(|| rng.uniform_f32());
    }
    let k = Intrinsics::new(
        0.8 * w as f64,
        0.8 * w as f64,
        0.5 * w as f64 - 0.3,
        0.5 * h as f64 + 0.2,
        w as u32,
        h as u32,
    )
    .unwrap();
    let t_cw = Se3::new(So3::identity(), Vector3::new(-1.0, 0.0, 0.0));
    Keyframe::new(3, 15, Timestamp(7), t_cw, img, k, 2.0).unwrap()
}

#[test]
fn the_thumbnail_is_the_box_mean_with_matching_intrinsics() {
    let kf = keyframe(162, 98, 1, None);
    let a = ArchivedKeyframe::from_keyframe(&kf, Vec::new());
    let t = &a.thumbnail;
    // 162 / 4 = 40 columns (the last 2 full columns fill no box), 98 / 4 = 24 rows.
    assert_eq!((t.intrinsics.width, t.intrinsics.height), (40, 24));
    assert_eq!(t.rgb.len(), 40 * 24 * 3);
    // Pixel (7, 5), green: the mean of full pixels 28..32 x 20..24, quantised.
    let mean: f32 = (20..24)
        .flat_map(|y| (28..32).map(move |x| (x, y)))
        .map(|(x, y)| kf.image().get(x, y, 1))
        .sum::<f32>()
        / 16.0;
    let got = f32::from(t.rgb[(5 * 40 + 7) * 3 + 1]) / 255.0;
    assert!((got - mean).abs() <= 0.5 / 255.0 + 1e-6, "{got} vs {mean}");
    // A world point projects to the thumbnail where its full-resolution pixel's box is.
    let k = kf.intrinsics();
    for p in [Vector2::new(0.2, -0.1), Vector2::new(-0.5, 0.3)] {
        let full = k.from_normalized(&p);
        let small = t.intrinsics.from_normalized(&p);
        let expect = (full + Vector2::new(0.5, 0.5)) / 4.0 - Vector2::new(0.5, 0.5);
        assert!((small - expect).norm() < 1e-12);
    }
    // Wide images take a larger factor: at most 160 pixels wide.
    let wide = ArchivedKeyframe::from_keyframe(&keyframe(1241, 376, 2, None), Vec::new());
    assert_eq!(wide.thumbnail.intrinsics.width, 155);
    assert_eq!(thumbnail_factor(1241, 376), 8);
    // A tiny image keeps one pixel.
    let tiny = ArchivedKeyframe::from_keyframe(&keyframe(3, 2, 3, None), Vec::new());
    assert_eq!(tiny.thumbnail.rgb.len(), 3);
}

#[test]
fn the_descriptor_recognises_the_same_place_under_another_exposure() {
    let a = ArchivedKeyframe::from_keyframe(&keyframe(160, 96, 4, None), Vec::new());
    let norm: f32 = a.descriptor.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
    assert!((a.similarity(&a) - 1.0).abs() < 1e-5);
    // Gain and offset leave it unchanged.
    let mut brighter = keyframe(160, 96, 4, None);
    let img = {
        let mut img = brighter.image().clone();
        img.data_mut().iter_mut().for_each(|v| *v = 0.7 * *v + 0.1);
        img
    };
    brighter = Keyframe::new(
        3,
        15,
        Timestamp(7),
        *brighter.t_cw(),
        img,
        *brighter.intrinsics(),
        2.0,
    )
    .unwrap();
    let b = ArchivedKeyframe::from_keyframe(&brighter, Vec::new());
    assert!(a.similarity(&b) > 0.999, "{}", a.similarity(&b));
    // Another place does not look like it; a flat image has no descriptor.
    let other = ArchivedKeyframe::from_keyframe(&keyframe(160, 96, 5, None), Vec::new());
    assert!(a.similarity(&other) < 0.6, "{}", a.similarity(&other));
    let flat = ArchivedKeyframe::from_keyframe(&keyframe(160, 96, 6, Some(0.4)), Vec::new());
    assert!(flat.descriptor.iter().all(|&v| v == 0.0));
}

#[test]
fn an_archive_takes_no_more_than_its_documented_bound() {
    let covisible: Vec<Covisible> = (0..9)
        .map(|i| Covisible {
            id: i,
            shared: 100 - i,
        })
        .collect();
    for (w, h) in [(160, 96), (640, 192), (1241, 376), (80, 48)] {
        let a = ArchivedKeyframe::from_keyframe(&keyframe(w, h, 7, None), covisible.clone());
        let bound = ArchivedKeyframe::max_bytes_for(w, h, 10);
        assert!(
            a.size_in_bytes() <= bound,
            "{w}x{h}: {} > {bound}",
            a.size_in_bytes()
        );
        // The thumbnail dominates: the bound is not loose by more than the covisibility slots.
        assert!(bound - a.size_in_bytes() <= 10 * std::mem::size_of::<Covisible>());
    }
    // 160x96: the module docs' figure, under 4 KB.
    assert!(ArchivedKeyframe::max_bytes_for(160, 96, 10) < 4096);
    // Covisibility is ordered most shared first.
    let a = ArchivedKeyframe::from_keyframe(
        &keyframe(16, 16, 8, None),
        vec![
            Covisible { id: 1, shared: 3 },
            Covisible { id: 2, shared: 9 },
        ],
    );
    assert_eq!(a.covisible[0].id, 2);
}
