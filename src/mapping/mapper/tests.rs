//! The mapper end to end on the synthetic street: a keyframe that brings a dense source's
//! points at an arbitrary scale gets them into the map at the map's scale.

use nalgebra::Vector3;

use super::*;
use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::pointmap::DensePointmap;
use crate::render::cpu::CpuRasterizer;
use crate::rng::Pcg32;

const WIDTH: u32 = 160;
const HEIGHT: u32 = 96;

struct Street {
    street: SyntheticStreet,
    /// Median depth of frame 0, metres (one map unit).
    median: f64,
}

impl Street {
    fn new(frames: usize) -> Self {
        let street = SyntheticStreet::new(SyntheticConfig {
            width: WIDTH,
            height: HEIGHT,
            frames,
            ..SyntheticConfig::default()
        })
        .expect("street");
        let f = street.render(0).expect("render");
        let mut d: Vec<f32> = f
            .depth_m
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        d.sort_by(f32::total_cmp);
        let median = f64::from(d[d.len() / 2]);
        Self { street, median }
    }

    fn t_cw(&self, i: usize) -> Se3 {
        let t = self.street.t_cw(i).expect("pose");
        Se3::new(t.rotation, t.translation / self.median)
    }

    fn keyframe(&self, i: usize) -> NewKeyframe {
        let f = self.street.render(i).expect("render");
        NewKeyframe {
            frame_id: i as u64,
            timestamp: self.street.timestamp(i).expect("ts"),
            t_cw: self.t_cw(i),
            exposure: crate::exposure::Exposure::IDENTITY,
            image: ImageF32::from_rgb8(&f.rgb),
            intrinsics: self.street.intrinsics(),
            mask: None,
            observations: Vec::new(),
            dense: None,
        }
    }

    /// Starts `mapper` from keyframes 0 and 2 with frame 0's true depth on a 3-pixel grid (map
    /// units), coloured from its image.
    fn initialise(&self, mapper: &mut Mapper) -> MapperReport {
        let init: Vec<[f32; 3]> = self.points(0, 1.0, 3).into_iter().map(|(_, p)| p).collect();
        let image0 = self.keyframe(0).image;
        let k = self.street.intrinsics();
        let colors: Vec<[f32; 3]> = init
            .iter()
            .map(|p| {
                let u = k.fx * f64::from(p[0] / p[2]) + k.cx;
                let v = k.fy * f64::from(p[1] / p[2]) + k.cy;
                image0.bilinear_rgb(u, v).unwrap_or([0.5; 3])
            })
            .collect();
        let conf = vec![1.0; init.len()];
        mapper
            .initialise(self.keyframe(0), self.keyframe(2), &init, &colors, &conf)
            .unwrap()
    }

    /// Frame `i`'s ground-truth depth as camera points, `units_per_map_unit` source units per map
    /// unit, every `stride`-th pixel (for the initial map) or all of them.
    fn points(&self, i: usize, units_per_map_unit: f64, stride: usize) -> Vec<(usize, [f32; 3])> {
        let f = self.street.render(i).expect("render");
        let k = self.street.intrinsics();
        let (w, h) = (WIDTH as usize, HEIGHT as usize);
        let mut out = Vec::new();
        for y in (0..h).step_by(stride) {
            for x in (0..w).step_by(stride) {
                let d = f64::from(f.depth_m[y * w + x]);
                if !d.is_finite() {
                    continue;
                }
                let z = d / self.median * units_per_map_unit;
                let p = Vector3::new(
                    (x as f64 - k.cx) / k.fx * z,
                    (y as f64 - k.cy) / k.fy * z,
                    z,
                );
                out.push((y * w + x, [p.x as f32, p.y as f32, p.z as f32]));
            }
        }
        out
    }
}

fn config(scale: &SceneScale) -> MapperConfig {
    let mut c = MapperConfig::reference(scale);
    c.init_iterations = 10;
    // One BA iteration after the insertion: this test looks at where the insertion put the
    // points (a young map's first iterations move new Gaussians by several percent).
    c.ba.iterations_per_keyframe = 1;
    c.ba.initial_iterations = 5;
    c
}

/// Rendered opacity and depth (map units; `None` where the opacity is below 0.95) of `map` at
/// `t_cw`, per pixel.
fn rendered_depth(map: &GaussianMap, t_cw: &Se3, k: Intrinsics) -> Vec<(f32, Option<f64>)> {
    let mut r = CpuRasterizer::new();
    let out = r
        .render(
            map,
            &Camera::new(*t_cw, k),
            &crate::render::RenderOptions::default(),
        )
        .expect("render");
    out.opacity
        .data()
        .iter()
        .zip(out.depth.data())
        .map(|(&o, &d)| (o, (o >= 0.95).then(|| f64::from(d / o))))
        .collect()
}

#[test]
fn a_dense_keyframe_is_inserted_at_the_map_scale_whatever_the_sources_scale() {
    let s = Street::new(10);
    let scale = SceneScale::monocular();
    let mut mapper = Mapper::new(config(&scale), scale, Box::new(CpuRasterizer::new())).unwrap();
    let k = s.street.intrinsics();
    s.initialise(&mut mapper);
    let before = mapper.map().len();

    // Frame 4 from a dense source at 3.7 source units per map unit, 10 % of the pixels at a
    // wrong depth (x 0.5 .. 2) with a low confidence (0.05, as a network marks what it cannot
    // see: they weigh little in the fit and are below the insertion's 0.1).
    let source_units = 3.7;
    let mut rng = Pcg32::new(9);
    let n = (WIDTH * HEIGHT) as usize;
    let mut points_a = vec![[f32::NAN; 3]; n];
    let mut confidence = vec![0.0; n];
    let mut is_wrong = vec![false; n];
    for (i, p) in s.points(4, source_units, 1) {
        let wrong = rng.below(10) == 0;
        is_wrong[i] = wrong;
        let f = if wrong {
            0.5 + 1.5 * f64::from(rng.below(1000)) / 1000.0
        } else {
            1.0
        } as f32;
        points_a[i] = [p[0] * f, p[1] * f, p[2] * f];
        confidence[i] = if wrong { 0.05 } else { 0.9 };
    }
    let mut kf = s.keyframe(4);
    kf.dense = Some(DenseCandidates {
        points: DensePointmap {
            width: WIDTH as usize,
            height: HEIGHT as usize,
            points_a,
            confidence,
        },
        intrinsics: k,
    });
    let covered_before = rendered_depth(mapper.map(), &s.t_cw(4), k);
    // An independent estimate of the scale the map implies: the plain median of rendered /
    // source depth over the opaque pixels whose source depth the test knows to be right (the
    // mapper fits a weighted IRLS to all of them on its own render).
    let source_depth: Vec<(usize, f64)> = s
        .points(4, source_units, 1)
        .into_iter()
        .map(|(i, p)| (i, f64::from(p[2])))
        .collect();
    let mut ratios: Vec<f64> = source_depth
        .iter()
        .filter(|&&(i, _)| !is_wrong[i])
        .filter_map(|&(i, z)| covered_before[i].1.map(|d| d / z))
        .collect();
    ratios.sort_by(f64::total_cmp);
    eprintln!(
        "map / source depth ratios over {} pixels: q25 {:.4} q50 {:.4} q75 {:.4}",
        ratios.len(),
        ratios[ratios.len() / 4],
        ratios[ratios.len() / 2],
        ratios[3 * ratios.len() / 4]
    );
    let map_implied = ratios[ratios.len() / 2];
    let report = mapper.add_keyframe(kf).unwrap();
    let est = report.dense_scale.expect("a dense fit");
    let truth = 1.0 / source_units;
    eprintln!(
        "dense fit {:.5} ({:?}, spread {:.4}, support {}, inliers {}); the map implies {:.5} \
         (plain median), the truth is {truth:.5}; inserted {} ({} dense), map {before} -> {}",
        est.scale,
        est.verdict,
        est.spread,
        est.support,
        est.inliers,
        map_implied,
        report.inserted,
        report.dense_inserted,
        report.gaussians
    );
    assert_eq!(est.verdict, crate::mapping::scale::ScaleVerdict::Ok);
    // Scale belongs to the map: the fit follows the map's depth, and this young two-view map
    // (10 iterations) renders frame 4 short of the truth and unevenly (measured: rendered / true
    // depth ratios q25 0.70, q50 0.89, q75 0.98 over the pixels the fit may use; fit 0.2402
    // against the map's 0.2411 and the truth's 0.2703), so the fit is held to the map's implied
    // scale tightly and to the truth only loosely.
    assert!(
        (est.scale / map_implied - 1.0).abs() < 0.02,
        "{} vs the map's {map_implied}",
        est.scale
    );
    assert!(
        (est.scale / truth - 1.0).abs() < 0.15,
        "{} vs the truth {truth}",
        est.scale
    );
    assert!(report.dense_inserted > 100, "{}", report.dense_inserted);
    // The new Gaussians sit at the fitted scale times the source's depth: each one's depth in
    // frame 4 against the source depth at the pixel it projects to (the 10 % wrong-depth pixels
    // aside). Voxel cells (6 pixels' footprint, ~6 % of the depth here) quantise the positions,
    // so the same comparison is made with the true scale too: the geometry must follow the
    // map's scale, not the truth the map misses.
    let t4 = s.t_cw(4);
    let relative_errors = |scale: f64| {
        let mut rel: Vec<f64> = mapper.map().means[before..]
            .iter()
            .filter_map(|m| {
                let p = t4.transform_point(&Vector3::new(
                    f64::from(m[0]),
                    f64::from(m[1]),
                    f64::from(m[2]),
                ));
                let u = k.project(&p)?;
                let (x, y) = (u.x.round() as usize, u.y.round() as usize);
                let i = y * WIDTH as usize + x;
                let z = source_depth.iter().find(|(j, _)| *j == i)?.1;
                (!is_wrong[i]).then(|| (p.z / (z * scale) - 1.0).abs())
            })
            .collect();
        rel.sort_by(f64::total_cmp);
        rel
    };
    let rel = relative_errors(est.scale);
    let rel_truth = relative_errors(truth);
    assert!(rel.len() > 100, "{} new Gaussians in view", rel.len());
    let (med, med_truth) = (rel[rel.len() / 2], rel_truth[rel_truth.len() / 2]);
    eprintln!(
        "{} new Gaussians: median relative depth error {med:.4} against the fitted scale, \
         {med_truth:.4} against the true one",
        rel.len()
    );
    assert!(med < 0.08, "median relative depth error {med}");
    assert!(med < med_truth, "{med} vs {med_truth}");
}

#[test]
fn keyframe_sky_masks_mark_the_sky_and_not_the_street() {
    let s = Street::new(6);
    let scale = SceneScale::monocular();
    let mut c = config(&scale);
    c.sky_mask = Some(crate::mapping::sky::SkyConfig::default());
    let mut mapper = Mapper::new(c, scale, Box::new(CpuRasterizer::new())).unwrap();
    let report = s.initialise(&mut mapper);
    assert!(report.sky_pixels.is_some_and(|n| n > 0), "{report:?}");
    let report = mapper.add_keyframe(s.keyframe(4)).unwrap();
    assert!(report.sky_pixels.is_some_and(|n| n > 0), "{report:?}");
    for kf in mapper.store().iter() {
        let truth = s.street.render(kf.frame_id() as usize).unwrap().sky_mask();
        let mask = kf.sky().expect("a sky mask");
        let (mut tp, mut fp, mut sky) = (0usize, 0usize, 0usize);
        for (&t, &m) in truth.iter().zip(mask.data()) {
            sky += usize::from(t);
            match (t, m > 0.5) {
                (true, true) => tp += 1,
                (false, true) => fp += 1,
                _ => {}
            }
        }
        let precision = tp as f64 / (tp + fp).max(1) as f64;
        let recall = tp as f64 / sky.max(1) as f64;
        eprintln!(
            "keyframe {} (frame {}): sky mask precision {precision:.3}, recall {recall:.3} \
             ({sky} sky pixels)",
            kf.id(),
            kf.frame_id()
        );
        // Precision is what matters (the sky term drives the map's opacity down where the mask
        // says sky). Recall is low because the mask is made after the keyframe's BA, whose
        // splats have grown into the sky above the buildings (measured: precision 1.000, recall
        // 0.16-0.26; made before the BA, 0.46-0.51, but the pipeline then tracked worse: README).
        assert!(precision > 0.95, "precision {precision}");
        assert!(recall > 0.1, "recall {recall}");
    }
    // The background starts at the sky's colour, not black.
    assert!(
        mapper.background().iter().all(|&c| c > 0.3),
        "{:?}",
        mapper.background()
    );
}

/// The road-plane setup the system derives for a level camera.
fn road_setup() -> RoadPlaneSetup {
    RoadPlaneSetup {
        fit: RoadPlaneConfig::default(),
        up_c: [0.0, -1.0, 0.0],
    }
}

#[test]
fn every_keyframe_reports_its_road_plane_when_asked_and_none_otherwise() {
    let s = Street::new(6);
    let scale = SceneScale::monocular();
    let mut c = config(&scale);
    let mut off = Mapper::new(c.clone(), scale, Box::new(CpuRasterizer::new())).unwrap();
    assert!(s.initialise(&mut off).road_planes.is_empty());
    c.road_plane = Some(road_setup());
    let mut on = Mapper::new(c, scale, Box::new(CpuRasterizer::new())).unwrap();
    let init = s.initialise(&mut on).road_planes;
    let next = on.add_keyframe(s.keyframe(4)).unwrap().road_planes;
    let frames: Vec<u64> = init.iter().chain(&next).map(|(f, _)| *f).collect();
    assert_eq!(frames, vec![0, 2, 4]);
    // These keyframes bring no tracks, so there are no map points to fit: a refusal with its
    // reason, never a guess.
    for (f, outcome) in init.iter().chain(&next) {
        assert!(
            matches!(outcome, Err(RoadPlaneRefusal::TooFewCandidates { .. })),
            "frame {f}: {outcome:?}"
        );
    }
}

#[test]
fn a_mapper_moved_into_a_new_gauge_maps_the_next_keyframe_as_before_scaled() {
    let s = Street::new(6);
    let scale = SceneScale::monocular();
    // Twenty BA iterations after the change: Adam's moments and the position schedule matter.
    let config = |scale: &SceneScale| {
        let mut c = config(scale);
        c.ba.iterations_per_keyframe = 20;
        c
    };
    let make = || {
        let mut m = Mapper::new(config(&scale), scale, Box::new(CpuRasterizer::new())).unwrap();
        s.initialise(&mut m);
        m
    };
    let (mut a, mut b) = (make(), make());
    // A factor that is not a power of two and a pivot away from the origin: nothing exact.
    let gauge =
        crate::geometry::gauge::GaugeChange::new(3.7, Vector3::new(0.3, -0.1, 0.8)).unwrap();
    let scaled = scale.rescaled(3.7).unwrap();
    b.change_gauge(&gauge, config(&scaled), scaled).unwrap();
    a.add_keyframe(s.keyframe(4)).unwrap();
    let mut kf = s.keyframe(4);
    kf.t_cw = gauge.t_cw(&kf.t_cw);
    b.add_keyframe(kf).unwrap();
    assert_eq!(a.map().len(), b.map().len());
    let mut worst_mean = 0.0f64;
    for (ma, mb) in a.map().means.iter().zip(&b.map().means) {
        let expect = gauge.point_f32(ma);
        let d = (0..3)
            .map(|k| f64::from(expect[k] - mb[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        worst_mean = worst_mean.max(d / 3.7);
    }
    let mut worst_log_scale = 0.0f32;
    for (sa, sb) in a.map().log_scales.iter().zip(&b.map().log_scales) {
        for k in 0..3 {
            worst_log_scale = worst_log_scale.max((sa[k] + 3.7f32.ln() - sb[k]).abs());
        }
    }
    let mut worst_pose = 0.0f64;
    for (ka, kb) in a.keyframes().iter().zip(b.keyframes()) {
        let expect = gauge.t_cw(&ka.t_cw);
        worst_pose = worst_pose.max((expect.translation - kb.t_cw.translation).norm() / 3.7);
    }
    eprintln!(
        "after one keyframe: means {worst_mean:.2e}, log-scales {worst_log_scale:.2e}, \
         poses {worst_pose:.2e} (old units; the scene is ~1 deep)"
    );
    // A length the change forgot (a threshold, a learning rate, a moment) shows at the
    // percent level; float rounding through the BA stays far below it.
    assert!(worst_mean < 1e-3, "means differ by {worst_mean}");
    assert!(
        worst_log_scale < 1e-3,
        "log-scales differ by {worst_log_scale}"
    );
    assert!(worst_pose < 1e-4, "poses differ by {worst_pose}");
}
