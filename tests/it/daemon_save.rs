//! The daemon's last save with real processes: SIGTERM and SIGINT while frames stream in stop it
//! in time with a final session that loads and localises; a SIGKILL at each step of a save
//! (the save's test hook pauses it there) leaves the last complete session, which the next
//! start recovers. The `ci` preset on 64 x 48 synthetic frames, as in `daemon`.

use std::path::Path;
use std::time::{Duration, Instant};

use opengs_slam::dataset::Sequence;
use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use opengs_slam::imgproc::{ImageView, PixelFormat};
use opengs_slam::system::{FrameState, SAVE_PAUSE_ENV, Slam, SlamConfig};

use crate::daemon::{FRAME_NS, H, LONG, W, World, wait_pose, wait_ready};
use crate::system_session::copy_dir;

fn street() -> SyntheticStreet {
    // The replay tool's `synthetic:64x48:1000`.
    SyntheticStreet::new(SyntheticConfig {
        width: W,
        height: H,
        frames: 1000,
        ..SyntheticConfig::default()
    })
    .unwrap()
}

fn world_config(w: &World) -> SlamConfig {
    SlamConfig::from_toml_file(&w.dir.path().join("slam.toml")).unwrap()
}

/// Polls `label`'s log until it holds `needle`.
fn wait_log(w: &World, label: &str, needle: &str) {
    let start = Instant::now();
    while !w.log(label).contains(needle) {
        assert!(
            start.elapsed() < LONG,
            "{label}'s log never said {needle:?}\n{}",
            w.log(label)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The daemon `label` with a session folder (resuming from it with `resume`), frames streaming
/// from `start_frame` until a pose of a frame at or after `until_frame` is published with a map.
fn run_until(
    w: &mut World,
    label: &str,
    session: &Path,
    resume: bool,
    env: &[(&str, &str)],
    start_frame: usize,
    until_frame: usize,
) {
    let mut args = vec!["--session-dir".to_string(), session.display().to_string()];
    if resume {
        args.push("--resume".into());
    }
    let mut poses = w.listener(&format!("test-poses-{label}"));
    w.spawn_daemon_with(label, &args, env);
    wait_ready(w, &mut poses, label, 1);
    w.spawn_publisher(&format!("pub-{label}"), start_frame);
    let ts = until_frame as i64 * FRAME_NS;
    // The map exists (initialisation needs parallax: at 64 x 48 some tens of frames).
    wait_pose(w, &mut poses, label, |p| {
        p.capture_timestamp_ns >= ts && p.map_gaussians > 0
    });
}

/// Loads `session` in localisation-only mode and tracks the next frames after its last one:
/// none may be lost. Returns the session's frame count.
fn localise_from(session: &Path, config: &SlamConfig, street: &SyntheticStreet) -> usize {
    let mut c = config.clone();
    c.mapping.localisation_only = true;
    let mut slam = Slam::load_session(session, c).unwrap();
    let frames = slam.trajectory().len();
    let last = slam.trajectory().last().unwrap().timestamp.nanos();
    let next = (last / FRAME_NS) as usize + 1;
    for i in next..next + 3 {
        let f = street.frame(i).unwrap();
        let (fw, fh) = f.image.dimensions();
        let view = ImageView::packed(fw, fh, PixelFormat::Rgb8, f.image.as_raw());
        let r = slam.push_frame(&view, f.timestamp, None).unwrap();
        assert_ne!(r.state, FrameState::Lost, "frame {i} lost after resuming");
        assert!(!r.is_keyframe);
    }
    frames
}

#[test]
fn sigterm_and_sigint_stop_in_time_with_a_final_save_that_localises() {
    let street = street();
    for signal in ["TERM", "INT"] {
        let mut w = World::new(&format!("save{signal}"));
        let session = w.dir.path().join("session");
        run_until(&mut w, "daemon", &session, false, &[], 0, 12);
        let sent = Instant::now();
        w.signal("daemon", signal);
        let status = w.wait_exit("daemon");
        let took = sent.elapsed();
        assert!(
            status.success(),
            "SIG{signal}: {status}\n{}",
            w.log("daemon")
        );
        assert!(
            took < Duration::from_secs(10),
            "SIG{signal}: stopped after {took:?}\n{}",
            w.log("daemon")
        );
        eprintln!("SIG{signal}: the daemon stopped {took:?} after the signal");
        let log = w.log("daemon");
        assert!(log.contains("final session saved"), "SIG{signal}\n{log}");
        let frames = localise_from(&session, &world_config(&w), &street);
        assert!(frames >= 12, "SIG{signal}: {frames} frames saved");
        assert!(w.sigterm_and_wait("pub-daemon").success());
        w.assert_no_leftovers();
    }
}

/// The save's steps, in order (the test hook's names): each file once written, then the
/// renames. Before the manifest is written the previous session is the last complete one;
/// from then on the new one is.
const STEPS: [(&str, bool); 10] = [
    ("map.ply", false),
    ("map_extra.bin", false),
    ("keyframes.txt", false),
    ("tracks.bin", false),
    ("last_frame.bin", false),
    ("trajectory.txt", false),
    ("config.toml", false),
    ("session.toml", true),
    ("aside", true),
    ("in", true),
];

#[test]
fn a_kill_at_any_step_of_the_save_leaves_the_last_complete_session() {
    let street = street();
    let mut w = World::new("savekill");
    let config = world_config(&w);
    // The previous session: a daemon's final save after 10 frames.
    let first = w.dir.path().join("first");
    run_until(&mut w, "daemon0", &first, false, &[], 0, 10);
    assert!(
        w.sigterm_and_wait("daemon0").success(),
        "{}",
        w.log("daemon0")
    );
    assert!(w.sigterm_and_wait("pub-daemon0").success());
    let previous = Slam::load_session(&first, config.clone()).unwrap();
    let saved_frames = previous.trajectory().len();
    let last_frame = (previous.trajectory().last().unwrap().timestamp.nanos() / FRAME_NS) as usize;
    drop(previous);

    for (n, (step, new_is_complete)) in STEPS.iter().enumerate() {
        let session = w.dir.path().join(format!("session-{n}"));
        copy_dir(&first, &session);
        let label = format!("daemon{}", n + 1);
        // Resumes the previous session, tracks frames beyond it, and is stopped: the final save
        // pauses at `step`, where the process is killed.
        run_until(
            &mut w,
            &label,
            &session,
            true,
            &[(SAVE_PAUSE_ENV, step)],
            last_frame + 1,
            last_frame + 4,
        );
        assert!(
            w.log(&label).contains("resumed the saved session"),
            "{}",
            w.log(&label)
        );
        w.signal(&label, "TERM");
        wait_log(&w, &label, "session save paused");
        w.sigkill(&label);
        assert!(w.sigterm_and_wait(&format!("pub-{label}")).success());

        // What a restart finds: the last complete session, recovered in place.
        let resumed = Slam::load_session_if_present(&session, config.clone())
            .unwrap_or_else(|e| panic!("step {step}: {e}"))
            .unwrap_or_else(|| panic!("step {step}: no session left"));
        let frames = resumed.trajectory().len();
        drop(resumed);
        if *new_is_complete {
            assert!(
                frames > saved_frames,
                "step {step}: {frames} frames, the previous session's"
            );
        } else {
            assert_eq!(
                frames, saved_frames,
                "step {step}: not the previous session"
            );
        }
        let name = session.file_name().unwrap().to_string_lossy().into_owned();
        for leftover in [format!(".{name}.saving"), format!(".{name}.old")] {
            assert!(
                !session.with_file_name(&leftover).exists(),
                "step {step}: {leftover} left after recovery"
            );
        }
        // And it continues (tracking quality at 64 x 48 is not this test's subject).
        let mut resumed = Slam::load_session(&session, config.clone()).unwrap();
        let last = resumed.trajectory().last().unwrap().timestamp.nanos();
        let f = street.frame((last / FRAME_NS) as usize + 1).unwrap();
        let (fw, fh) = f.image.dimensions();
        let view = ImageView::packed(fw, fh, PixelFormat::Rgb8, f.image.as_raw());
        let r = resumed.push_frame(&view, f.timestamp, None);
        assert!(r.is_ok(), "step {step}: {r:?}");
    }
    w.assert_no_leftovers();
}
