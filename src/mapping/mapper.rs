//! The mapper: what happens when the tracker hands over a keyframe (paper sec. III-C/D).
//!
//! Per keyframe, in order:
//! 1. adaptive learning rate (eq. 13): the rotation to the previous keyframe rewinds the
//!    position-lr counter of the bundle adjustment ([`super::lr`]);
//! 2. the keyframe joins the window (eviction by overlap coefficient and distance, [`super::keyframes`]);
//! 3. new geometry in map scale: the persistent tracks seen by the window's keyframes are
//!    triangulated with the window's (map-scale) poses ([`super::triangulate`]) and the new
//!    points, expressed in the new keyframe's camera, go through the insertion policy
//!    ([`super::insertion`]: only what the map does not explain, voxel-subsampled, under the
//!    budget); a keyframe that brings dense points of a dense source gets them in map units by
//!    a per-keyframe robust fit against the map's rendered depth ([`super::dense`]) and through
//!    the same policy (instead of the depth fill);
//! 4. local-window bundle adjustment ([`super::ba`]): the initial BA when the window first
//!    fills, the per-keyframe schedule otherwise; then, with sky masks on, the keyframe's sky
//!    mask from the map as the BA left it ([`super::sky::heuristic_sky_mask`]), which the
//!    following BAs' sky term uses;
//! 5. the refined poses and exposures go back to the keyframe store; the map snapshot is what
//!    the tracker renders next;
//! 6. with a known camera height (`road_plane` set), the keyframe's road plane is fitted to the
//!    window's tracks triangulated with the refined poses ([`super::road_plane`]) and reported;
//!    the system's metric-scale estimator decides from it ([`super::metric_scale`]), and a gauge
//!    change comes back as [`Mapper::change_gauge`].
//!
//! Initialisation ([`Mapper::initialise`]) takes two keyframes and the points triangulated
//! between them (already normalised so that the first keyframe's median depth is 1) and fits the
//! initial map for the configured number of iterations with the first keyframe fixed.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Instant;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::{BudgetGate, GaussianMap, MapBudget, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::render::{Camera, Rasterizer, RenderOutput};

use super::ba::{
    BaConfig, BaRun, BaView, ColourRefinementConfig, ColourRefinementReport, LocalBundleAdjuster,
    PoseTrustConfig, ViewState,
};
use super::dense::{DenseCandidates, DenseInsertionConfig};
use super::densify::DensifyReport;
use super::depth_fill::{DepthFillConfig, fill_depth};
use super::insertion::{InsertionConfig, MapView};
use super::keyframes::{Keyframe, KeyframeId, KeyframeStore, KeyframeStoreConfig};
use super::lr::{AdaptiveLr, AdaptiveLrConfig};
use super::road_plane::{
    RoadPlane, RoadPlaneConfig, RoadPlaneRefusal, fit_road_plane, road_candidates_from_points,
};
use super::scale::ScaleEstimate;
use super::sky::{SkyConfig, heuristic_sky_mask};
use super::triangulate::{TrackObservation, TriangulationConfig};
use super::window::Visibility;

/// Everything the mapper is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct MapperConfig {
    /// Bundle adjustment (iterations, pose window, lrs, densify/prune, background).
    pub ba: BaConfig,
    /// Insertion policy.
    pub insertion: InsertionConfig,
    /// Multi-view triangulation of persistent tracks.
    pub triangulation: TriangulationConfig,
    /// The keyframe store and window.
    pub store: KeyframeStoreConfig,
    /// Adaptive learning rate (eq. 13); `None` switches it off.
    pub adaptive_lr: Option<AdaptiveLrConfig>,
    /// Map budget.
    pub budget: MapBudget,
    /// Iterations fitting the initial map.
    pub init_iterations: usize,
    /// Dense candidates interpolated from the sparse points of each keyframe; `None`: sparse
    /// points only. Not used for a keyframe that brings dense points of its own.
    pub depth_fill: Option<DepthFillConfig>,
    /// A dense source's points (per-keyframe scale fit, [`super::dense`]).
    pub dense: DenseInsertionConfig,
    /// Sky masks for the bundle adjustment's sky term, by the heuristic of
    /// [`super::sky::heuristic_sky_mask`] on each keyframe after its insertion; `None`: no sky
    /// masks (the background colour still learns where the map is transparent).
    pub sky_mask: Option<SkyConfig>,
    /// The road plane fitted at each keyframe after its BA (for the metric scale from the
    /// camera's height, [`super::metric_scale`]); `None`: not fitted.
    pub road_plane: Option<RoadPlaneSetup>,
    /// Triangulate the window's tracks after each BA for the tracker
    /// ([`Mapper::landmarks`]; the system's `tracking.landmarks`). Off: no landmarks are made.
    pub landmarks: bool,
}

/// How the mapper fits each keyframe's road plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadPlaneSetup {
    /// The fit's thresholds.
    pub fit: RoadPlaneConfig,
    /// The camera's up direction in its own axes.
    pub up_c: [f64; 3],
}

/// One keyframe's road plane, or why there is none.
pub type RoadPlaneOutcome = std::result::Result<RoadPlane, RoadPlaneRefusal>;

impl MapperConfig {
    /// Reference values in `scale`'s units.
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            ba: BaConfig::reference(scale),
            insertion: InsertionConfig::default(),
            // A 5 % relative depth sigma at confidence 0.5: one keyframe step of a forward-moving
            // camera at 320x192 gives ~4 % (the 1 % default suits wide baselines only).
            triangulation: TriangulationConfig {
                min_depth: scale.near_plane() as f64,
                target_relative_sigma: 0.05,
                ..TriangulationConfig::default()
            },
            store: KeyframeStoreConfig::default(),
            adaptive_lr: Some(AdaptiveLrConfig::default()),
            budget: MapBudget::default(),
            init_iterations: 1050,
            depth_fill: Some(DepthFillConfig::default()),
            dense: DenseInsertionConfig::default(),
            // Off: measured on the synthetic street it cost accuracy (README, "Sky masks").
            sky_mask: None,
            road_plane: None,
            landmarks: false,
        }
    }

    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.ba.validate()?;
        self.insertion.validate()?;
        self.triangulation.validate()?;
        self.store.validate()?;
        self.dense.validate()?;
        if let Some(sky) = &self.sky_mask {
            sky.validate()?;
        }
        if let Some(r) = &self.road_plane {
            r.fit.validate()?;
        }
        if let Some(lr) = &self.adaptive_lr {
            lr.validate()?;
        }
        if let Some(f) = &self.depth_fill {
            f.validate()?;
        }
        if self.init_iterations == 0 {
            return Err(Error::invalid("mapper.init_iterations", "must be > 0"));
        }
        Ok(())
    }
}

/// A keyframe as the tracker hands it over.
#[derive(Debug, Clone)]
pub struct NewKeyframe {
    /// The frame it is made from.
    pub frame_id: u64,
    /// Its timestamp.
    pub timestamp: Timestamp,
    /// Tracked camera-from-world pose (map units).
    pub t_cw: Se3,
    /// Tracked exposure `(a, b)`.
    pub exposure: Exposure,
    /// The frame at the mapping resolution, RGB.
    pub image: ImageF32,
    /// Intrinsics of `image`.
    pub intrinsics: Intrinsics,
    /// The caller's mask at the mapping resolution (1 = use), if any.
    pub mask: Option<ImageF32>,
    /// Persistent track observations in this frame, pixels of `image`.
    pub observations: Vec<(u64, [f64; 2])>,
    /// Dense points of this frame from a dense source (in its camera, the source's units).
    pub dense: Option<DenseCandidates>,
}

/// What a mapper step's bundle adjustment did ([`MapperReport`] carries it on).
#[derive(Debug, Clone, Copy, Default)]
struct BaSummary {
    iterations: usize,
    loss: (f64, f64),
    densify_s: f64,
    densify: DensifyReport,
    covisibility_pruned: usize,
}

impl BaSummary {
    /// The step's stage times from its marks (start, before the BA, after it, end).
    fn stages(&self, marks: [stages::Mark; 4]) -> MapperStages {
        let [m0, m1, m_ba, m2] = marks;
        MapperStages::from_marks(m0, m1, m_ba, m2, self.densify_s, self.iterations)
    }
}

/// What one mapper step did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapperReport {
    /// Keyframe id made.
    pub keyframe_id: KeyframeId,
    /// Tracks triangulated.
    pub triangulated: usize,
    /// Gaussians inserted.
    pub inserted: usize,
    /// Gaussians removed by coarsening to stay in budget.
    pub coarsened: usize,
    /// The per-keyframe scale fit of the keyframe's dense points (`None` without them).
    pub dense_scale: Option<ScaleEstimate>,
    /// Gaussians inserted from the dense points (included in `inserted`).
    pub dense_inserted: usize,
    /// Pixels of the keyframe's sky mask (`None` without sky masks).
    pub sky_pixels: Option<usize>,
    /// (frame id, road plane) of the keyframes this step made, when road planes are fitted.
    pub road_planes: Vec<(u64, RoadPlaneOutcome)>,
    /// BA iterations run.
    pub iterations: usize,
    /// BA loss at start and end.
    pub loss: (f64, f64),
    /// The BA's densification and pruning (clones, splits, prunes, refusals by the budget).
    pub densify: DensifyReport,
    /// Gaussians the covisibility prune removed after the BA.
    pub covisibility_pruned: usize,
    /// Map size after the step.
    pub gaussians: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// That time and the renders per stage.
    pub stages: MapperStages,
}

/// The mapper's counters and flags that a saved session carries (with the map, the keyframes
/// and the track observations: [`MapperState`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapperCounters {
    /// The id the next keyframe gets.
    pub next_keyframe_id: Option<KeyframeId>,
    /// Whether the store switched to the post-initialisation eviction cut-off.
    pub store_initialised: bool,
    /// Whether the initial BA (window first full) has run.
    pub initial_ba_done: bool,
    /// The keyframe whose pose and exposure the BA never moves (the gauge).
    pub fixed_keyframe: Option<KeyframeId>,
    /// The BA's iteration counter (position-lr and densification schedules).
    pub ba_iterations: u64,
    /// The learned background colour.
    pub background: [f32; 3],
}

/// Everything [`Mapper::restore`] needs to continue a saved mapper.
///
/// Not part of it (so a restored mapper is close to, not bit-identical with, the one saved):
/// the Gaussians' Adam moments and densification statistics (they restart from zero, as for
/// newly inserted Gaussians), the background's Adam moments, and the random generators of the
/// BA and of the keyframe store (re-seeded from the config).
#[derive(Debug, Clone)]
pub struct MapperState {
    /// The map, bookkeeping (`created_by_keyframe`, `observation_count`) included.
    pub map: GaussianMap,
    /// Every stored keyframe, any order.
    pub keyframes: Vec<Keyframe>,
    /// The window members, newest first.
    pub window: Vec<KeyframeId>,
    /// The stored keyframes' track observations, in the mapper's order.
    pub observations: Vec<TrackObservation>,
    /// Counters and flags.
    pub counters: MapperCounters,
    /// The archived keyframes, increasing ids (all older than the stored ones).
    pub archive: Vec<crate::mapping::keyframes::ArchivedKeyframe>,
}

/// A stored keyframe as [`Mapper::keyframes`] lists it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframePose {
    /// The keyframe's id.
    pub keyframe_id: KeyframeId,
    /// The frame it was made from.
    pub frame_id: u64,
    /// That frame's time.
    pub timestamp: Timestamp,
    /// Its current (mapping-refined) camera-from-world pose.
    pub t_cw: Se3,
    /// Whether it is in the local window.
    pub in_window: bool,
}

/// The mapper (module docs).
pub struct Mapper {
    config: MapperConfig,
    scale: SceneScale,
    map: GaussianMap,
    store: KeyframeStore,
    ba: LocalBundleAdjuster,
    lr: Option<AdaptiveLr>,
    gate: BudgetGate,
    raster: Box<dyn Rasterizer>,
    /// Every observation of the stored keyframes (pruned with them).
    observations: Vec<TrackObservation>,
    initial_ba_done: bool,
    fixed_keyframe: Option<KeyframeId>,
    render: Option<RenderOutput>,
}

impl std::fmt::Debug for Mapper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mapper")
            .field("gaussians", &self.map.len())
            .field("keyframes", &self.store.len())
            .finish_non_exhaustive()
    }
}

impl Mapper {
    /// An empty mapper with its own rasterizer instance.
    pub fn new(
        config: MapperConfig,
        scale: SceneScale,
        raster: Box<dyn Rasterizer>,
    ) -> Result<Self> {
        config.validate()?;
        let lr = match &config.adaptive_lr {
            Some(c) => Some(AdaptiveLr::new(config.ba.position_schedule, *c)?),
            None => None,
        };
        Ok(Self {
            ba: LocalBundleAdjuster::new(config.ba.clone(), 0)?,
            store: KeyframeStore::new(config.store)?,
            gate: BudgetGate::new(config.budget).with_extra_bytes(extra_bytes_per_gaussian()),
            config,
            scale,
            map: GaussianMap::new(),
            lr,
            raster,
            observations: Vec::new(),
            initial_ba_done: false,
            fixed_keyframe: None,
            render: None,
        })
    }

    /// A mapper continuing from `state` (a saved session) with `config` and `scale`: the map, the
    /// keyframe store (window order, poses, exposures, images, masks, observations), the counters
    /// and the background are restored, and the window's visibility sets are rebuilt by
    /// rendering the map at each member's pose, as after every mapping step. See
    /// [`MapperState`] for what is not restored.
    ///
    /// # Errors
    /// The config's validation errors; [`Error::InvalidInput`] for an invalid map, keyframe
    /// store or counters (a keyframe whose image does not have the size its intrinsics say, a
    /// track observation of a frame that is no stored keyframe, an iteration counter beyond
    /// [`MAX_RESTORED_ITERATIONS`]); rasterizer errors.
    pub fn restore(
        config: MapperConfig,
        scale: SceneScale,
        raster: Box<dyn Rasterizer>,
        state: MapperState,
    ) -> Result<Self> {
        let mut mapper = Self::new(config, scale, raster)?;
        let MapperState {
            map,
            keyframes,
            window,
            observations,
            counters,
            archive,
        } = state;
        map.validate()?;
        if counters.ba_iterations > MAX_RESTORED_ITERATIONS {
            return Err(Error::invalid(
                "restored mapper iteration counter",
                format!(
                    "{} exceeds {MAX_RESTORED_ITERATIONS}",
                    counters.ba_iterations
                ),
            ));
        }
        let frames: BTreeSet<u64> = keyframes.iter().map(|k| k.frame_id()).collect();
        if let Some(o) = observations.iter().find(|o| !frames.contains(&o.frame_id)) {
            return Err(Error::invalid(
                "restored track observations",
                format!(
                    "track {} is observed in frame {}, which is no stored keyframe",
                    o.track_id, o.frame_id
                ),
            ));
        }
        mapper.store = KeyframeStore::restore(
            mapper.config.store,
            keyframes,
            window,
            counters.store_initialised,
            counters.next_keyframe_id,
        )?;
        mapper.store.restore_archive(archive)?;
        mapper.map = map;
        mapper.observations = observations;
        mapper.initial_ba_done = counters.initial_ba_done;
        mapper.fixed_keyframe = counters.fixed_keyframe;
        mapper.ba.set_iteration_count(counters.ba_iterations);
        if let Some(lr) = mapper.lr.as_mut() {
            // After every mapping step the position-lr counter equals the BA's iteration counter
            // (`add_keyframe` sets the latter from the former, then both count the iterations),
            // and `AdaptiveLr` is only advanced by steps.
            for _ in 0..counters.ba_iterations {
                lr.step();
            }
        }
        mapper.ba.background_mut().set_color(counters.background)?;
        mapper.refresh_window_visibility()?;
        tracing::info!(
            gaussians = mapper.map.len(),
            keyframes = mapper.store.len(),
            window = mapper.store.window_ids().len(),
            "mapper restored"
        );
        Ok(mapper)
    }

    /// The counters and flags a session saves ([`MapperCounters`]).
    pub fn counters(&self) -> MapperCounters {
        MapperCounters {
            next_keyframe_id: self.store.next_id(),
            store_initialised: self.store.is_initialised(),
            initial_ba_done: self.initial_ba_done,
            fixed_keyframe: self.fixed_keyframe,
            ba_iterations: self.ba.iteration_count(),
            background: self.background(),
        }
    }

    /// The keyframe store.
    pub fn store(&self) -> &KeyframeStore {
        &self.store
    }

    /// The stored keyframes' track observations, in the order triangulation reads them.
    pub fn track_observations(&self) -> &[TrackObservation] {
        &self.observations
    }

    /// The map.
    pub fn map(&self) -> &GaussianMap {
        &self.map
    }

    /// A snapshot of the map for the tracker and the API.
    /// The bundle adjustment's cut-short flag ([`LocalBundleAdjuster::cut_short_flag`]).
    pub fn cut_short_flag(&self) -> Arc<std::sync::atomic::AtomicBool> {
        self.ba.cut_short_flag()
    }

    pub fn snapshot(&self) -> Arc<GaussianMap> {
        Arc::new(self.map.clone())
    }

    /// The map's units.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn scale(&self) -> &SceneScale {
        &self.scale
    }

    /// The learned background colour.
    pub fn background(&self) -> [f32; 3] {
        self.ba.background().color()
    }

    /// Every keyframe with its current pose (the archived ones at their pose when archived),
    /// increasing ids.
    pub fn keyframes(&self) -> Vec<KeyframePose> {
        let window: BTreeSet<KeyframeId> = self.store.window_ids().iter().copied().collect();
        let archived = self.store.archive().map(|a| KeyframePose {
            keyframe_id: a.id,
            frame_id: a.frame_id,
            timestamp: a.timestamp,
            t_cw: a.t_cw,
            in_window: false,
        });
        let mut all: Vec<KeyframePose> = archived
            .chain(self.store.iter().map(|k| KeyframePose {
                keyframe_id: k.id(),
                frame_id: k.frame_id(),
                timestamp: k.timestamp(),
                t_cw: *k.t_cw(),
                in_window: window.contains(&k.id()),
            }))
            .collect();
        // The window can hold an old keyframe long after younger ones were archived.
        all.sort_by_key(|k| k.keyframe_id);
        all
    }

    /// How much the keyframe store holds.
    pub fn store_footprint(&self) -> crate::mapping::keyframes::StoreFootprint {
        self.store.footprint()
    }

    /// Number of stored keyframes.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn keyframe_count(&self) -> usize {
        self.store.len()
    }

    /// Window size now.
    pub fn window_len(&self) -> usize {
        self.store.window_ids().len()
    }

    /// Current pose of the keyframe made from `frame_id`.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn keyframe_pose(&self, frame_id: u64) -> Option<Se3> {
        self.store
            .iter()
            .find(|k| k.frame_id() == frame_id)
            .map(|k| *k.t_cw())
    }

    /// Bytes of the map with the optimiser state.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn map_bytes(&self) -> u64 {
        self.gate.bytes_used(&self.map)
    }

    /// Starts the map from two keyframes and `points_c0` (in `first`'s camera, map units) with
    /// their colours and confidences, then fits it for `init_iterations` with `first` fixed.
    pub fn initialise(
        &mut self,
        first: NewKeyframe,
        second: NewKeyframe,
        points_c0: &[[f32; 3]],
        colors: &[[f32; 3]],
        confidences: &[f32],
    ) -> Result<MapperReport> {
        if self.store.len() > 0 {
            return Err(Error::InvalidState("mapper: already initialised".into()));
        }
        let start = Instant::now();
        let mark0 = stages::Mark::now(self.raster.as_ref());
        let id0 = self.push_keyframe(first, None)?;
        let id1 = self.push_keyframe(second, None)?;
        self.fixed_keyframe = Some(id0);
        let kf0 = self
            .store
            .get(id0)
            .ok_or_else(|| Error::InvalidState("mapper: first keyframe missing".into()))?;
        let frame0 = kf0.frame_id();
        let cam0 = Camera::new(*kf0.t_cw(), *kf0.intrinsics());
        let empty = RenderOutput::new(cam0.width(), cam0.height())?;
        let (mut pts, mut cols, mut conf) =
            (points_c0.to_vec(), colors.to_vec(), confidences.to_vec());
        if let Some(fc) = &self.config.depth_fill {
            let filled = fill_depth(kf0.image(), kf0.intrinsics(), points_c0, fc)?;
            pts.extend(filled.points_c);
            cols.extend(filled.colors);
            conf.extend(filled.confidences);
        }
        let inserted = self.insert(frame0, &cam0, &empty, &pts, &cols, &conf, id0)?;
        self.store.set_initialised();
        let mark1 = stages::Mark::now(self.raster.as_ref());
        let ba = self.optimise(self.config.init_iterations, true)?;
        let mark_ba = stages::Mark::now(self.raster.as_ref());
        let sky_pixels = match (self.make_sky_mask(id0)?, self.make_sky_mask(id1)?) {
            (Some(a), Some(b)) => {
                // The background starts at the mean sky colour instead of black.
                let masked: Vec<(&ImageF32, &ImageF32)> = [id0, id1]
                    .iter()
                    .filter_map(|id| self.store.get(*id))
                    .filter_map(|k| k.sky().map(|s| (k.image(), s)))
                    .collect();
                if self.config.ba.background.learnable {
                    self.ba.background_mut().initialise_from_sky(&masked)?;
                }
                Some(a + b)
            }
            _ => None,
        };
        self.refresh_window_visibility()?;
        let road_planes = [id0, id1]
            .into_iter()
            .map(|id| self.fit_road_plane(id))
            .filter_map(Result::transpose)
            .collect::<Result<Vec<_>>>()?;
        let mark2 = stages::Mark::now(self.raster.as_ref());
        let report = MapperReport {
            keyframe_id: id1,
            triangulated: points_c0.len(),
            inserted: inserted.0,
            coarsened: inserted.1,
            dense_scale: None,
            dense_inserted: 0,
            sky_pixels,
            road_planes,
            iterations: ba.iterations,
            loss: ba.loss,
            densify: ba.densify,
            covisibility_pruned: ba.covisibility_pruned,
            gaussians: self.map.len(),
            seconds: start.elapsed().as_secs_f64(),
            stages: ba.stages([mark0, mark1, mark_ba, mark2]),
        };
        tracing::info!(?report, "map initialised");
        Ok(report)
    }

    /// Maps one new keyframe (module docs).
    pub fn add_keyframe(&mut self, mut keyframe: NewKeyframe) -> Result<MapperReport> {
        if self.store.is_empty() {
            return Err(Error::InvalidState("mapper: not initialised".into()));
        }
        let start = Instant::now();
        let mark0 = stages::Mark::now(self.raster.as_ref());
        if let (Some(lr), Some(prev)) = (self.lr.as_mut(), self.store.newest()) {
            let adj = lr.on_keyframe(&prev.t_cw().rotation, &keyframe.t_cw.rotation);
            self.ba.set_iteration_count(lr.lr_step());
            tracing::debug!(?adj, "adaptive learning rate");
        }
        // What the map shows at the new keyframe: the visibility set for the window's eviction
        // rule and the "already explained" test of insertion.
        let cam = Camera::new(keyframe.t_cw, keyframe.intrinsics);
        let render = self.render_at(&cam)?;
        let dense = keyframe.dense.take();
        let id = self.push_keyframe(keyframe, Some(Visibility::from_touched(&render.touched)?))?;
        let (triangulated, mut inserted, mut coarsened) =
            self.insert_tracks(id, &cam, &render, dense.is_none())?;
        self.render = Some(render);
        let (dense_scale, dense_inserted) = match &dense {
            Some(c) => {
                let (estimate, n, removed) = self.insert_dense(id, &cam, c)?;
                inserted += n;
                coarsened += removed;
                (Some(estimate), n)
            }
            None => (None, 0),
        };
        let mark1 = stages::Mark::now(self.raster.as_ref());
        let window_full = self.store.is_window_full();
        let initial = window_full && !self.initial_ba_done;
        let iterations = if initial {
            self.config.ba.initial_iterations
        } else {
            self.config.ba.iterations_per_keyframe
        };
        let ba = self.optimise(iterations, initial)?;
        let mark_ba = stages::Mark::now(self.raster.as_ref());
        if initial {
            self.initial_ba_done = true;
        }
        // After the BA: what the map still leaves transparent then is sky, not geometry the
        // insertion has not covered yet (the next BAs use the mask).
        let sky_pixels = self.make_sky_mask(id)?;
        self.refresh_window_visibility()?;
        let road_planes = self.fit_road_plane(id)?.into_iter().collect();
        let mark2 = stages::Mark::now(self.raster.as_ref());
        let report = MapperReport {
            keyframe_id: id,
            triangulated,
            inserted,
            coarsened,
            dense_scale,
            dense_inserted,
            sky_pixels,
            road_planes,
            iterations: ba.iterations,
            loss: ba.loss,
            densify: ba.densify,
            covisibility_pruned: ba.covisibility_pruned,
            gaussians: self.map.len(),
            seconds: start.elapsed().as_secs_f64(),
            stages: ba.stages([mark0, mark1, mark_ba, mark2]),
        };
        tracing::info!(
            keyframe = id,
            gaussians = report.gaussians,
            inserted = report.inserted,
            triangulated = report.triangulated,
            iterations = report.iterations,
            seconds = report.seconds,
            "keyframe mapped"
        );
        Ok(report)
    }

    fn push_keyframe(
        &mut self,
        k: NewKeyframe,
        visibility: Option<Visibility>,
    ) -> Result<KeyframeId> {
        let id = self
            .store
            .next_id()
            .ok_or_else(|| Error::InvalidState("mapper: keyframe ids exhausted".into()))?;
        let median_depth = self.scale.reference_depth() as f64;
        // The tracked step sizes the BA's trust region: measured between tracked poses, so that
        // what the BA did to the previous keyframe does not widen or narrow this one's.
        let tracked_step = self
            .store
            .window_ids()
            .first()
            .and_then(|id| self.store.get(*id))
            .map_or(0.0, |prev| {
                (k.t_cw.camera_centre() - prev.tracked_t_cw().camera_centre()).norm()
            });
        let obs: Vec<super::keyframes::TrackObservation> = k
            .observations
            .iter()
            .map(|&(track_id, pixel)| super::keyframes::TrackObservation { track_id, pixel })
            .collect();
        let mut kf = Keyframe::new(
            id,
            k.frame_id,
            k.timestamp,
            k.t_cw,
            k.image,
            k.intrinsics,
            median_depth,
        )?
        .with_exposure(k.exposure)?
        .with_tracked(k.t_cw, tracked_step)?
        .with_observations(obs)?;
        if let Some(m) = k.mask {
            kf = kf.with_mask(m)?;
        }
        let report = self.store.insert(kf, visibility.unwrap_or_default())?;
        for gone in &report.forgotten {
            tracing::debug!(keyframe = gone, "archived keyframe forgotten");
        }
        let kept: BTreeSet<u64> = self.store.iter().map(|k| k.frame_id()).collect();
        self.observations.retain(|o| kept.contains(&o.frame_id));
        self.observations
            .extend(
                k.observations
                    .iter()
                    .map(|&(track_id, pixel)| TrackObservation {
                        track_id,
                        frame_id: k.frame_id,
                        pixel,
                    }),
            );
        Ok(id)
    }

    fn render_at(&mut self, cam: &Camera) -> Result<RenderOutput> {
        let mut out = self
            .render
            .take()
            .map(Ok)
            .unwrap_or_else(|| RenderOutput::new(cam.width(), cam.height()))?;
        let options = crate::render::RenderOptions {
            background: self.background(),
            ..self.config.ba.render
        };
        self.raster.forward(&self.map, cam, &options, &mut out)?;
        Ok(out)
    }

    /// Makes keyframe `id`'s sky mask from the map as it is now (when sky masks are on);
    /// returns its pixel count.
    fn make_sky_mask(&mut self, id: KeyframeId) -> Result<Option<usize>> {
        let Some(config) = self.config.sky_mask else {
            return Ok(None);
        };
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: keyframe missing".into()));
        };
        let (frame_id, cam) = (kf.frame_id(), Camera::new(*kf.t_cw(), *kf.intrinsics()));
        let render = self.render_at(&cam)?;
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: keyframe missing".into()));
        };
        let view = MapView::new(frame_id, cam, &render)?;
        let mask = heuristic_sky_mask(kf.image(), &view, &config)?;
        let count = mask.iter().filter(|&&s| s).count();
        let plane: Vec<f32> = mask.iter().map(|&s| if s { 1.0 } else { 0.0 }).collect();
        let plane = ImageF32::from_planar(cam.width(), cam.height(), 1, plane)?;
        self.render = Some(render);
        self.store.set_sky(id, plane)?;
        Ok(Some(count))
    }

    /// Fits keyframe `id`'s road plane to the map as it is now, rendered at its pose (when road
    /// planes are on): (its frame id, the plane or the refusal).
    fn fit_road_plane(&mut self, id: KeyframeId) -> Result<Option<(u64, RoadPlaneOutcome)>> {
        let Some(setup) = self.config.road_plane else {
            return Ok(None);
        };
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: keyframe missing".into()));
        };
        let (frame_id, t_cw, k) = (kf.frame_id(), *kf.t_cw(), *kf.intrinsics());
        // The map's points: the window's tracks triangulated with the poses the BA just
        // refined, in this keyframe's camera. (The rendered depth is the other candidate
        // source, `road_candidates`; at the road's grazing angles it blends the blobs along each
        // ray and was tens of percent off on the synthetic street where these are not.)
        let (tracks, _) = super::triangulate::triangulate_tracks(
            &self.window_observations(),
            &self.pose_table(),
            &k,
            &self.config.triangulation,
        )?;
        let points_c: Vec<[f64; 3]> = tracks
            .iter()
            .map(|p| {
                let c = t_cw.transform_point(&nalgebra::Vector3::from(p.point_w));
                [c.x, c.y, c.z]
            })
            .collect();
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: keyframe missing".into()));
        };
        let points = road_candidates_from_points(&points_c, kf.mask(), &k, setup.up_c, &setup.fit);
        let outcome = fit_road_plane(&points?, setup.up_c, &setup.fit);
        match &outcome {
            Ok(p) => tracing::info!(
                frame = frame_id,
                height = p.height,
                support = p.support,
                spread = p.spread,
                tilt_deg = p.tilt_deg,
                "road plane accepted"
            ),
            Err(why) => tracing::info!(frame = frame_id, reason = %why, "road plane refused"),
        }
        Ok(Some((frame_id, outcome)))
    }

    /// Moves the whole mapper into a new gauge (`gauge`, [`crate::geometry::gauge`]): the map,
    /// the keyframes' poses and median depths, the optimiser's moments of the means; `config`
    /// and `scale` are the configuration and scene scale of the new units (the caller derives
    /// them as for a map made at that scale). Renders from the moved poses are the renders of
    /// before, so nothing else changes.
    ///
    /// # Errors
    /// The config's validation errors; nothing changes then.
    pub fn change_gauge(
        &mut self,
        gauge: &crate::geometry::gauge::GaugeChange,
        config: MapperConfig,
        scale: SceneScale,
    ) -> Result<()> {
        config.validate()?;
        self.ba.change_gauge(gauge.scale, config.ba)?;
        if let Some(lr) = self.lr.as_mut() {
            lr.set_schedule(config.ba.position_schedule);
        }
        self.map.change_gauge(gauge);
        self.store.change_gauge(gauge);
        self.config = config;
        self.scale = scale;
        tracing::info!(
            factor = gauge.scale,
            pivot = ?gauge.pivot_w.as_slice(),
            "mapper moved into a new gauge"
        );
        Ok(())
    }

    /// What the mapper's rasterizer has rendered (`None`: it does not count).
    pub fn render_counters(&self) -> Option<crate::render::RenderCounters> {
        self.raster.counters()
    }

    /// The final colour refinement ([`crate::mapping::ba::ColourRefinementConfig`]) over every
    /// stored keyframe at its current pose and exposure; poses, exposures and the map's size do
    /// not change. The window's visibility sets are refreshed after it.
    ///
    /// # Errors
    /// The refinement's errors ([`LocalBundleAdjuster::refine_colours`]); rasterizer errors.
    pub fn refine_colours(
        &mut self,
        config: &ColourRefinementConfig,
    ) -> Result<ColourRefinementReport> {
        let report = {
            let views: Vec<BaView<'_>> = self.store.iter().map(ba_view).collect();
            let states: Vec<ViewState> = self.store.iter().map(|k| view_state(k, None)).collect();
            self.ba.refine_colours(
                self.raster.as_mut(),
                &mut self.map,
                &views,
                &states,
                &self.gate,
                config,
            )?
        };
        if report.iterations > 0 {
            self.refresh_window_visibility()?;
        }
        Ok(report)
    }

    /// Runs the BA; returns its iterations, first and last loss, and the seconds it spent in
    /// densification.
    fn optimise(&mut self, iterations: usize, initial: bool) -> Result<BaSummary> {
        if iterations == 0 {
            return Ok(BaSummary::default());
        }
        let window_ids: Vec<KeyframeId> = self.store.window_ids().to_vec();
        let mut older_ids = Vec::new();
        self.store.sample_outside(
            self.config.ba.random_older_views * iterations.min(64),
            &mut older_ids,
        );
        older_ids.sort_unstable();
        older_ids.dedup();
        let trust = self.config.ba.pose_trust;
        let (report, states) = {
            let views: Vec<BaView<'_>> = window_ids
                .iter()
                .filter_map(|id| self.store.get(*id))
                .map(ba_view)
                .collect();
            let mut states: Vec<ViewState> = window_ids
                .iter()
                .filter_map(|id| self.store.get(*id))
                .map(|k| view_state(k, trust))
                .collect();
            let older: Vec<BaView<'_>> = older_ids
                .iter()
                .filter_map(|id| self.store.get(*id))
                .map(ba_view)
                .collect();
            let older_states: Vec<ViewState> = older_ids
                .iter()
                .filter_map(|id| self.store.get(*id))
                .map(|k| view_state(k, trust))
                .collect();
            let mut run = if initial {
                BaRun::initial(&self.config.ba, self.fixed_keyframe)
            } else {
                BaRun::per_keyframe(&self.config.ba, self.fixed_keyframe)
            };
            run.iterations = iterations;
            let report = self.ba.run(
                self.raster.as_mut(),
                &mut self.map,
                &self.gate,
                &views,
                &mut states,
                &older,
                &older_states,
                &run,
            )?;
            (report, states)
        };
        for (id, s) in window_ids.iter().zip(&states) {
            self.store.set_pose(*id, s.t_cw)?;
            self.store.set_exposure(*id, s.exposure)?;
        }
        if let Some(lr) = self.lr.as_mut() {
            // The counter's advance, not the loop turns: a sampled BA counts view-iterations.
            for _ in 0..report.schedule_steps {
                lr.step();
            }
        }
        Ok(BaSummary {
            iterations: report.iterations,
            loss: (report.initial_loss, report.final_loss),
            densify_s: report.times.densify,
            densify: report.densify,
            covisibility_pruned: report.covisibility_pruned,
        })
    }

    /// Densification and pruning renumber the Gaussians, so after a BA every window keyframe's
    /// visibility set is rebuilt from a render at its refined pose.
    fn refresh_window_visibility(&mut self) -> Result<()> {
        let ids: Vec<KeyframeId> = self.store.window_ids().to_vec();
        for id in ids {
            self.refresh_visibility(id)?;
        }
        Ok(())
    }

    /// Re-renders keyframe `id` at its refined pose for its visibility set and median depth.
    fn refresh_visibility(&mut self, id: KeyframeId) -> Result<()> {
        let Some(kf) = self.store.get(id) else {
            return Ok(());
        };
        let cam = Camera::new(*kf.t_cw(), *kf.intrinsics());
        let render = self.render_at(&cam)?;
        self.store
            .set_visibility(id, Visibility::from_touched(&render.touched)?)?;
        if let Some(d) = super::insertion::median_rendered_depth(&render) {
            self.store.set_median_depth(id, d as f64)?;
        }
        self.render = Some(render);
        Ok(())
    }
}

fn ba_view(k: &Keyframe) -> BaView<'_> {
    BaView {
        keyframe_id: k.id(),
        image: k.image(),
        mask: k.mask(),
        sky: k.sky(),
        intrinsics: *k.intrinsics(),
    }
}

fn view_state(k: &Keyframe, trust: Option<PoseTrustConfig>) -> ViewState {
    let mut s = ViewState::new(*k.t_cw());
    s.exposure = k.exposure();
    s.anchor = trust.map(|t| t.anchor(*k.tracked_t_cw(), k.tracked_step(), k.median_depth()));
    s
}

/// Largest BA iteration counter [`Mapper::restore`] accepts (10^9: more than 6 million
/// keyframes at the reference's 150 iterations each); restoring replays the adaptive learning
/// rate's counter step by step, so a corrupt value must not stall a load.
pub const MAX_RESTORED_ITERATIONS: u64 = 1_000_000_000;

/// Bytes a Gaussian costs besides its parameters: Adam's two moments and the gradient (3 x the
/// 14 parameter floats) and the densification statistics.
pub fn extra_bytes_per_gaussian() -> u64 {
    3 * 14 * 4 + 8
}

mod insert;
mod stages;
pub use stages::MapperStages;

#[cfg(test)]
mod tests;
