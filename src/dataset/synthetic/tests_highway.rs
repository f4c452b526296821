//! Tests of the highway: its drive's guarantees (speed band, bend, grade), determinism, the
//! street left as it was, the sky fraction, the traffic in the ground-truth depth, and the road
//! surface where the depth says it is.

use std::sync::OnceLock;

use nalgebra::{Vector2, Vector3};

use super::test_frames::RenderedFrames;
use super::traffic::Kind;
use super::*;
use crate::dataset::Sequence;

/// Resolution of the cheap tests.
const SMALL: (u32, u32) = (160, 96);
/// Resolution of the image tests (the end-to-end CI resolution).
const FULL: (u32, u32) = (320, 192);
/// Frames of the shared 40-frame highway that the image tests render.
const RENDERED: [usize; 4] = [0, 12, 20, 39];

fn highway_at(size: (u32, u32), frames: usize, seed: u64) -> SyntheticStreet {
    SyntheticStreet::new(SyntheticConfig {
        width: size.0,
        height: size.1,
        frames,
        seed,
        scene: SyntheticScene::Highway,
        ..SyntheticConfig::default()
    })
    .expect("valid config")
}

/// The shared 40-frame highway at [`FULL`] (what `opengs run synthetic --scene highway`
/// reads) and its rendered frames, each rendered once.
fn shared() -> &'static RenderedFrames {
    static S: OnceLock<RenderedFrames> = OnceLock::new();
    S.get_or_init(|| RenderedFrames::new(highway_at(FULL, 40, 0), &RENDERED))
}

fn frame(i: usize) -> &'static SyntheticFrame {
    shared().frame(i)
}

fn dynamic_mask(hw: &SyntheticStreet, i: usize) -> Vec<bool> {
    render::dynamic_mask(
        &hw.frame_scene(i),
        &hw.intrinsics(),
        &hw.t_wc(i).expect("pose"),
    )
}

/// Road coordinates (s, l, h) of a world point near arc length `s_guess` (Newton on the
/// tangential offset).
fn road_coords(hw: &SyntheticStreet, x: &Vector3<f64>, s_guess: f64) -> (f64, f64, f64) {
    let line = &hw.scene.line;
    let mut s = s_guess;
    for _ in 0..20 {
        let f = line.frame(s);
        s += (x - f.p).dot(&f.t);
    }
    let f = line.frame(s);
    (s, (x - f.p).dot(&f.n), (x - f.p).dot(&f.u))
}

#[test]
fn highway_drive_keeps_its_speed_band_bends_and_climbs() {
    let hw = highway_at(SMALL, 200, 0);
    let dt = 1.0 / hw.config().frame_rate_hz;
    let poses: Vec<Se3> = (0..hw.len()).map(|i| hw.t_wc(i).expect("pose")).collect();
    let centre = |t: &Se3| t.translation;
    // Speed from the poses (chord per frame) and from the profile: inside 20 .. 30 m/s.
    let speeds: Vec<f64> = poses
        .windows(2)
        .map(|w| (centre(&w[1]) - centre(&w[0])).norm() / dt)
        .collect();
    for (i, v) in speeds.iter().enumerate() {
        assert!((20.0..30.0).contains(v), "frame {i}: {v:.2} m/s");
        let r = hw.road_state(i).expect("state").speed_mps;
        assert!((20.0..30.0).contains(&r), "frame {i}: profile {r:.2} m/s");
    }
    let (vmin, vmax) = speeds
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(vmax / vmin > 1.2, "speed {vmin:.1} .. {vmax:.1} m/s");
    let accel = speeds.windows(2).filter(|w| w[1] > w[0] * 1.003).count();
    let brake = speeds.windows(2).filter(|w| w[1] < w[0] / 1.003).count();
    assert!(
        accel > 20 && brake > 20,
        "accel {accel}, brake {brake} steps"
    );
    // Bend: radius 150 .. 400 m somewhere in the first 40 frames, never tighter than 150 m.
    let kappa: Vec<f64> = (0..hw.len())
        .map(|i| hw.road_state(i).expect("state").curvature_per_m)
        .collect();
    assert!(kappa.iter().all(|k| k.abs() <= 1.0 / 150.0), "too tight");
    let bent = kappa[..40]
        .iter()
        .filter(|k| (1.0 / 400.0..=1.0 / 150.0).contains(&k.abs()))
        .count();
    assert!(
        bent >= 5,
        "{bent} of frames 0..40 in a 150-400 m radius bend"
    );
    let fwd = |t: &Se3| t.rotation.matrix().column(2).into_owned();
    let heading = |t: &Se3| fwd(t).y.atan2(fwd(t).x).to_degrees();
    let turn_40 = heading(&poses[39]) - heading(&poses[0]);
    assert!(turn_40 > 5.0, "frames 0..40 turn {turn_40:.1} deg");
    // Grade: the camera pitches and climbs gently.
    let pitch = |t: &Se3| fwd(t).z.asin().to_degrees();
    let pitch_40 = pitch(&poses[39]) - pitch(&poses[0]);
    assert!(
        (0.5..2.0).contains(&pitch_40),
        "frames 0..40 pitch {pitch_40:.2} deg"
    );
    let rise = centre(&poses[199]).z - centre(&poses[0]).z;
    assert!(rise > 3.0, "rise over 200 frames {rise:.2} m");
    // The camera is 1.5 m above the road, on the middle lane's centre.
    assert_eq!(Sequence::camera_height_m(&hw), Some(1.5));
    for (i, p) in poses.iter().enumerate() {
        let s = hw.road_state(i).expect("state").arc_length_m;
        let f = hw.scene.line.frame(s);
        let d = centre(p) - f.p;
        assert!((d.dot(&f.u) - 1.5).abs() < 1e-9 && d.dot(&f.n).abs() < 1e-9);
    }
    // A constant-velocity model is off by a centimetre or more per frame on average (the
    // acceleration peaks near 3.8 m/s^2).
    let cv_err: f64 = (1..199)
        .map(|i| {
            let pred = poses[i] * (poses[i - 1].inverse() * poses[i]);
            (centre(&pred) - centre(&poses[i + 1])).norm()
        })
        .sum::<f64>()
        / 198.0;
    assert!(cv_err > 0.01, "constant-velocity error {cv_err:.4} m");
    eprintln!(
        "highway: speed {vmin:.1}..{vmax:.1} m/s, frames 0..40 turn {turn_40:.1} deg and pitch \
         {pitch_40:.2} deg, rise {rise:.2} m over 200 frames, CV error {cv_err:.3} m"
    );
}

#[test]
fn highway_is_deterministic_and_seeded() {
    let a = highway_at(SMALL, 8, 7).render(6).expect("render");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let b = pool.install(|| highway_at(SMALL, 8, 7).render(6).expect("render"));
    assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
    let bits = |f: &SyntheticFrame| f.depth_m.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b));
    let c = highway_at(SMALL, 8, 8).render(6).expect("render");
    let differing = a
        .rgb
        .as_raw()
        .iter()
        .zip(c.rgb.as_raw())
        .filter(|(x, y)| x != y)
        .count();
    assert!(
        differing > a.rgb.as_raw().len() / 10,
        "another seed changes the highway"
    );
    assert_eq!(
        highway_at(SMALL, 8, 7).t_cw(5).expect("pose"),
        highway_at(SMALL, 8, 8).t_cw(5).expect("pose")
    );
}

#[test]
fn the_street_stays_the_default_and_unchanged() {
    assert_eq!(SyntheticConfig::default().scene, SyntheticScene::Street);
    let config = SyntheticConfig {
        width: SMALL.0,
        height: SMALL.1,
        frames: 6,
        ..SyntheticConfig::default()
    };
    let street = SyntheticStreet::new(config.clone()).expect("street");
    let highway = SyntheticStreet::new(SyntheticConfig {
        scene: SyntheticScene::Highway,
        ..config
    })
    .expect("highway");
    assert!(street.description().contains("street"));
    assert!(highway.description().contains("highway"));
    // The street keeps its drive (5.3 .. 11.7 m/s, camera in the right-hand lane) and no
    // traffic; the highway differs in both.
    assert!(street.scene.traffic.is_empty() && !highway.scene.traffic.is_empty());
    let v = street.road_state(5).expect("state").speed_mps;
    assert!((5.0..12.0).contains(&v), "street speed {v}");
    assert_ne!(
        street.t_wc(5).expect("pose"),
        highway.t_wc(5).expect("pose")
    );
    let f = street.scene.line.frame(0.0);
    let d = street.t_wc(0).expect("pose").translation - f.p;
    assert!((d.dot(&f.n) + 1.75).abs() < 1e-12, "street camera lane");
}

#[test]
fn highway_sky_fraction_is_about_a_third() {
    let hw = shared().seq();
    let k = hw.intrinsics();
    let (w, h) = FULL;
    for i in RENDERED {
        let f = frame(i);
        let t_wc = hw.t_wc(i).expect("pose");
        let mut sky = 0usize;
        for y in 0..h {
            for x in 0..w {
                let d = f.depth_at(x, y).expect("in image");
                assert!(d.is_infinite() || d > 0.0, "depth {d} at ({x}, {y})");
                if d.is_infinite() {
                    sky += 1;
                    // Below the horizon every ray meets the terrain plane.
                    let dir = t_wc
                        .rotation
                        .act(&k.unproject(&Vector2::new(f64::from(x), f64::from(y)), 1.0));
                    assert!(
                        dir.z >= 0.0,
                        "frame {i}: sky below the horizon at ({x}, {y})"
                    );
                }
            }
        }
        let frac = sky as f64 / f64::from(w * h);
        assert!(
            (0.25..=0.45).contains(&frac),
            "frame {i}: sky fraction {frac:.3}"
        );
        let lum: Vec<f64> = f.rgb.pixels().map(|p| f64::from(p[1])).collect();
        let mean = lum.iter().sum::<f64>() / lum.len() as f64;
        let sd = (lum.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / lum.len() as f64).sqrt();
        eprintln!("highway frame {i}: sky fraction {frac:.3}, luminance sd {sd:.1}");
    }
}

#[test]
fn traffic_is_in_the_depth_where_its_pose_says() {
    let hw = shared().seq();
    let k = hw.intrinsics();
    let n = f64::from(FULL.0 * FULL.1);
    let mut seen = Vec::new();
    for i in RENDERED {
        let count = dynamic_mask(hw, i).iter().filter(|&&d| d).count();
        seen.push((i, count as f64 / n));
    }
    eprintln!("highway: fraction of pixels on moving vehicles {seen:?}");
    assert!(
        seen.iter().all(|&(_, f)| f > 0.005),
        "a vehicle in every tested frame: {seen:?}"
    );
    // The first truck's rear face, posed at the frame's time, is where the depth puts it; it
    // moves between frames (slower than the camera, which passes it by frame 39).
    let truck = hw
        .scene
        .traffic
        .iter()
        .find(|v| v.kind == Kind::Truck)
        .expect("a truck");
    let mut gaps = Vec::new();
    for i in [0usize, 12] {
        let t_s = i as f64 / hw.config().frame_rate_hz;
        let s = truck.arc_m(&hw.drive, t_s);
        let f = hw.scene.line.frame(s);
        let rear = f.point(truck.lane_m(), 2.5) - f.t * (0.5 * truck.length_m());
        let p_cam = hw.t_cw(i).expect("pose").transform_point(&rear);
        let uv = k.project(&p_cam).expect("in front");
        let d = f64::from(
            frame(i)
                .depth_at(uv.x.round() as u32, uv.y.round() as u32)
                .expect("in image"),
        );
        assert!(
            (d - p_cam.z).abs() < 0.05,
            "frame {i}: truck rear at {:.3} m, depth {d:.3} m",
            p_cam.z
        );
        gaps.push(s - hw.road_state(i).expect("state").arc_length_m);
    }
    assert!(
        gaps[1] < gaps[0] - 5.0,
        "the camera gains on the truck: {gaps:?}"
    );
    let last = hw.road_state(39).expect("state").arc_length_m;
    assert!(
        truck.arc_m(&hw.drive, 3.9) < last,
        "the camera has passed the truck by frame 39"
    );
}

#[test]
fn road_depth_lies_on_the_road_surface() {
    let hw = shared().seq();
    let k = hw.intrinsics();
    let (w, h) = FULL;
    // Closed form on the flat start (no grade before s = 30 m; the bend only moves the road
    // sideways): the centre column sees the middle lane at z = h fy / (v - cy).
    let f = frame(0);
    for v in (k.cy.ceil() as u32 + 11)..h {
        let expected = 1.5 * k.fy / (f64::from(v) - k.cy);
        let d = f64::from(f.depth_at(w / 2, v).expect("pixel"));
        assert!(
            (d - expected).abs() < 1e-4 * expected,
            "row {v}: {d} vs {expected}"
        );
    }
    // In the bend and on the grade: back-projected road pixels lie on the road surface.
    for i in [20usize, 39] {
        let f = frame(i);
        let t_wc = hw.t_wc(i).expect("pose");
        let s_cam = hw.road_state(i).expect("state").arc_length_m;
        for v in (k.cy.ceil() as u32 + 25)..h {
            for x in [w / 2 - 20, w / 2, w / 2 + 20] {
                let z = f64::from(f.depth_at(x, v).expect("pixel"));
                let p = t_wc
                    .transform_point(&k.unproject(&Vector2::new(f64::from(x), f64::from(v)), z));
                let (s, l, height) = road_coords(hw, &p, s_cam);
                assert!(
                    height.abs() < 3e-3 && l.abs() < 1.75 && s > s_cam,
                    "frame {i} ({x}, {v}): road coordinates ({s:.2}, {l:.3}, {height:.4})"
                );
            }
        }
    }
}
