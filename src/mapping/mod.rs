//! Mapping: the local-window bundle adjustment ([`ba`]), densification and pruning
//! ([`densify`]), the isotropic regulariser ([`iso`]) and the background model
//! ([`background`]).

pub mod ba;
pub mod background;
pub mod densify;
pub mod iso;
