//! Mapping: the paper's second half (sections III-C/D), run per keyframe on the mapper's thread
//! (or inline in deterministic mode).
//!
//! # What happens at a keyframe
//! ```text
//! tracker ──keyframe (image at mapping resolution, T_cw, exposure, touched counts)──▶
//!   1. window        KeyframeStore::insert: the keyframe joins the local window W (|W| = 8);
//!                    at most one window keyframe is evicted (overlap coefficient <= 0.3 against
//!                    the newest, else the DSO-style distance score); evicted keyframes stay
//!                    available, up to a cap, as the "random older keyframes" of the BA
//!   2. learning rate AdaptiveLr::on_keyframe: the rotation since the previous keyframe moves the
//!                    position-lr counter back (eq. 10 of the paper)
//!   3. scale         new geometry in map units: tracks triangulated with the window's poses
//!                    (sparse sources), a robust per-keyframe fit of a dense source's depth to the
//!                    rendered depth ([`dense`]); the pointmap prior's per-pair scale (fit or the
//!                    paper's chained mapper, eq. 9-10) is estimated in [`scale`] and handed to
//!                    the tracker by the system (`system::pair_scale`)
//!   4. insertion     confident points where the map does not explain the pixel, hierarchically
//!                    subsampled, through the budget gate
//!   5. local BA      Gaussians + the newest window poses + exposures over the window and two
//!                    random older keyframes per iteration, L1 + lambda_iso L_iso; densify/prune
//!   6. visibility    the window keyframes' touched sets are refreshed from the BA's renders
//!                    (KeyframeStore::set_visibility) and remapped when Gaussians are pruned
//!                    (KeyframeStore::retain_gaussians)
//! ```
//! The mapper then publishes a map snapshot for the tracker.
//!
//! # Modules
//! - [`mapper`]: [`mapper::Mapper`], the per-keyframe orchestration of everything below, and
//!   [`initializer`], the two-view start of a sparse map.
//! - [`ba`]: the local-window bundle adjustment; [`densify`] (clone/split/prune), [`iso`] (the
//!   isotropic regulariser, eq. 11-12), [`background`] (the learnable background colour).
//! - [`insertion`]: the insertion policy; [`triangulate`]: multi-view triangulation of persistent
//!   tracks with the window's map-scale poses; [`dense`]: a dense source's keyframe points at the
//!   map's scale; [`sky`]: the sky-mask heuristic and far-field Gaussians for the sky.
//! - [`keyframes`]: [`Keyframe`] (image, intrinsics, pose, exposure, mask, sky mask, median depth,
//!   sparse track observations) and [`KeyframeStore`] (the window, the retained older keyframes, seeded
//!   sampling, the pose/exposure update API).
//! - [`window`]: the window's eviction rule on per-Gaussian visibility sets ([`Visibility`],
//!   [`WindowConfig`], [`select_eviction`]).
//! - [`lr`]: the adaptive learning rate of eq. 10 ([`AdaptiveLr`]).
//! - [`scale`]: scale of new geometry and of the pointmap prior, in map units ([`fit_depth_scale`],
//!   [`ChainedScaleMapper`], the per-pair estimator of `mapping.pointmap_scale`).
//!
//! The keyframe *decision* belongs to the tracker (`crate::tracking::keyframe_policy`): it sees the
//! frame first and must not wait for the mapper.
//!
//! # Units
//! Every length here is in map units (`gaussians::SceneScale`); thresholds on translations are
//! fractions of the live median rendered depth, so they need no scale of their own.

pub mod ba;
pub mod background;
pub mod dense;
pub mod densify;
pub mod depth_fill;
pub mod initializer;
pub mod insertion;
pub mod iso;
pub mod keyframes;
mod knn;
pub mod lr;
pub mod mapper;
pub mod metric_scale;
pub(crate) mod road_plane;
pub mod scale;
pub mod sky;
pub mod triangulate;
pub mod window;

pub use dense::DenseCandidates;
