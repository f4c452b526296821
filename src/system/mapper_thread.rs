//! The mapper, inline or on a thread of its own, behind one handle.
//!
//! Inline (deterministic mode, `opengs run`): a submitted keyframe is mapped at once in the
//! caller's thread. Asynchronous (live use): the mapper owns a thread; a keyframe is sent over a
//! channel and the result (a new immutable map snapshot and the refined keyframe poses) is picked
//! up by the next [`MapperHandle::poll`]: the tracker never waits for mapping and never holds a
//! lock on the map. At most one keyframe is in flight (the keyframe policy refuses new ones
//! while the mapper is busy), so the channel never grows.
//!
//! [`MapperHandle::with_mapper`] runs a read-only function on the mapper where it lives (inline,
//! or in its thread after the keyframes sent before it): a session is written from the
//! mapper's own keyframes, without copying their images across threads.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::error::{Error, Result};
use crate::gaussians::{GaussianMap, SceneScale};
use crate::geometry::Se3;
use crate::geometry::gauge::GaugeChange;
use crate::mapping::ba::{ColourRefinementConfig, ColourRefinementReport};
use crate::mapping::mapper::{KeyframePose, Mapper, MapperConfig, MapperReport, NewKeyframe};
use crate::pointmap::Landmarks;
use crate::render::Rasterizer;

/// What the mapper hands back after a keyframe.
pub(crate) struct MapperDone {
    pub report: MapperReport,
    pub snapshot: Arc<GaussianMap>,
    /// The window's tracks triangulated after the bundle adjustment.
    pub landmarks: Arc<Landmarks>,
    pub background: [f32; 3],
    /// (frame id, refined T_cw) of the window's keyframes.
    pub keyframe_poses: Vec<(u64, Se3)>,
    /// Every stored keyframe.
    pub keyframe_poses_full: Vec<KeyframePose>,
    /// How much the keyframe store holds.
    pub store: crate::mapping::keyframes::StoreFootprint,
}

fn done_of(mapper: &Mapper, report: MapperReport) -> Result<MapperDone> {
    let full = mapper.keyframes();
    Ok(MapperDone {
        report,
        snapshot: mapper.snapshot(),
        landmarks: Arc::new(mapper.landmarks()?),
        background: mapper.background(),
        keyframe_poses: full
            .iter()
            .filter(|k| k.in_window)
            .map(|k| (k.frame_id, k.t_cw))
            .collect(),
        keyframe_poses_full: full,
        store: mapper.store_footprint(),
    })
}

/// A read-only function run on the mapper (it sends its own result back).
type MapperJob = Box<dyn FnOnce(&Mapper) + Send>;

/// A function that changes the mapper (it sends its own result back).
type MapperChange = Box<dyn FnOnce(&mut Mapper) + Send>;

/// What the mapper thread is asked to do, in order.
enum Job {
    Keyframe(Box<NewKeyframe>),
    Run(MapperJob),
    Change(MapperChange),
}

/// The mapper after a gauge change ([`MapperHandle::change_gauge`]).
pub(crate) struct GaugeDone {
    pub snapshot: Arc<GaussianMap>,
    /// The landmarks in the new gauge.
    pub landmarks: Arc<Landmarks>,
    /// Every stored keyframe, in the new gauge.
    pub keyframe_poses_full: Vec<KeyframePose>,
}

/// The mapper after its final colour refinement ([`MapperHandle::refine_colours`]).
pub(crate) struct RefinementDone {
    pub report: ColourRefinementReport,
    pub snapshot: Arc<GaussianMap>,
    /// The refinement's renders (`None`: the mapper's rasterizer does not count).
    pub renders: Option<crate::render::RenderCounters>,
}

enum Mode {
    Inline(Box<Mapper>),
    Async {
        jobs: Option<Sender<Job>>,
        results: Receiver<Result<MapperDone>>,
        thread: Option<JoinHandle<()>>,
        in_flight: usize,
    },
    /// Only while switching from inline to asynchronous.
    Switching,
}

pub(crate) struct MapperHandle {
    mode: Mode,
    go_async: bool,
    ready: Vec<Result<MapperDone>>,
    window_len: usize,
    /// The frame of the keyframe submitted last.
    last_submitted: Option<u64>,
    /// The mapper's bundle-adjustment cut-short flag ([`Self::wait_idle_within`]).
    cut_short: Arc<AtomicBool>,
}

/// The initial map (always built synchronously: nothing can be tracked before it exists).
pub(crate) struct InitDone {
    pub report: MapperReport,
    pub snapshot: Arc<GaussianMap>,
    pub landmarks: Arc<Landmarks>,
    pub background: [f32; 3],
    pub keyframe_poses_full: Vec<KeyframePose>,
}

impl InitDone {
    /// Refined pose of the keyframe made from `frame_id`.
    pub fn pose_of(&self, frame_id: u64) -> Option<Se3> {
        self.keyframe_poses_full
            .iter()
            .find(|k| k.frame_id == frame_id)
            .map(|k| k.t_cw)
    }
}

impl MapperHandle {
    /// A mapper; with `asynchronous` it moves to its own thread once the map is initialised.
    pub fn new(
        config: MapperConfig,
        scale: SceneScale,
        raster: Box<dyn Rasterizer>,
        asynchronous: bool,
    ) -> Result<Self> {
        let mapper = Mapper::new(config, scale, raster)?;
        Ok(Self {
            cut_short: mapper.cut_short_flag(),
            mode: Mode::Inline(Box::new(mapper)),
            go_async: asynchronous,
            ready: Vec::new(),
            window_len: 0,
            last_submitted: None,
        })
    }

    /// A handle for a mapper restored from a session (already initialised): with
    /// `asynchronous` it moves to its own thread at once.
    pub fn restored(mapper: Mapper, asynchronous: bool) -> Result<Self> {
        let window_len = mapper.window_len();
        let mut handle = Self {
            cut_short: mapper.cut_short_flag(),
            mode: Mode::Inline(Box::new(mapper)),
            go_async: asynchronous,
            ready: Vec::new(),
            window_len,
            last_submitted: None,
        };
        if asynchronous {
            handle.start_thread()?;
        }
        Ok(handle)
    }

    pub fn initialise(
        &mut self,
        first: NewKeyframe,
        second: NewKeyframe,
        points: Vec<[f32; 3]>,
        colors: Vec<[f32; 3]>,
        confidences: Vec<f32>,
    ) -> Result<InitDone> {
        let Mode::Inline(mapper) = &mut self.mode else {
            return Err(Error::InvalidState("mapper: already running".into()));
        };
        let report = mapper.initialise(first, second, &points, &colors, &confidences)?;
        let d = done_of(mapper, report)?;
        self.window_len = mapper.window_len();
        if self.go_async {
            self.start_thread()?;
        }
        Ok(InitDone {
            report: d.report,
            snapshot: d.snapshot,
            landmarks: d.landmarks,
            background: d.background,
            keyframe_poses_full: d.keyframe_poses_full,
        })
    }

    fn start_thread(&mut self) -> Result<()> {
        let Mode::Inline(mut mapper) = std::mem::replace(&mut self.mode, Mode::Switching) else {
            return Err(Error::InvalidState("mapper: already asynchronous".into()));
        };
        let (job_tx, job_rx) = channel::<Job>();
        let (res_tx, res_rx) = channel::<Result<MapperDone>>();
        let thread = std::thread::Builder::new()
            .name("opengs-mapper".into())
            .spawn(move || {
                while let Ok(job) = job_rx.recv() {
                    let kf = match job {
                        Job::Keyframe(kf) => *kf,
                        Job::Run(f) => {
                            // A panic drops the function's reply channel: its caller sees an
                            // error, and the mapper, only read, is as it was.
                            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                f(&mapper)
                            }));
                            continue;
                        }
                        Job::Change(f) => {
                            // A panic drops the reply channel: the caller sees an error (the
                            // changes validate before they write, so none is expected).
                            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                f(&mut mapper)
                            }));
                            continue;
                        }
                    };
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        mapper
                            .add_keyframe(kf)
                            .and_then(|rep| done_of(&mapper, rep))
                    }))
                    .unwrap_or_else(|_| {
                        Err(Error::InvalidState(
                            "the mapper panicked on a keyframe".into(),
                        ))
                    });
                    if res_tx.send(r).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| Error::InvalidState(format!("cannot start the mapper thread: {e}")))?;
        self.mode = Mode::Async {
            jobs: Some(job_tx),
            results: res_rx,
            thread: Some(thread),
            in_flight: 0,
        };
        Ok(())
    }

    /// Maps `kf` now (inline) or hands it to the mapper thread.
    pub fn submit(&mut self, kf: NewKeyframe) -> Result<()> {
        self.last_submitted = Some(kf.frame_id);
        match &mut self.mode {
            Mode::Inline(mapper) => {
                let r = mapper.add_keyframe(kf).and_then(|rep| done_of(mapper, rep));
                self.window_len = mapper.window_len();
                self.ready.push(r);
                Ok(())
            }
            Mode::Async {
                jobs, in_flight, ..
            } => {
                jobs.as_ref()
                    .and_then(|j| j.send(Job::Keyframe(Box::new(kf))).ok())
                    .ok_or_else(|| Error::InvalidState("the mapper thread has stopped".into()))?;
                *in_flight += 1;
                Ok(())
            }
            Mode::Switching => Err(Error::InvalidState("mapper: switching modes".into())),
        }
    }

    /// Runs `f` on the mapper (inline, or in the mapper thread after the keyframes submitted
    /// before) and returns its result.
    pub fn with_mapper<R: Send + 'static>(
        &mut self,
        f: impl FnOnce(&Mapper) -> R + Send + 'static,
    ) -> Result<R> {
        match &mut self.mode {
            Mode::Inline(mapper) => Ok(f(mapper)),
            Mode::Async { jobs, .. } => {
                let (tx, rx) = channel::<R>();
                let job: MapperJob = Box::new(move |m: &Mapper| {
                    let _ = tx.send(f(m));
                });
                let stopped = || Error::InvalidState("the mapper thread has stopped".into());
                jobs.as_ref()
                    .and_then(|j| j.send(Job::Run(job)).ok())
                    .ok_or_else(stopped)?;
                rx.recv().map_err(|_| {
                    Error::InvalidState("the mapper thread failed while reading the map".into())
                })
            }
            Mode::Switching => Err(Error::InvalidState("mapper: switching modes".into())),
        }
    }

    /// Moves the mapper into a new gauge ([`Mapper::change_gauge`]) and returns its new
    /// snapshot and keyframes. Only while no keyframe is in flight and no result waits to be
    /// polled: those would be in the old gauge.
    ///
    /// # Errors
    /// [`Error::InvalidState`] while busy or with results pending, or when the mapper thread has
    /// stopped; the mapper's own errors (nothing changed then).
    pub fn change_gauge(
        &mut self,
        gauge: GaugeChange,
        config: MapperConfig,
        scale: SceneScale,
    ) -> Result<GaugeDone> {
        if self.busy() || !self.ready.is_empty() {
            return Err(Error::InvalidState(
                "mapper: a gauge change waits until no keyframe is in flight".into(),
            ));
        }
        self.change(move |m: &mut Mapper| -> Result<GaugeDone> {
            m.change_gauge(&gauge, config, scale)?;
            Ok(GaugeDone {
                snapshot: m.snapshot(),
                landmarks: Arc::new(m.landmarks()?),
                keyframe_poses_full: m.keyframes(),
            })
        })
    }

    /// Runs the final colour refinement on the mapper ([`Mapper::refine_colours`]) and returns
    /// its report, the refined snapshot and what it rendered. Only while no keyframe is in flight and no result
    /// waits to be polled (call after [`MapperHandle::wait_idle`] and a poll).
    ///
    /// # Errors
    /// [`Error::InvalidState`] while busy or with results pending, or when the mapper thread has
    /// stopped; the refinement's own errors.
    pub fn refine_colours(&mut self, config: ColourRefinementConfig) -> Result<RefinementDone> {
        if self.busy() || !self.ready.is_empty() {
            return Err(Error::InvalidState(
                "mapper: the colour refinement waits until no keyframe is in flight".into(),
            ));
        }
        self.change(move |m: &mut Mapper| {
            let before = m.render_counters();
            let report = m.refine_colours(&config)?;
            let renders = match (before, m.render_counters()) {
                (Some(a), Some(b)) => Some(b - a),
                _ => None,
            };
            Ok(RefinementDone {
                report,
                snapshot: m.snapshot(),
                renders,
            })
        })
    }

    /// Runs `change` on the mapper where it lives (inline, or as the mapper thread's next job)
    /// and returns its result.
    fn change<R: Send + 'static>(
        &mut self,
        change: impl FnOnce(&mut Mapper) -> Result<R> + Send + 'static,
    ) -> Result<R> {
        match &mut self.mode {
            Mode::Inline(mapper) => change(mapper),
            Mode::Async { jobs, .. } => {
                let (tx, rx) = channel::<Result<R>>();
                let job: MapperChange = Box::new(move |m: &mut Mapper| {
                    let _ = tx.send(change(m));
                });
                jobs.as_ref()
                    .and_then(|j| j.send(Job::Change(job)).ok())
                    .ok_or_else(|| Error::InvalidState("the mapper thread has stopped".into()))?;
                rx.recv().map_err(|_| {
                    Error::InvalidState("the mapper thread failed while changing the map".into())
                })?
            }
            Mode::Switching => Err(Error::InvalidState("mapper: switching modes".into())),
        }
    }

    /// Results finished since the last call, oldest first.
    pub fn poll(&mut self) -> Vec<Result<MapperDone>> {
        if let Mode::Async {
            results, in_flight, ..
        } = &mut self.mode
        {
            while let Ok(r) = results.try_recv() {
                *in_flight = in_flight.saturating_sub(1);
                self.ready.push(r);
            }
        }
        let out = std::mem::take(&mut self.ready);
        for d in out.iter().flatten() {
            self.window_len = d.keyframe_poses.len();
        }
        out
    }

    /// Blocks until no keyframe is in flight; the results stay queued for [`Self::poll`].
    pub fn wait_idle(&mut self) -> Result<()> {
        if let Mode::Async {
            results, in_flight, ..
        } = &mut self.mode
        {
            while *in_flight > 0 {
                let r = results
                    .recv()
                    .map_err(|_| Error::InvalidState("the mapper thread has stopped".into()))?;
                *in_flight -= 1;
                self.ready.push(r);
            }
        }
        Ok(())
    }

    /// [`Self::wait_idle`] with patience: once `patience` has passed, the keyframe in flight has
    /// its bundle adjustment cut short before its next iteration (the keyframe stays, with the
    /// pose and map the iterations so far gave it). Returns whether it had to.
    pub fn wait_idle_within(&mut self, patience: Duration) -> Result<bool> {
        let Mode::Async {
            results, in_flight, ..
        } = &mut self.mode
        else {
            return Ok(false);
        };
        let deadline = Instant::now() + patience;
        let mut cut = false;
        let stopped = || Error::InvalidState("the mapper thread has stopped".into());
        while *in_flight > 0 {
            let r = if cut {
                results.recv().map_err(|_| stopped())?
            } else {
                match results.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                    Ok(r) => r,
                    Err(RecvTimeoutError::Timeout) => {
                        self.cut_short.store(true, Ordering::Relaxed);
                        cut = true;
                        continue;
                    }
                    Err(RecvTimeoutError::Disconnected) => return Err(stopped()),
                }
            };
            *in_flight -= 1;
            self.ready.push(r);
        }
        self.cut_short.store(false, Ordering::Relaxed);
        Ok(cut)
    }

    /// Whether a keyframe is being mapped now.
    pub fn busy(&self) -> bool {
        matches!(self.mode, Mode::Async { in_flight, .. } if in_flight > 0)
    }

    /// Whether keyframes are mapped in the caller's thread.
    pub fn is_inline(&self) -> bool {
        matches!(self.mode, Mode::Inline(_))
    }

    /// The frame of the keyframe being mapped now (asynchronous mode), if any.
    pub fn mapping_frame(&self) -> Option<u64> {
        self.last_submitted.filter(|_| self.busy())
    }

    /// Keyframes in the window after the last finished step.
    pub fn window_len(&self) -> usize {
        self.window_len
    }
}

impl Drop for MapperHandle {
    fn drop(&mut self) {
        if let Mode::Async { jobs, thread, .. } = &mut self.mode {
            // Closing the channel ends the thread's loop after its current keyframe.
            drop(jobs.take());
            if let Some(t) = thread.take() {
                let _ = t.join();
            }
        }
    }
}
