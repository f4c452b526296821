//! Tests of the loop route: it comes back lap after lap, and its aliased variant has a place that
//! looks like another.

use super::trajectory::circuit;
use super::*;

fn route(route: SyntheticRoute, frames: usize, size: (u32, u32)) -> SyntheticStreet {
    SyntheticStreet::new(SyntheticConfig {
        width: size.0,
        height: size.1,
        frames,
        seed: 5,
        route,
        ..SyntheticConfig::default()
    })
    .expect("valid config")
}

#[test]
fn the_loop_comes_back_to_every_place_lap_after_lap() {
    let street = route(SyntheticRoute::Loop, 2000, (64, 40));
    let lap = circuit::lap_length_m();
    let last = street.road_state(1999).expect("frame").arc_length_m;
    assert!(
        last > 2.0 * lap,
        "2,000 frames drive {last:.0} m, not two laps of {lap:.0} m"
    );
    let centres: Vec<_> = (0..2000)
        .map(|i| street.t_wc(i).expect("pose").translation)
        .collect();
    let mut speed_differs = false;
    // Every frame of the second lap passes within half a frame step of a first-lap frame,
    // looking the same way.
    for i in 0..2000 {
        let s = street.road_state(i).expect("frame").arc_length_m;
        if !(lap + 1.0..2.0 * lap - 1.0).contains(&s) {
            continue;
        }
        let (j, d) = (0..i)
            .map(|j| (j, (centres[j] - centres[i]).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("earlier frames");
        assert!(
            d < 0.65,
            "frame {i} (s {s:.1} m) is {d:.2} m from frame {j}"
        );
        let (ri, rj) = (
            street.t_wc(i).expect("pose").rotation,
            street.t_wc(j).expect("pose").rotation,
        );
        let angle = (ri.inverse() * rj).log().norm().to_degrees();
        assert!(
            angle < 3.0,
            "frame {i} looks {angle:.1} deg away from frame {j}"
        );
        let (vi, vj) = (
            street.road_state(i).expect("frame").speed_mps,
            street.road_state(j).expect("frame").speed_mps,
        );
        speed_differs |= (vi - vj).abs() > 2.0;
    }
    assert!(speed_differs, "every place is passed at the same speed");
    // The camera stays on the road at its mount height: the circuit is bounded and closed.
    let span = centres.iter().fold(0.0f64, |m, c| m.max(c.xy().norm()));
    assert!(span < 400.0, "the loop reaches {span:.0} m from the start");
}

#[test]
fn the_loop_is_only_the_streets() {
    let bad = SyntheticConfig {
        scene: SyntheticScene::Highway,
        route: SyntheticRoute::Loop,
        ..SyntheticConfig::default()
    };
    let err = SyntheticStreet::new(bad).expect_err("the highway has one route");
    assert!(err.to_string().contains("synthetic.route"), "{err}");
}

/// Zero-mean normalised cross-correlation of the grey values at the pixels `keep` selects.
fn ncc(a: &[f64], b: &[f64], idx: &[usize]) -> f64 {
    let n = idx.len() as f64;
    let ma = idx.iter().map(|&i| a[i]).sum::<f64>() / n;
    let mb = idx.iter().map(|&i| b[i]).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for &i in idx {
        let (x, y) = (a[i] - ma, b[i] - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    sab / (saa * sbb).sqrt().max(1e-9)
}

/// The median over 8x8 patches above the horizon of the two views' correlation, on the patches
/// whose pixels are mostly solid in both (facades, walls, poles). Patches, because the sun
/// lights each surface of the two legs (facing opposite ways) with its own gain.
fn median_patch_ncc(a: &SyntheticFrame, b: &SyntheticFrame) -> f64 {
    let grey = |f: &SyntheticFrame| -> Vec<f64> {
        f.rgb
            .pixels()
            .map(|p| p.0.iter().map(|&v| f64::from(v)).sum::<f64>() / 3.0)
            .collect()
    };
    let (ga, gb) = (grey(a), grey(b));
    let (w, h) = (a.rgb.width() as usize, a.rgb.height() as usize);
    let mut scores = Vec::new();
    for py in (0..h / 2).step_by(8) {
        for px in (0..w).step_by(8) {
            let idx: Vec<usize> = (py..(py + 8).min(h / 2))
                .flat_map(|y| (px..(px + 8).min(w)).map(move |x| y * w + x))
                .filter(|&i| a.depth_m[i].is_finite() && b.depth_m[i].is_finite())
                .collect();
            if idx.len() >= 48 {
                scores.push(ncc(&ga, &gb, &idx));
            }
        }
    }
    assert!(scores.len() >= 8, "only {} solid patches", scores.len());
    scores.sort_by(f64::total_cmp);
    scores[scores.len() / 2]
}

#[test]
fn the_aliased_loop_has_a_place_that_looks_like_another() {
    // The same road coordinates on leg 0 and on leg 2 (geometrically identical legs, facing
    // opposite ways): the aliased variant builds the same street there, the plain loop another.
    let (w, h) = (96u32, 64u32);
    let views = |street: &SyntheticStreet| {
        [0usize, 2].map(|leg| {
            let s = circuit::leg_start_m(0, leg) + 40.0;
            let t_wc = street.drive.camera_t_wc(&street.scene.line, s);
            street.render_from(0, &t_wc).expect("render")
        })
    };
    let aliased = route(SyntheticRoute::LoopAliased, 10, (w, h));
    let plain = route(SyntheticRoute::Loop, 10, (w, h));
    let [a0, a2] = views(&aliased);
    let [p0, p2] = views(&plain);
    // Identical geometry: the depth maps agree.
    let same_depth = a0
        .depth_m
        .iter()
        .zip(&a2.depth_m)
        .filter(|(x, y)| (x.is_infinite() && y.is_infinite()) || (*x - *y).abs() < 1e-3)
        .count();
    assert!(
        same_depth as f64 > 0.999 * a0.depth_m.len() as f64,
        "{same_depth} of {} depths agree",
        a0.depth_m.len()
    );
    let alike = median_patch_ncc(&a0, &a2);
    let other = median_patch_ncc(&p0, &p2);
    assert!(alike > 0.9, "the aliased legs correlate only {alike:.2}");
    assert!(other < 0.5, "the plain loop's legs correlate {other:.2}");
}
