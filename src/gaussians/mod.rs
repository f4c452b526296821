//! The Gaussian map and everything that owns its memory: storage ([`map`]), the unit of length
//! ([`scene_scale`]), the memory budget ([`budget`]) and PLY export/import ([`ply`]).

pub mod budget;
pub mod coarsen;
pub mod map;
pub mod ply;
pub mod scene_scale;
pub mod voxel;

pub use budget::{BudgetGate, MapBudget};
pub use coarsen::{CoarsenConfig, CoarsenInputs, CoarsenReport};
pub use map::{Gaussian, GaussianMap, GaussianSlices, ParamGroup};
pub use scene_scale::{DensifyExtents, DensifyPhase, SceneScale};
pub use voxel::{VoxelConfig, VoxelHierarchy};
