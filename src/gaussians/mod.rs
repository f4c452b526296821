//! The Gaussian map and everything that owns its memory: storage ([`map`]), the unit of length
//! ([`scene_scale`]), the memory budget ([`budget`]) and PLY export/import ([`ply`]).

pub mod budget;
pub mod map;
pub mod ply;
pub mod scene_scale;

pub use budget::{BudgetGate, MapBudget};
pub use map::{Gaussian, GaussianMap, GaussianSlices, ParamGroup};
pub use scene_scale::{DensifyExtents, DensifyPhase, SceneScale};
