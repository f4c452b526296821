//! The Gaussian map and everything that owns its memory.

pub mod map;

pub use map::{Gaussian, GaussianMap};
