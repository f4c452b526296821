//! The one timestamp type of the crate: integer nanoseconds.
//!
//! Seconds appear only in file formats (TUM, KITTI `times.txt`); everything inside the crate
//! carries [`Timestamp`].

/// A point in time in integer nanoseconds (on the sensor's or dataset's clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(pub i64);

impl Timestamp {
    /// From nanoseconds.
    pub const fn from_nanos(ns: i64) -> Self {
        Self(ns)
    }

    /// Nanoseconds.
    pub const fn nanos(self) -> i64 {
        self.0
    }

    /// From seconds (file formats), rounded to the nearest nanosecond. `None` if not finite or
    /// out of the i64 range.
    pub fn from_secs_f64(s: f64) -> Option<Self> {
        let ns = (s * 1e9).round();
        if ns.is_finite() && ns.abs() < 9.2e18 {
            Some(Self(ns as i64))
        } else {
            None
        }
    }

    /// Seconds (for file formats and display).
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }
}

impl std::fmt::Display for Timestamp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.9} s", self.as_secs_f64())
    }
}
