//! The per-image affine brightness model `I' = exp(a) I + b`: a rendered image `I` is compared
//! with an observed one as `exp(a) I + b` (render module docs, "Exposure"). The tracker fits
//! `(a, b)` per frame, the keyframe store keeps one per keyframe and the local BA refines them.
//! A plain value type with no dependencies, so every layer that carries an exposure may name it.

/// The affine exposure `(a, b)` of one image: the render compares as `exp(log_gain) I + bias`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Exposure {
    /// `a`: the log of the multiplicative gain.
    pub log_gain: f64,
    /// `b`: the additive offset (in image intensity units).
    pub bias: f64,
}

impl Exposure {
    /// The neutral exposure `(0, 0)`: gain 1, no offset.
    pub const IDENTITY: Self = Self {
        log_gain: 0.0,
        bias: 0.0,
    };

    /// The exposure `(a, b) = (log_gain, bias)`.
    pub const fn new(log_gain: f64, bias: f64) -> Self {
        Self { log_gain, bias }
    }

    /// Whether both components are finite.
    pub fn is_finite(&self) -> bool {
        self.log_gain.is_finite() && self.bias.is_finite()
    }
}
