//! The Gaussian map and everything that owns its memory: storage (`map`), the unit of length
//! (`scene_scale`), the memory budget (`budget`) and PLY export/import (`ply`).

pub(crate) mod budget;
pub(crate) mod coarsen;
pub(crate) mod map;
pub(crate) mod ply;
pub(crate) mod scene_scale;
pub(crate) mod voxel;

pub use budget::{BudgetGate, MapBudget};
pub use map::{Gaussian, GaussianMap, GaussianSlices, ParamGroup};
pub use ply::{load_ply, read_ply, save_ply, write_ply};
pub use scene_scale::{DensifyExtents, DensifyPhase, SceneScale};
