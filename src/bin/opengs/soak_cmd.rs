//! `opengs soak`: thousands of frames of the synthetic loop route through the `Slam` API, with
//! memory, map size, keyframe storage and tracking time sampled after every frame: `soak.csv`,
//! `soak.json` (the summary the long-run targets are judged by, with every setting that defines
//! the workload) and `soak.png`.

use std::path::PathBuf;

use opengs_slam::dataset::Sequence;
use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticScene, SyntheticStreet};
use opengs_slam::experiment::{SoakOptions, SoakOutcome, SoakSummary, soak, summarise};
use opengs_slam::system::{BackendKind, CameraSection, SlamConfig};
use plotters::prelude::*;

use crate::synth_cmd::RouteArg;

/// Arguments of `opengs soak`.
#[derive(clap::Args, Debug)]
pub struct SoakArgs {
    /// Output directory (created if needed).
    #[arg(long, default_value = "opengs-soak")]
    out: PathBuf,
    /// The street's route.
    #[arg(long, value_enum, default_value_t = RouteArg::Loop)]
    route: RouteArg,
    /// Frames to push (10 Hz; a loop lap is about 790).
    #[arg(long, default_value_t = 2000)]
    frames: usize,
    /// Frame size, WxH.
    #[arg(long, default_value = "160x96")]
    size: String,
    /// Preset: reference, paper, cpu, ci.
    #[arg(long, default_value = "ci")]
    preset: String,
    /// A TOML config file applied over the preset (e.g. a small `[budget]`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The map's budget, Gaussians (overrides the config's).
    #[arg(long, default_value_t = 8000)]
    max_gaussians: usize,
    /// Memory growth is judged from this frame on.
    #[arg(long, default_value_t = 500)]
    from_frame: usize,
    /// Save the session after this many frames into OUT/session, load it into a new instance and
    /// push the remaining frames through that one.
    #[arg(long, value_name = "N")]
    save_at: Option<usize>,
    /// Start from the session in this folder (e.g. another soak's OUT/session) and push the
    /// frames from `--start` on.
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// With `--resume`: the first frame to push.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// With `--resume`: localise in the loaded map (`mapping.localisation_only`: frames are
    /// tracked, the map stays as saved), as a vehicle does on a route it has mapped before. A
    /// session mapped at ground-truth poses is in the world's frame, so the error is measured
    /// without any alignment.
    #[arg(long, requires = "resume")]
    localise: bool,
    /// `gt`: map with the ground-truth poses instead of tracking (memory and mapping over a long
    /// run, apart from tracking failures).
    #[arg(long)]
    poses: Option<String>,
    /// Rasterizer: cpu (default, deterministic) or auto.
    #[arg(long, default_value = "cpu")]
    backend: String,
}

/// Runs the subcommand.
pub fn run(args: SoakArgs) -> crate::anyhow_like::Result {
    let (w, h) = args
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .ok_or_else(|| format!("--size {:?} is not WxH", args.size))?;
    let street = SyntheticStreet::new(SyntheticConfig {
        width: w,
        height: h,
        frames: args.frames,
        scene: SyntheticScene::Street,
        route: args.route.into(),
        ..SyntheticConfig::default()
    })?;
    let cal = street.calibration();
    let camera = CameraSection::new(cal.intrinsics, cal.distortion);
    let mut config = SlamConfig::preset(&args.preset, camera)?;
    if let Some(path) = &args.config {
        config = config.overlaid_with_toml_file(path)?;
    }
    config.budget.max_gaussians = args.max_gaussians;
    config.runtime.backend = match args.backend.as_str() {
        "cpu" => BackendKind::Cpu,
        "auto" => {
            config.runtime.deterministic = false;
            BackendKind::Auto
        }
        other => return Err(format!("--backend {other:?} is neither cpu nor auto").into()),
    };
    config.runtime.async_mapping = false;
    if args.localise {
        if args.poses.is_some() {
            return Err("--localise tracks every frame: it takes no --poses".into());
        }
        config.mapping.localisation_only = true;
    }
    config.validate()?;
    std::fs::create_dir_all(&args.out)?;
    let options = SoakOptions {
        save_and_resume: args.save_at.map(|n| (n, args.out.join("session"))),
        resume_from: args.resume.clone().map(|d| (d, args.start)),
        poses_from_ground_truth: match args.poses.as_deref() {
            None => false,
            Some("gt") => true,
            Some(other) => return Err(format!("--poses {other:?}: only `gt` is known").into()),
        },
    };
    let bar = indicatif::ProgressBar::new(street.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "soak {bar:40} {pos}/{len} frames, {msg}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let outcome = soak(&street, &config, &options, &mut |s, _| {
        bar.set_position(s.index as u64 + 1);
        bar.set_message(format!(
            "{} G, {} kf, {:.0} MB RSS",
            s.gaussians,
            s.keyframes,
            s.rss_bytes.unwrap_or(0) as f64 / 1e6
        ));
    })?;
    bar.finish_and_clear();
    let lap_of = |i: usize| street.lap(i).ok().flatten().unwrap_or(0);
    let lap_length = street.lap_length_m().unwrap_or(f64::NAN);
    let summary = summarise(
        &outcome,
        args.from_frame,
        street
            .lap_length_m()
            .map(|_| &lap_of as &dyn Fn(usize) -> usize),
        lap_length,
    )?;
    std::fs::write(args.out.join("soak.csv"), outcome.csv())?;
    let json = serde_json::json!({
        "workload": {
            "sequence": street.description(),
            "route": street.config().route.name(),
            "frames": args.frames,
            "size": [w, h],
            "preset": args.preset,
            "config_file": args.config.as_ref().map(|p| p.display().to_string()),
            "max_gaussians": args.max_gaussians,
            "max_stored_keyframes": config.mapping.max_stored_keyframes,
            "max_archived_keyframes": config.mapping.max_archived_keyframes,
            "from_frame": args.from_frame,
            "save_at": args.save_at,
            "poses": args.poses,
            "resume": args.resume.as_ref().map(|p| p.display().to_string()),
            "start": args.start,
            "localise": args.localise,
            "lap_length_m": street.lap_length_m(),
        },
        "summary": summary,
    });
    std::fs::write(
        args.out.join("soak.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    plot(&args.out.join("soak.png"), &outcome, &summary)?;
    print_summary(&summary);
    println!("wrote {}", args.out.display());
    Ok(())
}

fn print_summary(s: &SoakSummary) {
    println!(
        "{} frames in {:.0} s ({} refused), {} keyframes",
        s.frames, s.seconds, s.refused, s.keyframes
    );
    println!(
        "map: at most {} of {} Gaussians, 95 % of the budget at frame {:?}",
        s.max_gaussians, s.budget_gaussians, s.budget_reached_at
    );
    println!(
        "from frame {}: keyframe storage {:.2} -> {:.2} MB ({:?} B per keyframe; the archive \
         {:?} B per keyframe, bound {} B; full keyframes {:.2} MB, at most {:.2} MB after); \
         RSS {:.1} -> {:.1} MB ({:?} B per keyframe); allocations {:.1} -> {:.1} MB ({:?} B per \
         keyframe)",
        s.growth_from_frame,
        s.storage_bytes_from as f64 / 1e6,
        s.storage_bytes_end as f64 / 1e6,
        s.storage_growth_per_keyframe.map(|v| v.round()),
        s.archive_growth_per_keyframe.map(|v| v.round()),
        s.archived_bytes_per_keyframe_max,
        s.full_bytes_from as f64 / 1e6,
        s.full_bytes_max_after as f64 / 1e6,
        s.rss_from.unwrap_or(0) as f64 / 1e6,
        s.rss_end.unwrap_or(0) as f64 / 1e6,
        s.rss_growth_per_keyframe.map(|v| v.round()),
        s.heap_from.unwrap_or(0) as f64 / 1e6,
        s.heap_end.unwrap_or(0) as f64 / 1e6,
        s.heap_growth_per_keyframe.map(|v| v.round()),
    );
    println!(
        "documented growth per keyframe: {:?} B (the archive's, {} B of keyframe record, {} B \
         of records per frame over {} frames for {} keyframes); the allocations grew {:?} B",
        s.documented_growth_per_keyframe.map(|v| v.round()),
        s.record_bytes_per_keyframe,
        s.record_bytes_per_frame,
        s.frames_after,
        s.keyframes_after,
        s.heap_growth_per_keyframe.map(|v| v.round()),
    );
    println!(
        "tracking: {:.1} ms early, {:.1} ms over the last 200 frames ({:.2}x)",
        s.tracking_ms_early, s.tracking_ms_late, s.tracking_slowdown
    );
    if let Some(a) = s.ate_rmse_m {
        println!("ATE (Sim(3), whole run): {a:.3} m");
    }
    for l in &s.laps {
        println!(
            "lap {}: {} frames, ATE {:.3} m, drift {:.2} % of the lap",
            l.lap, l.frames, l.ate_rmse_m, l.drift_percent
        );
    }
    if s.resumed_frames > 0 {
        println!(
            "after loading the session: {} frames, {} ok, ATE {:?} m",
            s.resumed_frames, s.resumed_ok, s.resumed_ate_rmse_m
        );
    }
}

/// Four panels over the frames: RSS and keyframe storage (MB), the map's Gaussians against the
/// budget, keyframes held in full and archived, tracking time per frame.
fn plot(path: &std::path::Path, o: &SoakOutcome, s: &SoakSummary) -> crate::anyhow_like::Result {
    let root = BitMapBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 2));
    let n = o.samples.last().map_or(1, |x| x.index + 1) as f64;
    let fonts = crate::report::fonts_available();
    let series = |area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
                  title: &str,
                  lines: Vec<(&str, RGBColor, Vec<(f64, f64)>)>|
     -> crate::anyhow_like::Result {
        let y_max = lines
            .iter()
            .flat_map(|(_, _, p)| p.iter().map(|q| q.1))
            .fold(1e-9, f64::max)
            * 1.1;
        let mut b = ChartBuilder::on(area);
        b.margin(10).x_label_area_size(30).y_label_area_size(60);
        if fonts {
            b.caption(title, ("sans-serif", 18));
        }
        let mut chart = b.build_cartesian_2d(0.0..n, 0.0..y_max)?;
        let mut mesh = chart.configure_mesh();
        if !fonts {
            mesh.disable_x_mesh()
                .disable_y_mesh()
                .x_labels(0)
                .y_labels(0);
        }
        mesh.draw()?;
        for (name, colour, points) in lines {
            let drawn = chart.draw_series(LineSeries::new(points, colour.stroke_width(2)))?;
            if fonts {
                drawn.label(name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            }
        }
        if fonts {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
        Ok(())
    };
    let pts = |f: &dyn Fn(&opengs_slam::experiment::SoakSample) -> f64| -> Vec<(f64, f64)> {
        o.samples.iter().map(|x| (x.index as f64, f(x))).collect()
    };
    series(
        &panels[0],
        "memory, MB",
        vec![
            ("RSS", BLUE, pts(&|x| x.rss_bytes.unwrap_or(0) as f64 / 1e6)),
            (
                "allocations",
                BLACK,
                pts(&|x| x.heap_bytes.unwrap_or(0) as f64 / 1e6),
            ),
            (
                "keyframe storage",
                RED,
                pts(&|x| (x.storage.full_bytes + x.storage.archived_bytes) as f64 / 1e6),
            ),
            ("map", GREEN, pts(&|x| x.map_bytes as f64 / 1e6)),
        ],
    )?;
    let budget = s.budget_gaussians as f64;
    series(
        &panels[1],
        "Gaussians",
        vec![
            ("map", BLUE, pts(&|x| x.gaussians as f64)),
            ("budget", RED, vec![(0.0, budget), (n, budget)]),
        ],
    )?;
    series(
        &panels[2],
        "keyframes",
        vec![
            ("held in full", BLUE, pts(&|x| f64::from(x.storage.full))),
            ("archived", RED, pts(&|x| f64::from(x.storage.archived))),
        ],
    )?;
    series(
        &panels[3],
        "tracking time per frame, ms",
        vec![("tracking", BLUE, pts(&|x| x.tracking_ms))],
    )?;
    root.present()?;
    Ok(())
}
