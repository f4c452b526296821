//! Sessions end to end on the synthetic street with the `ci` preset (320x192, deterministic,
//! inline mapping): save after 16 frames, load into a new instance, continue both for 6 frames;
//! localisation-only mode against the loaded map (a second drive down the mapped street from a
//! given initial pose); the initial pose; broken sessions.
//!
//! One run (the fixture) is shared by every test here. The figures each test measures are
//! printed (run with `--nocapture` to see them).

use std::path::Path;
use std::sync::OnceLock;

use opengs_slam::dataset::Sequence;
use opengs_slam::dataset::synthetic::SyntheticStreet;
use opengs_slam::geometry::align_sim3;
use opengs_slam::geometry::{Se3, So3};
use opengs_slam::imgproc::{ImageView, PixelFormat};
use opengs_slam::system::{FrameResult, FrameState, KeyframeInfo, Slam, SlamConfig};
use opengs_slam::{Error, Timestamp};

/// Frames before the save.
pub const SAVED: usize = 16;
/// Frames pushed after it.
pub const MORE: usize = 6;

pub struct Fixture {
    pub seq: SyntheticStreet,
    config: SlamConfig,
    /// The session saved after `SAVED` frames.
    dir: tempfile::TempDir,
    /// `export_map` bytes at the save.
    map_at_save: Vec<u8>,
    keyframes_at_save: Vec<KeyframeInfo>,
    trajectory_at_save: Vec<FrameResult>,
    /// A render from the first keyframe's pose at the mapping resolution (map and background).
    render_at_save: Vec<f32>,
    /// The saving instance's results for the next `MORE` frames.
    continued: Vec<FrameResult>,
    keyframes_continued: usize,
}

fn push(slam: &mut Slam, seq: &SyntheticStreet, i: usize) -> opengs_slam::Result<FrameResult> {
    let f = seq.frame(i)?;
    let (w, h) = f.image.dimensions();
    let view = ImageView::packed(w, h, PixelFormat::Rgb8, f.image.as_raw());
    slam.push_frame(&view, f.timestamp, None)
}

fn map_bytes(slam: &Slam) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ply");
    slam.export_map(&path).unwrap();
    std::fs::read(path).unwrap()
}

fn render_first_keyframe(slam: &mut Slam, keyframes: &[KeyframeInfo]) -> Vec<f32> {
    let k = slam.mapping_intrinsics();
    slam.render(&keyframes[0].t_wc, &k)
        .unwrap()
        .color
        .data()
        .to_vec()
}

pub fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let seq = crate::system::street(SAVED + MORE, 320, 192);
        let config = SlamConfig::preset("ci", crate::system::camera_of(&seq)).unwrap();
        let mut slam = Slam::new(config.clone()).unwrap();
        let t = std::time::Instant::now();
        for i in 0..SAVED {
            push(&mut slam, &seq, i).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        slam.save_session(&dir.path().join("session")).unwrap();
        let map_at_save = map_bytes(&slam);
        let keyframes_at_save = slam.keyframes();
        let trajectory_at_save = slam.trajectory().to_vec();
        let render_at_save = render_first_keyframe(&mut slam, &keyframes_at_save);
        let t_saved = t.elapsed().as_secs_f64();
        let continued: Vec<FrameResult> = (SAVED..SAVED + MORE)
            .map(|i| push(&mut slam, &seq, i).unwrap())
            .collect();
        slam.finish().unwrap();
        let continued: Vec<FrameResult> = continued
            .iter()
            .map(|r| slam.pose(r.frame_id).unwrap())
            .collect();
        eprintln!(
            "session fixture: {SAVED} frames in {t_saved:.1} s ({} keyframes, {} Gaussians), \
             {MORE} more in {:.1} s ({} keyframes)",
            keyframes_at_save.len(),
            slam.status().gaussians,
            t.elapsed().as_secs_f64() - t_saved,
            slam.keyframes().len()
        );
        Fixture {
            seq,
            config,
            dir,
            map_at_save,
            keyframes_at_save,
            trajectory_at_save,
            render_at_save,
            continued,
            keyframes_continued: slam.keyframes().len(),
        }
    })
}

impl Fixture {
    pub fn session(&self) -> std::path::PathBuf {
        self.dir.path().join("session")
    }

    /// A copy of the session to break.
    fn copy(&self) -> (tempfile::TempDir, std::path::PathBuf) {
        let tmp = tempfile::tempdir().unwrap();
        let to = tmp.path().join("copy");
        copy_dir(&self.session(), &to);
        (tmp, to)
    }

    fn localisation_config(&self) -> SlamConfig {
        let mut c = self.config.clone();
        c.mapping.localisation_only = true;
        c
    }
}

/// A recursive copy of a folder.
pub(crate) fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Largest camera-centre distance and rotation angle (degrees) between two pose lists.
fn pose_gap(a: &[FrameResult], b: &[FrameResult]) -> (f64, f64) {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold((0.0f64, 0.0f64), |(t, r), (x, y)| {
        let dt = (x.t_wc.translation - y.t_wc.translation).norm();
        let dr = (x.t_wc.rotation.inverse() * y.t_wc.rotation)
            .angle()
            .to_degrees();
        (t.max(dt), r.max(dr))
    })
}

/// ATE (RMSE of camera centres, metres) of `frames` after the Sim(3) alignment of `reference`
/// (estimated frames with ground truth) to the ground truth, and the path length of `reference`
/// in metres.
fn ate_after_alignment(
    seq: &SyntheticStreet,
    reference: &[FrameResult],
    frames: &[FrameResult],
) -> (f64, f64) {
    let gt = |r: &FrameResult| {
        seq.frame(r.frame_id as usize)
            .unwrap()
            .ground_truth_t_cw
            .unwrap()
            .inverse()
            .translation
    };
    let src: Vec<_> = reference.iter().map(|r| r.t_wc.translation).collect();
    let dst: Vec<_> = reference.iter().map(gt).collect();
    let s = align_sim3(&src, &dst).unwrap();
    let sq: f64 = frames
        .iter()
        .map(|r| (s.transform_point(&r.t_wc.translation) - gt(r)).norm_squared())
        .sum();
    let path: f64 = dst.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    ((sq / frames.len() as f64).sqrt(), path)
}

#[test]
fn a_resumed_session_continues_like_the_instance_that_saved_it() {
    let f = fixture();
    let mut slam = Slam::load_session(&f.session(), f.config.clone()).unwrap();
    // The loaded state is the saved one.
    assert_eq!(
        map_bytes(&slam),
        f.map_at_save,
        "map bytes differ after loading"
    );
    let kf = slam.keyframes();
    assert_eq!(kf.len(), f.keyframes_at_save.len());
    for (a, b) in kf.iter().zip(&f.keyframes_at_save) {
        assert_eq!(
            (a.keyframe_id, a.frame_id, a.timestamp, a.in_window),
            (b.keyframe_id, b.frame_id, b.timestamp, b.in_window)
        );
        let d = a.t_wc.inverse() * b.t_wc;
        assert!(
            d.translation.norm() < 1e-12 && d.rotation.angle() < 1e-12,
            "keyframe {} moved by {:?}",
            a.keyframe_id,
            d.log()
        );
    }
    assert_eq!(slam.trajectory().len(), SAVED);
    for (a, b) in slam.trajectory().iter().zip(&f.trajectory_at_save) {
        assert_eq!(
            (a.frame_id, a.timestamp, a.state, a.is_keyframe),
            (b.frame_id, b.timestamp, b.state, b.is_keyframe)
        );
        assert!((a.t_wc.translation - b.t_wc.translation).norm() < 1e-12);
    }
    let status = slam.status();
    assert!(status.initialized && !status.metric);
    assert_eq!(status.keyframes as usize, f.keyframes_at_save.len());
    // The map renders as it did (background included) from the saved keyframe poses.
    assert!(
        render_first_keyframe(&mut slam, &kf) == f.render_at_save,
        "renders differ after loading"
    );

    // Both continue on the same frames.
    let t = std::time::Instant::now();
    let mut resumed = Vec::new();
    for i in SAVED..SAVED + MORE {
        let r = push(&mut slam, &f.seq, i).unwrap();
        assert_eq!(
            r.frame_id, i as u64,
            "frame ids continue after the saved ones"
        );
        resumed.push(r);
    }
    slam.finish().unwrap();
    let resumed: Vec<FrameResult> = resumed
        .iter()
        .map(|r| slam.pose(r.frame_id).unwrap())
        .collect();
    let (dt, dr) = pose_gap(&resumed, &f.continued);
    let step = (f.continued[MORE - 1].t_wc.translation - f.continued[0].t_wc.translation).norm()
        / (MORE - 1) as f64;
    let states: Vec<_> = resumed.iter().map(|r| r.state.name()).collect();
    eprintln!(
        "resume: {MORE} frames in {:.1} s, largest gap to the saving instance {dt:.2e} map units \
         ({:.2}% of the mean step {step:.4}) and {dr:.3} deg; keyframes {} (saving instance {}); \
         states {states:?}",
        t.elapsed().as_secs_f64(),
        100.0 * dt / step,
        slam.keyframes().len(),
        f.keyframes_continued,
    );
    // Not bit-identical: the front end's tracks restart and the optimiser moments are not saved
    // (module docs of `system::session`); the first frame after the load is tracked exactly
    // as by the saving instance, the differences start with the first bundle adjustment.
    // Measured ~23 % of a step and ~0.6 deg; bounds with margin.
    assert!(
        dt < 0.5 * step,
        "resumed poses {dt} from the original's (mean step {step})"
    );
    assert!(dr < 1.5, "resumed rotations {dr} deg from the original's");
    assert!(resumed.iter().all(|r| r.state != FrameState::Lost));
    // Mapping goes on after the load.
    assert!(
        slam.keyframes().len() > f.keyframes_at_save.len(),
        "no keyframe after loading"
    );
    assert_ne!(map_bytes(&slam), f.map_at_save);
}

/// Pushes frame `i` of `seq` at time `t`.
fn push_at(
    slam: &mut Slam,
    seq: &SyntheticStreet,
    i: usize,
    t: Timestamp,
) -> opengs_slam::Result<FrameResult> {
    let f = seq.frame(i)?;
    let (w, h) = f.image.dimensions();
    let view = ImageView::packed(w, h, PixelFormat::Rgb8, f.image.as_raw());
    slam.push_frame(&view, t, None)
}

/// Frame `i`'s timestamp for a second drive down the mapped street starting at frame `first`:
/// the original spacing, after the last saved frame.
fn redrive_time(f: &Fixture, first: usize, i: usize) -> Timestamp {
    let ts = |k: usize| f.trajectory_at_save[k].timestamp.nanos();
    let last = f.trajectory_at_save[SAVED - 1].timestamp.nanos();
    Timestamp::from_nanos(last + 100_000_000 + ts(i) - ts(first))
}

/// The `n`-th saved keyframe's frame id.
fn keyframe_frame(f: &Fixture, n: usize) -> usize {
    f.trajectory_at_save
        .iter()
        .filter(|r| r.is_keyframe)
        .nth(n)
        .expect("enough keyframes")
        .frame_id as usize
}

/// Frames of the second drive.
const REDRIVE: usize = 6;

#[test]
fn localisation_only_tracks_a_loaded_map_without_changing_it() {
    let f = fixture();
    let mut slam = Slam::load_session(&f.session(), f.localisation_config()).unwrap();
    // Drive the mapped street again from its second keyframe, placed where the session saw it.
    let first = keyframe_frame(f, 1);
    assert!(first + REDRIVE <= SAVED, "keyframe 1 is frame {first}");
    slam.set_initial_pose(&f.trajectory_at_save[first].t_wc)
        .unwrap();
    let t = std::time::Instant::now();
    let mut frames = Vec::new();
    for i in first..first + REDRIVE {
        frames.push(push_at(&mut slam, &f.seq, i, redrive_time(f, first, i)).unwrap());
    }
    slam.finish().unwrap();
    let seconds = t.elapsed().as_secs_f64();
    assert_eq!(map_bytes(&slam), f.map_at_save, "the map changed");
    assert_eq!(slam.keyframes().len(), f.keyframes_at_save.len());
    assert!(frames.iter().all(|r| !r.is_keyframe));
    assert!(frames.iter().all(|r| r.state != FrameState::Lost));

    // Against the session's own poses of the same images (the map is consistent with them) and
    // against the ground truth, relabelled with the original frame ids.
    let saved: Vec<FrameResult> = f.trajectory_at_save[first..first + REDRIVE].to_vec();
    let (gap, gap_deg) = pose_gap(&frames, &saved);
    let step = (saved[REDRIVE - 1].t_wc.translation - saved[0].t_wc.translation).norm()
        / (REDRIVE - 1) as f64;
    let relabelled: Vec<FrameResult> = frames
        .iter()
        .zip(&saved)
        .map(|(r, s)| FrameResult {
            frame_id: s.frame_id,
            ..*r
        })
        .collect();
    let (ate, path) = ate_after_alignment(&f.seq, &f.trajectory_at_save, &relabelled);
    let (ate_saved, _) = ate_after_alignment(&f.seq, &f.trajectory_at_save, &saved);
    let states: Vec<_> = frames.iter().map(|r| r.state.name()).collect();
    eprintln!(
        "localisation only: frames {first}..{} again in {seconds:.1} s; largest gap to the \
         session's poses {gap:.4} map units ({:.0}% of the mean step {step:.4}), {gap_deg:.2} \
         deg; ATE {ate:.3} m (the session on the same frames {ate_saved:.3} m, saved path \
         {path:.1} m); states {states:?}",
        first + REDRIVE - 1,
        100.0 * gap / step
    );
    // Measured: every frame ok, within ~42 % of a step and ~0.5 deg of the session's poses,
    // ATE 0.16 m against the session's 0.24 m on the same frames. Bounds with margin.
    assert!(gap < step, "{gap} map units from the session's poses");
    assert!(gap_deg < 1.5, "{gap_deg} deg from the session's poses");
    assert!(
        ate < 1.5 * ate_saved,
        "ATE {ate} m against the session's {ate_saved} m"
    );
    // Saving a localisation-only instance keeps the map's session as it was, with the new
    // frames in its trajectory.
    let dir = tempfile::tempdir().unwrap();
    slam.save_session(&dir.path().join("s")).unwrap();
    let again = Slam::load_session(&dir.path().join("s"), f.config.clone()).unwrap();
    assert_eq!(again.trajectory().len(), SAVED + REDRIVE);
    assert_eq!(map_bytes(&again), f.map_at_save);
}

#[test]
fn an_initial_pose_places_the_first_frame_after_loading() {
    let f = fixture();
    // On a new instance there is no map to localise in.
    let mut fresh = Slam::new(f.localisation_config()).unwrap();
    let err = fresh.set_initial_pose(&Se3::identity()).unwrap_err();
    assert!(
        matches!(err, Error::InvalidState(_)) && err.to_string().contains("load a session"),
        "{err}"
    );
    let err = push(&mut fresh, &f.seq, 0).unwrap_err();
    assert!(err.to_string().contains("needs a map"), "{err}");

    let mut slam = Slam::load_session(&f.session(), f.localisation_config()).unwrap();
    // A keyframe's pose (the map is fitted to its image), moved by 0.5 % of the median depth
    // and 0.5 degrees.
    let frame = keyframe_frame(f, 2);
    let truth = f.trajectory_at_save[frame].t_wc;
    let offset = Se3::new(
        So3::exp(&nalgebra::Vector3::new(0.0, 0.5f64.to_radians(), 0.0)),
        nalgebra::Vector3::new(0.004, -0.003, 0.0),
    );
    let placed = truth * offset;
    slam.set_initial_pose(&placed).unwrap();
    let first = push_at(&mut slam, &f.seq, frame, redrive_time(f, frame, frame)).unwrap();
    let before = (placed.translation - truth.translation).norm();
    let after = (first.t_wc.translation - truth.translation).norm();
    let rot_after = (first.t_wc.rotation.inverse() * truth.rotation)
        .angle()
        .to_degrees();
    eprintln!(
        "initial pose at keyframe frame {frame}: state {:?}, centre error {before:.4} -> \
         {after:.4} map units, rotation error 0.500 -> {rot_after:.3} deg",
        first.state
    );
    assert_eq!(
        first.state,
        FrameState::Ok,
        "the first frame is not tracked"
    );
    assert!(
        after < 0.5 * before,
        "the first frame did not move towards the truth"
    );
    assert!(rot_after < 0.25);
    // Only before the first frame.
    let err = slam.set_initial_pose(&placed).unwrap_err();
    assert!(matches!(err, Error::InvalidState(_)), "{err}");
    let next = push_at(
        &mut slam,
        &f.seq,
        frame + 1,
        redrive_time(f, frame, frame + 1),
    )
    .unwrap();
    assert_ne!(next.state, FrameState::Lost);
}

#[test]
fn frames_after_a_load_need_later_timestamps_and_a_bad_one_changes_nothing() {
    let f = fixture();
    let mut slam = Slam::load_session(&f.session(), f.localisation_config()).unwrap();
    let old = f.seq.frame(SAVED - 1).unwrap();
    let (w, h) = old.image.dimensions();
    let view = ImageView::packed(w, h, PixelFormat::Rgb8, old.image.as_raw());
    let err = slam.push_frame(&view, old.timestamp, None).unwrap_err();
    assert!(err.to_string().contains("not after"), "{err}");
    let err = slam
        .push_frame(
            &view,
            Timestamp::from_nanos(old.timestamp.nanos() - 1),
            None,
        )
        .unwrap_err();
    assert!(matches!(err, Error::InvalidInput { .. }), "{err}");
    assert_eq!(slam.trajectory().len(), SAVED);
    let r = push(&mut slam, &f.seq, SAVED).unwrap();
    assert_eq!(r.frame_id, SAVED as u64);
    assert_ne!(r.state, FrameState::Lost);
}

#[test]
fn broken_sessions_are_refused_naming_the_file() {
    let f = fixture();
    let load = |dir: &Path| Slam::load_session(dir, f.config.clone());
    let expect = |dir: &Path, file: &str| -> Error {
        let err = load(dir).expect_err("a broken session loaded");
        assert!(
            matches!(err, Error::Parse { .. } | Error::Io { .. }),
            "{file}: {err}"
        );
        assert!(err.to_string().contains(file), "{file}: {err}");
        err
    };

    let truncate = |path: &Path| {
        let bytes = std::fs::read(path).unwrap();
        std::fs::write(path, &bytes[..bytes.len() / 2]).unwrap();
    };
    let (_t1, d) = f.copy();
    truncate(&d.join("map.ply"));
    expect(&d, "map.ply");

    let (_t2, d) = f.copy();
    let kf = std::fs::read_dir(d.join("keyframes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .max()
        .unwrap();
    truncate(&kf);
    expect(&d, kf.file_name().unwrap().to_str().unwrap());

    let (_t3, d) = f.copy();
    std::fs::remove_file(d.join("session.toml")).unwrap();
    let err = expect(&d, "session.toml");
    assert!(err.to_string().contains("manifest"), "{err}");

    // A malformed text line is reported with its line number.
    let (_t4, d) = f.copy();
    let p = d.join("keyframes.txt");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[2] = "1 2 three";
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
    let err = expect(&d, "keyframes.txt");
    assert!(matches!(err, Error::Parse { line: 3, .. }), "{err}");

    // A changed byte that keeps the size is found by the checksum.
    let (_t5, d) = f.copy();
    let p = d.join("tracks.bin");
    let mut bytes = std::fs::read(&p).unwrap();
    let at = bytes.len() - 3;
    bytes[at] ^= 0x40;
    std::fs::write(&p, bytes).unwrap();
    let err = expect(&d, "tracks.bin");
    assert!(err.to_string().contains("checksum"), "{err}");

    // Another camera, or another mapping resolution, is refused; other changes are allowed.
    let mut other = f.config.clone();
    other.camera.fx += 1.0;
    let err = Slam::load_session(&f.session(), other).unwrap_err();
    assert!(
        matches!(err, Error::InvalidInput { .. }) && err.to_string().contains("camera"),
        "{err}"
    );
    let mut other = f.config.clone();
    other.frame.mapping_scale = 0.5;
    let err = Slam::load_session(&f.session(), other).unwrap_err();
    assert!(err.to_string().contains("frame.mapping_scale"), "{err}");
    let mut other = f.config.clone();
    other.tracking.max_iterations += 2;
    other.mapping.iterations_per_keyframe = 10;
    other.runtime.seed = 7;
    assert!(Slam::load_session(&f.session(), other).is_ok());

    // Saving over a folder holding other things is refused; the session is untouched.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("notes.txt"), "mine").unwrap();
    let mut slam = load(&f.session()).unwrap();
    let err = slam.save_session(tmp.path()).unwrap_err();
    assert!(err.to_string().contains("not replacing"), "{err}");
    assert!(tmp.path().join("notes.txt").is_file());
    // Saving over a session replaces it completely, leaving no staging folder behind.
    let (t6, d) = f.copy();
    slam.save_session(&d).unwrap();
    let names: Vec<_> = std::fs::read_dir(t6.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, [std::ffi::OsString::from("copy")]);
    assert!(load(&d).is_ok());
}

/// 64-bit FNV-1a, 16 hex digits (the session manifest's checksum and configuration hash).
fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

#[test]
fn a_session_written_before_a_config_key_existed_still_loads() {
    // An older build wrote config.toml without the keys added since; its manifest's hash and
    // checksum are those of the file as written. Loading re-serialises the file with the new
    // keys' defaults, which must not count as a changed file.
    let f = fixture();
    let (_t, d) = f.copy();
    let path = d.join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let old: String = text
        .lines()
        .filter(|l| {
            !l.starts_with("densify_min_opacity") && !l.starts_with("final_refinement_densify")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(old.len() < text.len(), "the keys were not in config.toml");
    std::fs::write(&path, &old).unwrap();
    let manifest_path = d.join("session.toml");
    let mut manifest: toml::Table =
        toml::from_str(&std::fs::read_to_string(&manifest_path).unwrap()).unwrap();
    manifest.insert("config_hash".into(), fnv1a64(old.as_bytes()).into());
    let files = manifest["files"].as_array_mut().unwrap();
    let record = files
        .iter_mut()
        .find(|r| r["name"].as_str() == Some("config.toml"))
        .unwrap()
        .as_table_mut()
        .unwrap();
    record.insert("bytes".into(), (old.len() as i64).into());
    record.insert("fnv1a64".into(), fnv1a64(old.as_bytes()).into());
    std::fs::write(&manifest_path, toml::to_string(&manifest).unwrap()).unwrap();
    let slam = Slam::load_session(&d, f.config.clone()).expect("an older session loads");
    assert_eq!(slam.keyframes().len(), f.keyframes_at_save.len());
}

#[test]
fn asynchronous_mapping_saves_from_the_mapper_thread() {
    let f = fixture();
    let mut config = f.config.clone();
    config.runtime.deterministic = false;
    config.runtime.async_mapping = true;
    let mut slam = Slam::load_session(&f.session(), config.clone()).unwrap();
    for i in SAVED..SAVED + 2 {
        assert_ne!(push(&mut slam, &f.seq, i).unwrap().state, FrameState::Lost);
    }
    // The save waits for the mapper thread and writes its keyframes there.
    let dir = tempfile::tempdir().unwrap();
    slam.save_session(&dir.path().join("s")).unwrap();
    let keyframes = slam.keyframes();
    let map = map_bytes(&slam);
    let again = Slam::load_session(&dir.path().join("s"), config).unwrap();
    assert_eq!(again.keyframes().len(), keyframes.len());
    assert_eq!(map_bytes(&again), map);
    assert_eq!(again.trajectory().len(), SAVED + 2);
}

/// A stopping process bounds its wait for the mapper: `finish_within` cuts the keyframe being
/// mapped short (its bundle adjustment ends at its next iteration), and the instance goes on
/// mapping normally afterwards.
#[test]
fn finish_within_cuts_the_keyframe_in_flight_short() {
    let f = fixture();
    let mut config = f.config.clone();
    config.runtime.deterministic = false;
    config.runtime.async_mapping = true;
    let mut slam = Slam::load_session(&f.session(), config).unwrap();
    let mut cut = false;
    for i in SAVED..SAVED + MORE {
        push(&mut slam, &f.seq, i).unwrap();
        if slam.status().mapper_busy && slam.finish_within(std::time::Duration::ZERO).unwrap() {
            cut = true;
            break;
        }
    }
    assert!(cut, "no keyframe was in flight to cut short");
    assert!(!slam.status().mapper_busy);
    assert!(
        !slam.finish_within(std::time::Duration::ZERO).unwrap(),
        "nothing left to cut"
    );
    // The flag is down again: the next keyframes map in full.
    let before = slam.status().keyframes_mapped;
    let next = slam.trajectory().len();
    for i in next..(next + 3).min(SAVED + MORE) {
        push(&mut slam, &f.seq, i).unwrap();
    }
    slam.finish().unwrap();
    assert!(slam.status().keyframes_mapped >= before);
}
