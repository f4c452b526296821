//! Keyframes and the store that holds them: the local window `W` the bundle adjustment works on,
//! and the older keyframes it samples from.
//!
//! A [`Keyframe`] keeps what the mapper needs to render and compare it without the tracker: its
//! image at the mapping resolution with that image's intrinsics, its pose `T_cw` and affine
//! exposure `(a, b)` (the render is compared as `exp(a) I + b`), an optional pixel mask, its
//! median rendered depth, and optionally the sparse feature-track observations that multi-view
//! triangulation of new points needs.
//!
//! [`KeyframeStore`] owns every keyframe by id:
//! - the window, newest first as the reference keeps it (`window_ids()[0]` is the newest), with
//!   each member's [`Visibility`]; a new keyframe joins at the front and at most one member
//!   leaves per insertion, by the rule of [`super::window`];
//! - the evicted keyframes ("outside the window"), kept in full up to
//!   [`KeyframeStoreConfig::max_outside_window`] (the reference keeps all of them; the cap bounds
//!   memory on long runs). Beyond the cap the oldest (smallest id) is archived and reported: the
//!   store keeps an [`ArchivedKeyframe`] of it (pose, covisibility, place descriptor, thumbnail:
//!   a few kilobytes; the table of what is kept at which size is in `archive`), up to
//!   [`KeyframeStoreConfig::max_archived`], beyond which the oldest archive is forgotten and
//!   counted. So a long run's keyframe storage grows by at most
//!   [`ArchivedKeyframe::max_bytes_for`] per keyframe once the full keyframes reach their cap;
//! - a seeded generator for the two random older keyframes the BA adds to each iteration
//!   ([`KeyframeStore::sample_outside`]), so runs are reproducible.
//!
//! Visibility sets are only kept for window members: the mapper refreshes them from its renders
//! ([`KeyframeStore::set_visibility`]), and pruning remaps them
//! ([`KeyframeStore::retain_gaussians`]); an evicted keyframe's set would go stale, so it is
//! dropped.

use std::collections::BTreeMap;
use std::collections::VecDeque;

use nalgebra::Vector3;

use super::window::{EvictionReason, Visibility, WindowConfig, WindowMember, select_eviction};
use crate::Timestamp;
use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::rng::Pcg32;

mod archive;

pub use archive::{ArchivedKeyframe, Covisible, DESCRIPTOR_LEN, Thumbnail};

/// Keyframe identifier: assigned in increasing order, never reused.
pub type KeyframeId = u32;

/// Where a persistent feature track was observed in a keyframe's image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackObservation {
    /// The pointmap source's persistent track id.
    pub track_id: u64,
    /// Pixel in the keyframe's (mapping-resolution) image.
    pub pixel: [f64; 2],
}

/// One keyframe; see the module docs. Fields are private so that every keyframe in a store is
/// valid: finite pose and exposure, an RGB image matching its intrinsics, a mask of the same size.
#[derive(Debug, Clone)]
pub struct Keyframe {
    id: KeyframeId,
    frame_id: u64,
    timestamp: Timestamp,
    t_cw: Se3,
    tracked_t_cw: Se3,
    tracked_step: f64,
    exposure: Exposure,
    image: ImageF32,
    intrinsics: Intrinsics,
    mask: Option<ImageF32>,
    sky: Option<ImageF32>,
    median_depth: f64,
    observations: Option<Vec<TrackObservation>>,
}

fn check_pose(what: &str, t_cw: &Se3) -> Result<()> {
    let finite = t_cw.translation.iter().all(|v| v.is_finite())
        && t_cw.rotation.matrix().iter().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(Error::invalid(what, "pose contains NaN or infinity"))
    }
}

fn check_exposure(what: &str, exposure: Exposure) -> Result<()> {
    if exposure.is_finite() {
        Ok(())
    } else {
        // Written as the pair `(a, b)`.
        let (a, b) = (exposure.log_gain, exposure.bias);
        Err(Error::invalid(
            what,
            format!("exposure {:?} is not finite", (a, b)),
        ))
    }
}

fn check_median_depth(what: &str, d: f64) -> Result<()> {
    if d.is_finite() && d > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            what,
            format!("median depth must be finite and > 0, got {d}"),
        ))
    }
}

impl Keyframe {
    /// A keyframe with exposure `(0, 0)`, no mask and no track observations.
    ///
    /// `image` is the frame at the mapping resolution (3 planes, RGB), `intrinsics` that image's
    /// camera, `median_depth` the median rendered depth at the keyframe (map units).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite pose, a non-RGB image, invalid intrinsics or a
    /// median depth that is not finite and positive; [`Error::SizeMismatch`] when the image and
    /// the intrinsics disagree in size.
    pub fn new(
        id: KeyframeId,
        frame_id: u64,
        timestamp: Timestamp,
        t_cw: Se3,
        image: ImageF32,
        intrinsics: Intrinsics,
        median_depth: f64,
    ) -> Result<Self> {
        check_pose("keyframe.t_cw", &t_cw)?;
        intrinsics.validate()?;
        if image.channels() != 3 {
            return Err(Error::invalid(
                "keyframe.image",
                format!("must have 3 planes (RGB), has {}", image.channels()),
            ));
        }
        let (w, h) = (image.width(), image.height());
        if w != intrinsics.width as usize || h != intrinsics.height as usize {
            return Err(Error::size_mismatch(
                "keyframe.image vs keyframe.intrinsics",
                format!("{}x{}", intrinsics.width, intrinsics.height),
                format!("{w}x{h}"),
            ));
        }
        check_median_depth("keyframe.median_depth", median_depth)?;
        Ok(Self {
            id,
            frame_id,
            timestamp,
            t_cw,
            tracked_t_cw: t_cw,
            tracked_step: 0.0,
            exposure: Exposure::IDENTITY,
            image,
            intrinsics,
            mask: None,
            sky: None,
            median_depth,
            observations: None,
        })
    }

    /// Sets the initial exposure `(a, b)` (e.g. the tracker's).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] when not finite.
    pub fn with_exposure(mut self, exposure: Exposure) -> Result<Self> {
        check_exposure("keyframe.exposure", exposure)?;
        self.exposure = exposure;
        Ok(self)
    }

    /// Sets the tracked pose and the distance of its centre from the previous keyframe's tracked
    /// centre (scene units), which size the bundle adjustment's trust region
    /// ([`super::ba::pose_anchor`]); by default the tracked pose is the keyframe's pose and
    /// the step 0.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite pose or a step that is not finite and `>= 0`.
    pub fn with_tracked(mut self, tracked_t_cw: Se3, tracked_step: f64) -> Result<Self> {
        check_pose("keyframe.tracked_t_cw", &tracked_t_cw)?;
        if !(tracked_step.is_finite() && tracked_step >= 0.0) {
            return Err(Error::invalid(
                "keyframe.tracked_step",
                format!("{tracked_step} is not finite and >= 0"),
            ));
        }
        self.tracked_t_cw = tracked_t_cw;
        self.tracked_step = tracked_step;
        Ok(self)
    }

    /// Adds a pixel mask (1 plane, same size as the image; pixels with value `> 0.5` count).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a mask that is not single-plane, [`Error::SizeMismatch`] for
    /// one of another size.
    pub fn with_mask(mut self, mask: ImageF32) -> Result<Self> {
        self.check_plane("keyframe.mask", &mask)?;
        self.mask = Some(mask);
        Ok(self)
    }

    /// Adds a sky mask (1 plane, same size as the image, 1 = sky) for the bundle adjustment's
    /// sky term ([`super::ba`]).
    ///
    /// # Errors
    /// As [`Keyframe::with_mask`].
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn with_sky(mut self, sky: ImageF32) -> Result<Self> {
        self.check_plane("keyframe.sky", &sky)?;
        self.sky = Some(sky);
        Ok(self)
    }

    fn check_plane(&self, what: &str, plane: &ImageF32) -> Result<()> {
        if plane.channels() != 1 {
            return Err(Error::invalid(
                what,
                format!("must have 1 plane, has {}", plane.channels()),
            ));
        }
        if plane.width() != self.image.width() || plane.height() != self.image.height() {
            return Err(Error::size_mismatch(
                what,
                format!("{}x{}", self.image.width(), self.image.height()),
                format!("{}x{}", plane.width(), plane.height()),
            ));
        }
        Ok(())
    }

    /// Adds sparse track observations (any order; stored sorted by track id).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a repeated track id or a pixel that is not finite.
    pub fn with_observations(mut self, mut observations: Vec<TrackObservation>) -> Result<Self> {
        if let Some(o) = observations
            .iter()
            .find(|o| !(o.pixel[0].is_finite() && o.pixel[1].is_finite()))
        {
            return Err(Error::invalid(
                "keyframe.observations",
                format!("track {} has a non-finite pixel {:?}", o.track_id, o.pixel),
            ));
        }
        observations.sort_unstable_by_key(|o| o.track_id);
        if let Some(w) = observations
            .windows(2)
            .find(|w| w[0].track_id == w[1].track_id)
        {
            return Err(Error::invalid(
                "keyframe.observations",
                format!("track {} is observed twice", w[0].track_id),
            ));
        }
        self.observations = Some(observations);
        Ok(self)
    }

    /// The keyframe id.
    pub fn id(&self) -> KeyframeId {
        self.id
    }

    /// Id of the source frame (the tracker's frame counter).
    pub fn frame_id(&self) -> u64 {
        self.frame_id
    }

    /// Capture time.
    pub fn timestamp(&self) -> Timestamp {
        self.timestamp
    }

    /// Camera-from-world pose.
    pub fn t_cw(&self) -> &Se3 {
        &self.t_cw
    }

    /// The pose the tracker gave the keyframe (moved with every gauge change, never by the BA).
    pub fn tracked_t_cw(&self) -> &Se3 {
        &self.tracked_t_cw
    }

    /// Distance of the tracked centre from the previous keyframe's tracked centre, scene units
    /// (0 for the first keyframe and for restored keyframes saved without it).
    pub fn tracked_step(&self) -> f64 {
        self.tracked_step
    }

    /// Camera centre in world coordinates, `-R^T t`.
    pub fn centre(&self) -> Vector3<f64> {
        self.t_cw.camera_centre()
    }

    /// Affine exposure `(a, b)`: the render is compared as `exp(a) I + b`.
    pub fn exposure(&self) -> Exposure {
        self.exposure
    }

    /// The image at the mapping resolution (3 planes, RGB).
    pub fn image(&self) -> &ImageF32 {
        &self.image
    }

    /// Intrinsics of [`Keyframe::image`].
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// The pixel mask, if any (1 plane; `> 0.5` counts).
    pub fn mask(&self) -> Option<&ImageF32> {
        self.mask.as_ref()
    }

    /// The sky mask (1 = sky), if one was made for this keyframe.
    pub fn sky(&self) -> Option<&ImageF32> {
        self.sky.as_ref()
    }

    /// Median rendered depth, map units.
    pub fn median_depth(&self) -> f64 {
        self.median_depth
    }

    /// Sparse track observations sorted by track id, if the source tracks features.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn observations(&self) -> Option<&[TrackObservation]> {
        self.observations.as_deref()
    }

    /// Heap bytes held (image, masks, observations), for memory reports.
    pub fn size_in_bytes(&self) -> usize {
        let image = std::mem::size_of_val(self.image.data());
        let mask = [&self.mask, &self.sky]
            .iter()
            .filter_map(|m| m.as_ref())
            .map(|m| std::mem::size_of_val(m.data()))
            .sum::<usize>();
        let obs = self
            .observations
            .as_ref()
            .map_or(0, |o| o.len() * std::mem::size_of::<TrackObservation>());
        image + mask + obs
    }

    /// Pixel where track `track_id` was observed, if it was.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn observation(&self, track_id: u64) -> Option<[f64; 2]> {
        let obs = self.observations.as_deref()?;
        obs.binary_search_by_key(&track_id, |o| o.track_id)
            .ok()
            .map(|k| obs[k].pixel)
    }
}

/// Settings of a [`KeyframeStore`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeStoreConfig {
    /// The window and its eviction rule.
    pub window: WindowConfig,
    /// Evicted keyframes kept for the BA's random older views (256; the reference keeps all,
    /// and its Waymo segments have far fewer keyframes than this, so the cap does not bind there).
    pub max_outside_window: usize,
    /// Seed of the random choice of older keyframes.
    pub seed: u64,
    /// Archived keyframes kept (beyond the full ones); the oldest beyond it is forgotten.
    pub max_archived: usize,
}

impl Default for KeyframeStoreConfig {
    fn default() -> Self {
        Self {
            window: WindowConfig::default(),
            max_outside_window: 256,
            seed: 0,
            max_archived: 100_000,
        }
    }
}

impl KeyframeStoreConfig {
    /// Checks every field; errors name it.
    pub fn validate(&self) -> Result<()> {
        self.window.validate()
    }
}

/// What [`KeyframeStore::insert`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct InsertReport {
    /// The inserted keyframe.
    pub id: KeyframeId,
    /// The window member that left the window, if one did, and why.
    pub evicted: Option<(KeyframeId, EvictionReason)>,
    /// Keyframes no longer held in full (beyond the outside-window cap), oldest first: each is
    /// in the archive now.
    pub archived: Vec<KeyframeId>,
    /// Archived keyframes forgotten beyond [`KeyframeStoreConfig::max_archived`], oldest first.
    pub forgotten: Vec<KeyframeId>,
}

/// How much the store holds ([`KeyframeStore::footprint`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StoreFootprint {
    /// Keyframes held in full (window and outside).
    pub full: usize,
    /// Their heap bytes (images, masks, observations, visibility sets).
    pub full_bytes: u64,
    /// Archived keyframes.
    pub archived: usize,
    /// Their bytes.
    pub archived_bytes: u64,
    /// Archived keyframes forgotten beyond the archive's cap, since the store began.
    pub forgotten: u64,
}

#[derive(Debug, Clone)]
struct Entry {
    keyframe: Keyframe,
    /// `Some` exactly for window members.
    visibility: Option<Visibility>,
    /// The window members it shared Gaussians with when it left the window (empty before).
    covisible: Vec<Covisible>,
}

/// All keyframes: the window and the retained older ones; see the module docs.
#[derive(Debug, Clone)]
pub struct KeyframeStore {
    config: KeyframeStoreConfig,
    entries: BTreeMap<KeyframeId, Entry>,
    /// Newest first.
    window: Vec<KeyframeId>,
    /// Increasing ids.
    outside: Vec<KeyframeId>,
    initialised: bool,
    next_id: Option<KeyframeId>,
    rng: Pcg32,
    /// Increasing ids.
    archive: VecDeque<ArchivedKeyframe>,
    archived_bytes: u64,
    forgotten: u64,
}

impl KeyframeStore {
    /// An empty store.
    ///
    /// # Errors
    /// The config's validation errors.
    pub fn new(config: KeyframeStoreConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            entries: BTreeMap::new(),
            window: Vec::with_capacity(config.window.size + 1),
            outside: Vec::new(),
            initialised: false,
            next_id: Some(0),
            rng: Pcg32::new(config.seed),
            archive: VecDeque::new(),
            archived_bytes: 0,
            forgotten: 0,
        })
    }

    /// A store holding `keyframes` again (a saved session): `window` lists the window members
    /// newest first, every other keyframe is outside the window; `next_id` is the id the next
    /// keyframe gets. The window members' visibility sets start empty (they are renders of the
    /// map: the caller refreshes them with [`KeyframeStore::set_visibility`]), and the random
    /// generator starts from the config's seed again.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for repeated ids, a window member that is not among `keyframes`,
    /// a window longer than its size, more keyframes outside the window than the cap, or a
    /// `next_id` not above every id.
    pub fn restore(
        config: KeyframeStoreConfig,
        keyframes: Vec<Keyframe>,
        window: Vec<KeyframeId>,
        initialised: bool,
        next_id: Option<KeyframeId>,
    ) -> Result<Self> {
        let mut store = Self::new(config)?;
        for k in keyframes {
            let id = k.id();
            if next_id.is_some_and(|n| id >= n) {
                return Err(Error::invalid(
                    "restored keyframes",
                    format!("keyframe {id} is not below the next id {next_id:?}"),
                ));
            }
            let entry = Entry {
                keyframe: k,
                visibility: None,
                covisible: Vec::new(),
            };
            if store.entries.insert(id, entry).is_some() {
                return Err(Error::invalid(
                    "restored keyframes",
                    format!("keyframe {id} appears twice"),
                ));
            }
        }
        if window.len() > config.window.size {
            return Err(Error::invalid(
                "restored keyframe window",
                format!(
                    "{} members, the window holds {}",
                    window.len(),
                    config.window.size
                ),
            ));
        }
        for id in &window {
            let e = store.entries.get_mut(id).ok_or_else(|| {
                Error::invalid(
                    "restored keyframe window",
                    format!("member {id} is not a stored keyframe"),
                )
            })?;
            if e.visibility.replace(Visibility::default()).is_some() {
                return Err(Error::invalid(
                    "restored keyframe window",
                    format!("member {id} appears twice"),
                ));
            }
        }
        store.outside = store
            .entries
            .iter()
            .filter(|(_, e)| e.visibility.is_none())
            .map(|(id, _)| *id)
            .collect();
        if store.outside.len() > config.max_outside_window {
            return Err(Error::invalid(
                "restored keyframes",
                format!(
                    "{} outside the window, the store keeps at most {}",
                    store.outside.len(),
                    config.max_outside_window
                ),
            ));
        }
        store.window = window;
        store.initialised = initialised;
        store.next_id = next_id;
        Ok(store)
    }

    /// The configuration.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn config(&self) -> &KeyframeStoreConfig {
        &self.config
    }

    /// The id the next keyframe must carry (ids increase by one), or `None` once `u32::MAX` was
    /// used.
    pub fn next_id(&self) -> Option<KeyframeId> {
        self.next_id
    }

    /// Marks the map initialised (the initial BA ran): the eviction cut-off switches from the
    /// pre-initialisation value to [`WindowConfig::overlap_cutoff`].
    pub fn set_initialised(&mut self) {
        self.initialised = true;
    }

    /// Whether [`KeyframeStore::set_initialised`] was called.
    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// Adds `keyframe` at the front of the window with what it sees (from the tracker's render),
    /// evicts at most one member and enforces the outside-window cap.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if `keyframe.id()` is not [`KeyframeStore::next_id`]; the store is
    /// unchanged.
    pub fn insert(&mut self, keyframe: Keyframe, visibility: Visibility) -> Result<InsertReport> {
        let id = keyframe.id();
        if self.next_id != Some(id) {
            return Err(Error::invalid(
                "keyframe.id",
                format!("expected {:?}, got {id}", self.next_id),
            ));
        }
        self.next_id = id.checked_add(1);
        self.entries.insert(
            id,
            Entry {
                keyframe,
                visibility: Some(visibility),
                covisible: Vec::new(),
            },
        );
        self.window.insert(0, id);

        let choice = {
            let empty = Visibility::default();
            let members: Vec<WindowMember<'_>> = self
                .window
                .iter()
                .filter_map(|k| self.entries.get(k))
                .map(|e| WindowMember {
                    centre: e.keyframe.centre(),
                    visibility: e.visibility.as_ref().unwrap_or(&empty),
                })
                .collect();
            debug_assert_eq!(
                members.len(),
                self.window.len(),
                "window ids without entries"
            );
            select_eviction(&members, self.initialised, &self.config.window)
        };
        let evicted = choice.map(|(k, reason)| {
            let gone = self.window.remove(k);
            let covisible = self.covisible_with_window(gone);
            if let Some(e) = self.entries.get_mut(&gone) {
                e.visibility = None;
                e.covisible = covisible;
            }
            let at = self.outside.partition_point(|&o| o < gone);
            self.outside.insert(at, gone);
            tracing::debug!(keyframe = gone, ?reason, "keyframe left the window");
            (gone, reason)
        });
        let mut archived = Vec::new();
        while self.outside.len() > self.config.max_outside_window {
            let oldest = self.outside.remove(0);
            if let Some(e) = self.entries.remove(&oldest) {
                self.push_archive(ArchivedKeyframe::from_keyframe(&e.keyframe, e.covisible));
            }
            archived.push(oldest);
        }
        let mut forgotten = Vec::new();
        while self.archive.len() > self.config.max_archived {
            if let Some(a) = self.archive.pop_front() {
                self.archived_bytes -= a.size_in_bytes() as u64;
                self.forgotten += 1;
                forgotten.push(a.id);
            }
        }
        if !archived.is_empty() {
            tracing::debug!(
                ?archived,
                ?forgotten,
                "keyframes archived beyond the outside-window cap"
            );
        }
        Ok(InsertReport {
            id,
            evicted,
            archived,
            forgotten,
        })
    }

    fn push_archive(&mut self, archived: ArchivedKeyframe) {
        self.archived_bytes += archived.size_in_bytes() as u64;
        self.archive.push_back(archived);
    }

    /// The window members (other than `id`) that share Gaussians with window member `id`, and
    /// how many: its covisibility when it leaves the window.
    fn covisible_with_window(&self, id: KeyframeId) -> Vec<Covisible> {
        let Some(mine) = self.entries.get(&id).and_then(|e| e.visibility.as_ref()) else {
            return Vec::new();
        };
        self.window
            .iter()
            .filter(|&&other| other != id)
            .filter_map(|other| {
                let theirs = self.entries.get(other)?.visibility.as_ref()?;
                let shared = mine.intersection_len(theirs);
                (shared > 0).then(|| Covisible {
                    id: *other,
                    shared: u32::try_from(shared).unwrap_or(u32::MAX),
                })
            })
            .collect()
    }

    /// Archived keyframes, in the order they were archived (oldest id first among those that left
    /// together; a keyframe the window kept long is archived after younger ones).
    pub fn archive(&self) -> impl ExactSizeIterator<Item = &ArchivedKeyframe> {
        self.archive.iter()
    }

    /// Adds saved archives back (a loaded session), in their archive order; each id must be
    /// below the next keyframe id, held neither in full nor in the archive already.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a repeated or future id; the store keeps those before it.
    pub fn restore_archive(&mut self, archive: Vec<ArchivedKeyframe>) -> Result<()> {
        let mut seen: std::collections::BTreeSet<KeyframeId> =
            self.archive.iter().map(|a| a.id).collect();
        for a in archive {
            let future = self.next_id.is_some_and(|n| a.id >= n);
            if future || self.entries.contains_key(&a.id) || !seen.insert(a.id) {
                return Err(Error::invalid(
                    "restored keyframe archive",
                    format!(
                        "archived keyframe {} is held already or not below the next id",
                        a.id
                    ),
                ));
            }
            self.push_archive(a);
        }
        Ok(())
    }

    /// How much the store holds.
    pub fn footprint(&self) -> StoreFootprint {
        StoreFootprint {
            full: self.entries.len(),
            full_bytes: self.size_in_bytes() as u64,
            archived: self.archive.len(),
            archived_bytes: self.archived_bytes,
            forgotten: self.forgotten,
        }
    }

    /// The keyframe `id`, if the store still holds it.
    pub fn get(&self, id: KeyframeId) -> Option<&Keyframe> {
        self.entries.get(&id).map(|e| &e.keyframe)
    }

    /// Window member ids, newest first.
    pub fn window_ids(&self) -> &[KeyframeId] {
        &self.window
    }

    /// Window members, newest first.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn window_keyframes(&self) -> impl Iterator<Item = &Keyframe> {
        self.window.iter().filter_map(|id| self.get(*id))
    }

    /// The newest keyframe.
    pub fn newest(&self) -> Option<&Keyframe> {
        self.window.first().and_then(|id| self.get(*id))
    }

    /// True once the window holds [`WindowConfig::size`] keyframes.
    pub fn is_window_full(&self) -> bool {
        self.window.len() >= self.config.window.size
    }

    /// Ids of the retained keyframes outside the window, increasing.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn outside_ids(&self) -> &[KeyframeId] {
        &self.outside
    }

    /// Number of keyframes held (window and outside).
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no keyframe is held.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Heap bytes held by the full keyframes and the window's visibility sets.
    pub fn size_in_bytes(&self) -> usize {
        self.entries
            .values()
            .map(|e| {
                e.keyframe.size_in_bytes()
                    + e.visibility
                        .as_ref()
                        .map_or(0, |v| std::mem::size_of_val(v.indices()))
            })
            .sum()
    }

    /// Every held keyframe in increasing id order.
    pub fn iter(&self) -> impl Iterator<Item = &Keyframe> {
        self.entries.values().map(|e| &e.keyframe)
    }

    /// What window member `id` sees; `None` for keyframes outside the window.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn visibility(&self, id: KeyframeId) -> Option<&Visibility> {
        self.entries.get(&id).and_then(|e| e.visibility.as_ref())
    }

    fn entry_mut(&mut self, id: KeyframeId, what: &str) -> Result<&mut Entry> {
        self.entries
            .get_mut(&id)
            .ok_or_else(|| Error::invalid(what, format!("no keyframe {id} in the store")))
    }

    /// Replaces window member `id`'s visibility (the mapper's render of it).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] when `id` is not in the window.
    pub fn set_visibility(&mut self, id: KeyframeId, visibility: Visibility) -> Result<()> {
        let e = self.entry_mut(id, "keyframe visibility")?;
        match e.visibility.as_mut() {
            Some(v) => {
                *v = visibility;
                Ok(())
            }
            None => Err(Error::invalid(
                "keyframe visibility",
                format!("keyframe {id} is outside the window"),
            )),
        }
    }

    /// Follows a pruning of the map (`GaussianMap::retain(keep)`): every stored visibility set is
    /// remapped to the compacted indices. Call it with the same `keep` mask, right after.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if a set refers to a Gaussian beyond `keep` (it was computed on
    /// another map); nothing is changed then.
    pub fn retain_gaussians(&mut self, keep: &[bool]) -> Result<()> {
        for (id, e) in &self.entries {
            if let Some(v) = &e.visibility
                && v.required_map_len() > keep.len()
            {
                return Err(Error::size_mismatch(
                    format!("keep mask for keyframe {id}'s visibility"),
                    format!(">= {}", v.required_map_len()),
                    keep.len(),
                ));
            }
        }
        let mut next = 0u32;
        let new_index: Vec<Option<u32>> = keep
            .iter()
            .map(|&k| {
                k.then(|| {
                    let n = next;
                    next = next.saturating_add(1);
                    n
                })
            })
            .collect();
        for e in self.entries.values_mut() {
            if let Some(v) = e.visibility.as_mut() {
                v.remap(&new_index);
            }
        }
        Ok(())
    }

    /// Sets keyframe `id`'s pose (after the BA moved it).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an unknown id or a non-finite pose.
    pub fn set_pose(&mut self, id: KeyframeId, t_cw: Se3) -> Result<()> {
        check_pose("keyframe pose update", &t_cw)?;
        self.entry_mut(id, "keyframe pose update")?.keyframe.t_cw = t_cw;
        Ok(())
    }

    /// Moves every stored keyframe into a new gauge: poses by `gauge`, median depths by its
    /// factor (visibility sets, images and observations do not change).
    pub fn change_gauge(&mut self, gauge: &crate::geometry::gauge::GaugeChange) {
        for e in self.entries.values_mut() {
            e.keyframe.t_cw = gauge.t_cw(&e.keyframe.t_cw);
            e.keyframe.tracked_t_cw = gauge.t_cw(&e.keyframe.tracked_t_cw);
            e.keyframe.tracked_step *= gauge.scale;
            e.keyframe.median_depth *= gauge.scale;
        }
        for a in &mut self.archive {
            a.t_cw = gauge.t_cw(&a.t_cw);
            a.median_depth *= gauge.scale;
        }
    }

    /// Sets keyframe `id`'s exposure `(a, b)`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an unknown id or a non-finite exposure.
    pub fn set_exposure(&mut self, id: KeyframeId, exposure: Exposure) -> Result<()> {
        check_exposure("keyframe exposure update", exposure)?;
        self.entry_mut(id, "keyframe exposure update")?
            .keyframe
            .exposure = exposure;
        Ok(())
    }

    /// Sets keyframe `id`'s median rendered depth (after the BA changed the map).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an unknown id or a depth that is not finite and positive.
    /// Sets keyframe `id`'s sky mask ([`Keyframe::with_sky`]).
    ///
    /// # Errors
    /// An unknown id; as [`Keyframe::with_sky`].
    pub fn set_sky(&mut self, id: KeyframeId, sky: ImageF32) -> Result<()> {
        let entry = self.entry_mut(id, "keyframe sky update")?;
        entry.keyframe.check_plane("keyframe.sky", &sky)?;
        entry.keyframe.sky = Some(sky);
        Ok(())
    }

    pub fn set_median_depth(&mut self, id: KeyframeId, median_depth: f64) -> Result<()> {
        check_median_depth("keyframe median depth update", median_depth)?;
        self.entry_mut(id, "keyframe median depth update")?
            .keyframe
            .median_depth = median_depth;
        Ok(())
    }

    /// Writes up to `count` distinct random keyframes from outside the window to `out` (cleared
    /// first): all of them, in id order, when there are at most `count`. Draws come from the
    /// store's seeded generator, so a run is reproducible.
    pub fn sample_outside(&mut self, count: usize, out: &mut Vec<KeyframeId>) {
        out.clear();
        let n = self.outside.len();
        if n <= count {
            out.extend_from_slice(&self.outside);
            return;
        }
        // n > count >= 0 and n fits u32 in practice; the rejection loop ends since count < n.
        let bound = u32::try_from(n).unwrap_or(u32::MAX);
        while out.len() < count {
            let id = self.outside[self.rng.below(bound) as usize];
            if !out.contains(&id) {
                out.push(id);
            }
        }
    }
}

#[cfg(test)]
mod tests;
