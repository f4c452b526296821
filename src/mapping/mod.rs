//! Mapping: the paper's second half (sec. III-C/D). This branch holds the insertion side: new
//! geometry by multi-view triangulation ([`triangulate`]), the insertion policy ([`insertion`]) and
//! the far-field sky model ([`sky`]).

pub mod insertion;
mod knn;
pub mod sky;
pub mod triangulate;

pub use insertion::{
    FramePoints, InitialScale, InsertionConfig, InsertionContext, InsertionReport, MapView,
    PoseLookup, insert_points,
};
