//! The results directory of a run: trajectories (TUM and KITTI, all frames and keyframes), the
//! map, evaluation renders beside the input, `metrics.json`, the per-frame diagnostics
//! `frames.csv` ([`opengs_slam::experiment::frames_csv`]), and `report.md` with PNG plots
//! (trajectory against ground truth from above, in the plane [`PlotPlane`] picks; ATE over time;
//! each step's estimated over true length with the PnP support per frame; map size over time;
//! each frame's time per stage as stacked bars).

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Vector3;
use opengs_slam::dataset::Sequence;
use opengs_slam::eval::{AlignMode, AteOptions, Trajectory, ate, write_kitti, write_tum};
use opengs_slam::experiment::{FrameStep, RunMetrics, RunOutcome, frame_steps, frames_csv};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::system::Stage;
use plotters::prelude::*;

use crate::plot_plane::PlotPlane;

type Res = Result<(), Box<dyn std::error::Error>>;

/// Writes everything (module docs) into `out`.
pub fn write_all(out: &Path, seq: &dyn Sequence, run: &RunOutcome, m: &RunMetrics) -> Res {
    std::fs::create_dir_all(out.join("renders"))
        .map_err(|e| format!("creating {}: {e}", out.display()))?;
    let fonts = fonts_available();
    write_trajectories(out, run)?;
    opengs_slam::gaussians::save_ply(&run.map, &out.join("map.ply"))?;
    std::fs::write(out.join("config.toml"), run.config.to_toml_string()?)?;
    std::fs::write(out.join("metrics.json"), serde_json::to_string_pretty(m)?)?;
    std::fs::write(out.join("frames.csv"), frames_csv(run))?;
    for r in &run.renders {
        side_by_side(&r.observed, &r.rendered)
            .save(out.join(format!("renders/frame_{:06}.png", r.index)))?;
    }
    for (r, name) in [(&run.test.worst, "worst"), (&run.test.best, "best")] {
        if let Some(r) = r {
            side_by_side(&r.observed, &r.rendered)
                .save(out.join(format!("renders/test_{name}_frame_{:06}.png", r.index)))?;
        }
    }
    let mut plots = Vec::new();
    if let Some(aligned) = aligned_positions(run) {
        plot_top_view(&out.join("trajectory_top.png"), &aligned, fonts)?;
        plots.push((
            "Trajectory from above (Sim(3)-aligned)",
            "trajectory_top.png",
        ));
        plot_series(
            &out.join("ate_over_time.png"),
            "translation error after Sim(3) alignment",
            &aligned.errors,
            fonts,
        )?;
        plots.push(("ATE over time", "ate_over_time.png"));
    }
    let steps = frame_steps(run);
    let has_ratio = steps.iter().any(|s| s.step_ratio.is_some());
    plot_tracking(&out.join("tracking_steps.png"), run, &steps, fonts)?;
    plots.push((
        if has_ratio {
            "Step length (estimated over true) and PnP support per frame"
        } else {
            "PnP support per frame"
        },
        "tracking_steps.png",
    ));
    let sizes: Vec<(f64, f64)> = run
        .frames
        .iter()
        .map(|f| (f.index as f64, f.gaussians as f64))
        .collect();
    plot_series(&out.join("map_size.png"), "Gaussians", &sizes, fonts)?;
    plots.push(("Map size over time", "map_size.png"));
    plot_stages(&out.join("stage_times.png"), run, fonts)?;
    plots.push(("Time per stage over the run", "stage_times.png"));
    std::fs::write(out.join("report.md"), report_md(seq, run, m, &plots))?;
    Ok(())
}

fn write_trajectories(out: &Path, run: &RunOutcome) -> Res {
    let ts: Vec<_> = run.frames.iter().map(|f| f.result.timestamp).collect();
    let wc: Vec<_> = run.frames.iter().map(|f| f.result.t_wc).collect();
    let idx: Vec<usize> = run.frames.iter().map(|f| f.source_index).collect();
    let all = Trajectory::from_t_wc(ts, wc)?.with_frame_indices(idx)?;
    write_tum(&out.join("trajectory_tum.txt"), &all)?;
    write_kitti(&out.join("trajectory_kitti.txt"), &all)?;
    let kf: Vec<_> = run.frames.iter().filter(|f| f.result.is_keyframe).collect();
    if !kf.is_empty() {
        let t = Trajectory::from_t_wc(
            kf.iter().map(|f| f.result.timestamp).collect(),
            kf.iter().map(|f| f.result.t_wc).collect(),
        )?
        .with_frame_indices(kf.iter().map(|f| f.source_index).collect())?;
        write_tum(&out.join("keyframes_tum.txt"), &t)?;
        write_kitti(&out.join("keyframes_kitti.txt"), &t)?;
    }
    Ok(())
}

struct Aligned {
    gt: Vec<Vector3<f64>>,
    /// World direction of each ground-truth camera's image y axis (down in the image).
    gt_down: Vec<Vector3<f64>>,
    est: Vec<Vector3<f64>>,
    errors: Vec<(f64, f64)>,
}

fn aligned_positions(run: &RunOutcome) -> Option<Aligned> {
    let with_gt: Vec<_> = run
        .frames
        .iter()
        .filter_map(|f| f.ground_truth_t_cw.map(|g| (f, g.inverse())))
        .collect();
    if with_gt.len() < 3 {
        return None;
    }
    let ts: Vec<_> = with_gt.iter().map(|(f, _)| f.result.timestamp).collect();
    let gt = Trajectory::from_t_wc(ts.clone(), with_gt.iter().map(|(_, g)| *g).collect()).ok()?;
    let est =
        Trajectory::from_t_wc(ts, with_gt.iter().map(|(f, _)| f.result.t_wc).collect()).ok()?;
    let r = ate(
        &gt,
        &est,
        &AteOptions {
            align: AlignMode::Sim3,
            ..Default::default()
        },
    )
    .ok()?;
    let gt_p: Vec<_> = r
        .pairs
        .iter()
        .map(|p| gt.t_wc()[p.gt].translation)
        .collect();
    let gt_down: Vec<_> = r
        .pairs
        .iter()
        .map(|p| gt.t_wc()[p.gt].rotation.act(&Vector3::y()))
        .collect();
    let est_p: Vec<_> = r
        .pairs
        .iter()
        .map(|p| r.alignment.transform_point(&est.t_wc()[p.est].translation))
        .collect();
    let errors = r
        .pairs
        .iter()
        .zip(&r.errors)
        .map(|(p, &e)| (with_gt[p.est].0.index as f64, e))
        .collect();
    Some(Aligned {
        gt: gt_p,
        gt_down,
        est: est_p,
        errors,
    })
}

/// Whether plot labels can be drawn (the font is registered once per process).
pub fn fonts_available() -> bool {
    static FONTS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONTS.get_or_init(register_font)
}

/// Registers DejaVu Sans for plot labels (plotters' `ab_glyph` backend needs a font at run
/// time); `OPENGS_FONT` overrides the path. Returns whether text can be drawn.
fn register_font() -> bool {
    let candidates = [
        std::env::var("OPENGS_FONT").unwrap_or_default(),
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf".into(),
        "/usr/share/fonts/TTF/DejaVuSans.ttf".into(),
        "/usr/share/fonts/dejavu/DejaVuSans.ttf".into(),
    ];
    for path in candidates.iter().filter(|p| !p.is_empty()) {
        if let Ok(bytes) = std::fs::read(path) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return true;
            }
        }
    }
    tracing::warn!("no DejaVu Sans font found (set OPENGS_FONT): plots are drawn without labels");
    false
}

fn plot_top_view(path: &Path, a: &Aligned, fonts: bool) -> Res {
    let plane = PlotPlane::fit(&a.gt, &a.gt_down).ok_or("no ground-truth positions to plot")?;
    let root = BitMapBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let gt: Vec<(f64, f64)> = a.gt.iter().map(|p| plane.project(p)).collect();
    let est: Vec<(f64, f64)> = a.est.iter().map(|p| plane.project(p)).collect();
    let all: Vec<(f64, f64)> = gt.iter().chain(&est).copied().collect();
    let (mut x0, mut x1, mut z0, mut z1) = bounds(&all);
    let span = (x1 - x0).max(z1 - z0).max(1e-6) * 0.55;
    let (cx, cz) = ((x0 + x1) / 2.0, (z0 + z1) / 2.0);
    (x0, x1, z0, z1) = (cx - span, cx + span, cz - span, cz + span);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if fonts {
        builder
            .caption(plane.caption(), ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(60);
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, z0..z1)?;
    if fonts {
        chart
            .configure_mesh()
            .x_desc(plane.axis_label(0))
            .y_desc(plane.axis_label(1))
            .draw()?;
    }
    let gt_line = LineSeries::new(gt, BLACK.stroke_width(2));
    let est_line = LineSeries::new(est, RED.stroke_width(2));
    if fonts {
        chart
            .draw_series(gt_line)?
            .label("ground truth")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        chart
            .draw_series(est_line)?
            .label("estimate (Sim(3)-aligned)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    } else {
        chart.draw_series(gt_line)?;
        chart.draw_series(est_line)?;
    }
    root.present()?;
    Ok(())
}

fn plot_series(path: &Path, what: &str, points: &[(f64, f64)], fonts: bool) -> Res {
    let root = BitMapBackend::new(path, (900, 400)).into_drawing_area();
    root.fill(&WHITE)?;
    let (x0, x1, y0, y1) = bounds(points);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if fonts {
        builder
            .caption(what, ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(70);
    }
    let mut chart =
        builder.build_cartesian_2d(x0..x1.max(x0 + 1.0), 0f64.min(y0)..(y1 * 1.1).max(1e-9))?;
    if fonts {
        chart.configure_mesh().x_desc("frame").draw()?;
    }
    chart.draw_series(LineSeries::new(
        points.iter().copied(),
        BLUE.stroke_width(2),
    ))?;
    root.present()?;
    Ok(())
}

/// The band a step's estimated over true length should stay in (within 15 %).
const STEP_RATIO_BAND: (f64, f64) = (0.85, 1.15);

/// The per-frame tracking plot: above, when the run has ground truth, each step's estimated
/// over true length (Sim(3)-scaled, `frames.csv` `step_ratio`) with the 0.85-1.15 band; below,
/// the PnP inliers (left axis) and their image coverage (right axis). Keyframes are grey
/// vertical lines in both.
fn plot_tracking(path: &Path, run: &RunOutcome, steps: &[FrameStep], fonts: bool) -> Res {
    let ratios: Vec<(f64, f64)> = run
        .frames
        .iter()
        .zip(steps)
        .filter_map(|(f, s)| s.step_ratio.map(|r| (f.index as f64, r)))
        .collect();
    let height = if ratios.is_empty() { 300 } else { 650 };
    let root = BitMapBackend::new(path, (900, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = run.frames.len().max(1) as f64;
    let keyframes: Vec<f64> = run
        .frames
        .iter()
        .filter(|f| f.result.is_keyframe)
        .map(|f| f.index as f64)
        .collect();
    let keyframe_style = RGBColor(148, 103, 189).mix(0.7).stroke_width(2);
    let frame_label = |x: &f64| format!("{x:.0}");
    let inlier_area = if ratios.is_empty() {
        root
    } else {
        let (upper, lower) = root.split_vertically(400);
        // Off-scale ratios are drawn at the top edge.
        let top = ratios.iter().map(|p| p.1).fold(1.5f64, f64::max).min(3.0) * 1.05;
        let mut builder = ChartBuilder::on(&upper);
        builder.margin(20);
        if fonts {
            builder
                .caption(
                    "step length, estimated (Sim(3)-scaled) / true; band 0.85-1.15; purple: \
                     keyframes",
                    ("sans-serif", 20),
                )
                .x_label_area_size(30)
                .y_label_area_size(70)
                // As wide as the panel below (its coverage axis), so that frames line up.
                .right_y_label_area_size(50);
        }
        let mut chart = builder.build_cartesian_2d(-0.5..n - 0.5, 0.0..top)?;
        if fonts {
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_label_formatter(&frame_label)
                .draw()?;
        }
        let (lo, hi) = STEP_RATIO_BAND;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(-0.5, lo), (n - 0.5, hi)],
            GREEN.mix(0.15).filled(),
        )))?;
        for y in [lo, 1.0, hi] {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(-0.5, y), (n - 0.5, y)],
                GREEN.mix(if y == 1.0 { 0.8 } else { 0.4 }).stroke_width(1),
            )))?;
        }
        chart.draw_series(
            keyframes
                .iter()
                .map(|&x| PathElement::new(vec![(x, 0.0), (x, top)], keyframe_style)),
        )?;
        let clamped: Vec<(f64, f64)> = ratios.iter().map(|&(x, r)| (x, r.min(top))).collect();
        chart.draw_series(LineSeries::new(clamped.clone(), BLUE.stroke_width(2)))?;
        chart.draw_series(clamped.iter().map(|&p| Circle::new(p, 3, BLUE.filled())))?;
        lower
    };
    let inliers: Vec<(f64, f64)> = run
        .frames
        .iter()
        .filter_map(|f| {
            f.diagnostics
                .pnp_inliers
                .map(|i| (f.index as f64, i as f64))
        })
        .collect();
    let coverage: Vec<(f64, f64)> = run
        .frames
        .iter()
        .filter_map(|f| {
            f.diagnostics
                .pnp_inlier_coverage
                .map(|c| (f.index as f64, c))
        })
        .collect();
    let top = inliers.iter().map(|p| p.1).fold(1.0f64, f64::max) * 1.1;
    let mut builder = ChartBuilder::on(&inlier_area);
    builder.margin(20);
    if fonts {
        builder
            .caption(
                "PnP inliers (blue, left), their image coverage (orange, right), PnP failed (red)",
                ("sans-serif", 18),
            )
            .x_label_area_size(30)
            .y_label_area_size(70)
            .right_y_label_area_size(50);
    }
    let mut chart = builder
        .build_cartesian_2d(-0.5..n - 0.5, 0.0..top)?
        .set_secondary_coord(-0.5..n - 0.5, 0.0..1.05);
    if fonts {
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&frame_label)
            .x_desc("frame")
            .draw()?;
        chart.configure_secondary_axes().draw()?;
    }
    chart.draw_series(
        keyframes
            .iter()
            .map(|&x| PathElement::new(vec![(x, 0.0), (x, top)], keyframe_style)),
    )?;
    chart.draw_series(
        inliers.iter().map(|&(x, y)| {
            Rectangle::new([(x - 0.35, 0.0), (x + 0.35, y)], BLUE.mix(0.6).filled())
        }),
    )?;
    chart.draw_series(
        run.frames
            .iter()
            .filter(|f| f.diagnostics.pnp_failure.is_some())
            .map(|f| Cross::new((f.index as f64, 0.0), 5, RED.stroke_width(2))),
    )?;
    let orange = RGBColor(255, 127, 14);
    chart.draw_secondary_series(coverage.iter().map(|&p| Circle::new(p, 3, orange.filled())))?;
    inlier_area.present()?;
    Ok(())
}

/// One colour per stage, in [`Stage::ALL`]'s order.
const STAGE_COLOURS: [RGBColor; Stage::ALL.len()] = [
    RGBColor(148, 148, 148),
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Each frame's wall time as a bar stacked by stage (x = frame index, y = milliseconds).
fn plot_stages(path: &Path, run: &RunOutcome, fonts: bool) -> Res {
    let root = BitMapBackend::new(path, (900, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let top = run
        .frames
        .iter()
        .map(|f| f.stages.total_seconds() * 1e3)
        .fold(0.0f64, f64::max);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if fonts {
        builder
            .caption("time per stage, ms", ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(70);
    }
    let n = run.frames.len().max(1) as f64;
    let mut chart = builder.build_cartesian_2d(-0.5..n - 0.5, 0.0..(top * 1.25).max(1e-6))?;
    if fonts {
        chart.configure_mesh().x_desc("frame").draw()?;
    }
    let mut base = vec![0.0f64; run.frames.len()];
    for (stage, colour) in Stage::ALL.into_iter().zip(STAGE_COLOURS) {
        let bars: Vec<Rectangle<(f64, f64)>> = run
            .frames
            .iter()
            .zip(base.iter_mut())
            .filter_map(|(f, b)| {
                let ms = f.stages.seconds(stage) * 1e3;
                let x = f.index as f64;
                let bar = (ms > 0.0)
                    .then(|| Rectangle::new([(x - 0.4, *b), (x + 0.4, *b + ms)], colour.filled()));
                *b += ms;
                bar
            })
            .collect();
        let series = chart.draw_series(bars)?;
        if fonts {
            series.label(stage.name()).legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled())
            });
        }
    }
    if fonts {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

fn bounds(points: &[(f64, f64)]) -> (f64, f64, f64, f64) {
    let mut b = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in points {
        b = (b.0.min(x), b.1.max(x), b.2.min(y), b.3.max(y));
    }
    if !b.0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    b
}

/// Observed | rendered, one 8-bit image.
fn side_by_side(observed: &ImageF32, rendered: &ImageF32) -> image::RgbImage {
    let (w, h) = (observed.width() as u32, observed.height() as u32);
    let a = observed.to_rgb8();
    let b = rendered.to_rgb8();
    let mut out = image::RgbImage::new(2 * w + 4, h);
    for (x, y, p) in a.enumerate_pixels() {
        out.put_pixel(x, y, *p);
    }
    for (x, y, p) in b.enumerate_pixels() {
        out.put_pixel(x + w + 4, y, *p);
    }
    out
}

fn report_md(
    seq: &dyn Sequence,
    run: &RunOutcome,
    m: &RunMetrics,
    plots: &[(&str, &str)],
) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "n/a".into());
    let mut s = String::new();
    let _ = writeln!(s, "# opengs-slam run\n");
    let _ = writeln!(s, "Sequence: {} ({} frames)\n", seq.description(), m.frames);
    let _ = writeln!(s, "| metric | value |\n|---|---|");
    let rows: Vec<(&str, String)> = vec![
        ("ATE Sim(3), all frames", f(m.ate_all.map(|a| a.rmse))),
        ("ATE Sim(3), keyframes", f(m.ate_keyframes.map(|a| a.rmse))),
        (
            "ATE of the constant-velocity baseline",
            f(m.ate_constant_velocity.map(|a| a.rmse)),
        ),
        (
            "ATE SE(3) (no scale), all frames; its Sim(3) scale",
            format!(
                "{}; {}",
                f(m.ate_all_se3.map(|a| a.rmse)),
                f(m.ate_all.map(|a| a.scale))
            ),
        ),
        (
            "metric scale: camera height m, metric, planes accepted / refused, changes",
            m.metric_scale
                .as_ref()
                .map(|s| {
                    format!(
                        "{} m, {}, {} / {}, {}",
                        s.camera_height_m,
                        s.metric,
                        s.planes_accepted,
                        s.planes_refused.values().sum::<u64>(),
                        s.gauge_changes
                    )
                })
                .unwrap_or_else(|| "off".into()),
        ),
        (
            "RPE translation RMSE (consecutive)",
            f(m.rpe_translation_rmse),
        ),
        ("RPE rotation RMSE, deg", f(m.rpe_rotation_rmse_deg)),
        (
            "step scale ratio median [p10, p90]",
            m.step_scale_ratio
                .map(|r| format!("{:.3} [{:.3}, {:.3}]", r.median, r.p10, r.p90))
                .unwrap_or_else(|| "n/a".into()),
        ),
        (
            "path length: true m; estimated map units; estimated after Sim(3) m",
            format!(
                "{}; {:.4}; {}",
                f(m.path_length_m),
                m.path_length_estimated,
                f(m.path_length_estimated_sim3_m)
            ),
        ),
        (
            "frames ok / weak / lost / initializing / external",
            format!(
                "{} / {} / {} / {} / {}",
                m.states.ok, m.states.weak, m.states.lost, m.states.initializing, m.states.external
            ),
        ),
        ("keyframes", m.keyframes.to_string()),
        ("non-keyframes scored", m.frames_scored.to_string()),
        ("PSNR, dB", f(m.psnr_db)),
        ("PSNR without sky, dB", f(m.psnr_no_sky_db)),
        ("SSIM", f(m.ssim)),
        (
            "LPIPS (full frame)",
            m.lpips
                .map(|l| format!("{l:.4}"))
                .unwrap_or_else(|| "not computed (no --lpips model)".into()),
        ),
        (
            "non-keyframes scored for LPIPS",
            m.lpips_frames_scored.to_string(),
        ),
        (
            "mapping iterations per keyframe",
            m.mapping_iterations_per_keyframe.to_string(),
        ),
        ("frames per second", format!("{:.3}", m.frames_per_second)),
        ("mean push time, ms", format!("{:.1}", m.mean_push_ms)),
        (
            "peak RSS, MiB",
            m.peak_rss_bytes
                .map(|b| (b >> 20).to_string())
                .unwrap_or_else(|| "n/a".into()),
        ),
        ("Gaussians", m.gaussians.to_string()),
    ];
    for (k, v) in rows {
        let _ = writeln!(s, "| {k} | {v} |");
    }
    let stages = opengs_slam::experiment::run_stages(run);
    let stage_sum = stages.total_seconds();
    let _ = writeln!(
        s,
        "\n## Where the time goes\n\n{stage_sum:.2} s in the stages of {:.2} s of run \
         (`stage_seconds` in `metrics.json`).\n\n| stage | seconds | share | forward | backward \
         |\n|---|---|---|---|---|",
        m.seconds
    );
    for stage in Stage::ALL {
        let sec = stages.seconds(stage);
        let _ = writeln!(
            s,
            "| {} | {sec:.3} | {:.1}% | {} | {} |",
            stage.name(),
            100.0 * sec / stage_sum.max(1e-12),
            stages.forward_renders(stage),
            stages.backward_renders(stage)
        );
    }
    let r = &m.rasterizer;
    let rate = |v: Option<f64>| {
        v.map(|x| format!("{:.3e}", x))
            .unwrap_or_else(|| "not measured".into())
    };
    let _ = writeln!(
        s,
        "\nRasterizer: {} ({}), {} calls; composited pixel-Gaussian pairs per second: forward {}, \
         backward {}.",
        r.backend,
        r.kernel,
        r.renders.map_or("uncounted".into(), |n| n.to_string()),
        rate(r.forward_pairs_per_second),
        rate(r.backward_pairs_per_second)
    );
    let _ = writeln!(
        s,
        "\n## Rendering quality\n\nScored at {}x{}.\n\n| protocol | frames | PSNR dB | PSNR no sky dB | SSIM | LPIPS \
         | worst (frame, dB) | best (frame, dB) |\n|---|---|---|---|---|---|---|---|",
        m.evaluation_size.0, m.evaluation_size.1
    );
    let frame_db = |v: Option<(usize, f64)>| {
        v.map(|(i, db)| format!("{i}, {db:.2}"))
            .unwrap_or_else(|| "n/a".into())
    };
    for (name, q) in [
        (
            format!(
                "test frames (every {}th, never mapped), tracked pose",
                m.test_every
            ),
            &m.test,
        ),
        ("test frames, true pose".to_string(), &m.test_true_pose),
        (
            "non-keyframes (the paper's protocol), tracked pose".to_string(),
            &m.non_keyframes,
        ),
        (
            "keyframes (the views the map was fitted to; not a quality figure)".to_string(),
            &m.keyframes_fit,
        ),
    ] {
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {} | {} |",
            q.frames,
            f(q.psnr_db),
            f(q.psnr_no_sky_db),
            f(q.ssim),
            f(q.lpips),
            frame_db(q.worst),
            frame_db(q.best)
        );
    }
    match &m.final_refinement {
        Some(r) => {
            let _ = writeln!(
                s,
                "\nFinal colour refinement (every pose held): {} iterations over {} keyframes in \
                 {:.1} s{}; loss per iteration {:.4} on its first pass, {:.4} on its last.",
                r.iterations,
                r.keyframes,
                r.seconds,
                if r.stopped_by_time {
                    ", ended by its time budget"
                } else {
                    ""
                },
                r.first_pass_loss,
                r.last_pass_loss
            );
        }
        None => {
            let _ = writeln!(s, "\nNo final colour refinement ran.");
        }
    }
    let g = &m.map_growth;
    let _ = writeln!(
        s,
        "\nMap growth: {} Gaussians now; {} inserted for new areas, {} cloned and {} split for \
         detail ({} refused by the budget); {} pruned by densification, {} by covisibility, {} \
         coarsened away.",
        m.gaussians,
        g.inserted,
        g.cloned,
        g.split,
        g.densify_refused,
        g.pruned,
        g.covisibility_pruned,
        g.coarsened
    );
    let r = &m.refused_frames;
    let gaps = &m.timestamp_gaps;
    let _ = writeln!(
        s,
        "\nInput: {} frames refused and skipped{}; {} gaps in the timestamps bridged by the motion \
         model (longest {:.2} s).",
        r.count,
        r.first.first().map_or(String::new(), |f| format!(
            " (first: frame {}, {})",
            f.index, f.reason
        )),
        gaps.count,
        gaps.longest_s
    );
    if m.frames_scored + m.test.frames < 10 {
        let _ = writeln!(
            s,
            "\n**Image metrics are not meaningful: only {} non-keyframes and {} test frames were \
             scored (at least 10 are needed).**",
            m.frames_scored, m.test.frames
        );
    }
    for (title, file) in plots {
        let _ = writeln!(s, "\n## {title}\n\n![{title}]({file})");
    }
    if let (Some(worst), Some(best)) = (&run.test.worst, &run.test.best) {
        let _ = writeln!(
            s,
            "\n## Test frames: the worst and the best (observed | rendered, tracked pose)\n\n\
             ![worst test frame {0}](renders/test_worst_frame_{0:06}.png)\n\n\
             ![best test frame {1}](renders/test_best_frame_{1:06}.png)",
            worst.index, best.index
        );
    }
    if !run.renders.is_empty() {
        let _ = writeln!(s, "\n## Renders of non-keyframes (observed | rendered)\n");
        for r in &run.renders {
            let _ = writeln!(s, "![frame {0}](renders/frame_{0:06}.png)", r.index);
        }
    }
    let _ = writeln!(
        s,
        "\nConfig: `config.toml`; trajectories: `trajectory_tum.txt`, `trajectory_kitti.txt` \
         (one line per pushed frame), `keyframes_*.txt`; map: `map.ply`; per-frame diagnostics \
         (prior, PnP inliers and coverage, gate, step lengths against the ground truth): \
         `frames.csv`."
    );
    s
}

#[cfg(test)]
mod tests {
    use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
    use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence};
    use opengs_slam::system::{CameraSection, SlamConfig};

    #[test]
    fn the_report_has_the_stage_plot() {
        let seq = SyntheticStreet::new(SyntheticConfig {
            width: 96,
            height: 64,
            frames: 8,
            ..SyntheticConfig::default()
        })
        .unwrap();
        let cal = opengs_slam::dataset::Sequence::calibration(&seq);
        let config =
            SlamConfig::preset("ci", CameraSection::new(cal.intrinsics, cal.distortion)).unwrap();
        let run = run_sequence(&seq, &config, &RunOptions::default(), None, &mut |_| {}).unwrap();
        let m = compute_metrics(&run, None).unwrap();
        let out = std::env::temp_dir().join(format!("opengs-report-{}", std::process::id()));
        super::write_all(&out, &seq, &run, &m).unwrap();
        let plot = std::fs::metadata(out.join("stage_times.png")).expect("stage plot");
        assert!(plot.len() > 0);
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains("](stage_times.png)"), "{md}");
        assert!(md.contains("| bundle_adjustment |"), "{md}");
        let json = std::fs::read_to_string(out.join("metrics.json")).unwrap();
        assert!(json.contains("\"stage_seconds\""));
        let _ = std::fs::remove_dir_all(&out);
    }
}
