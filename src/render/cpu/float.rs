//! The scalar type of the CPU rasterizer's maths: `f32` in production, `f64` for the tests'
//! finite differences.
//!
//! A deliberately small private trait rather than `nalgebra::RealField`: the hot loops need only
//! a handful of operations, and a short trait keeps every one of them visibly inlined.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// A floating-point scalar (`f32` or `f64`).
pub(crate) trait Float:
    Copy
    + Debug
    + Default
    + Send
    + Sync
    + 'static
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// Machine epsilon.
    const EPSILON: Self;
    /// From an `f64` constant or camera parameter (rounds for `f32`).
    fn from_f64(v: f64) -> Self;
    /// From an `f32` map parameter (exact for both types).
    fn from_f32(v: f32) -> Self;
    /// From a pixel offset (exact below 2^24).
    fn from_i32(v: i32) -> Self;
    /// To `f64` (exact for both types).
    fn to_f64(self) -> f64;
    /// To `f32` (rounds for `f64`).
    fn to_f32(self) -> f32;
    /// `e^self`.
    fn exp(self) -> Self;
    /// `e^self` for `self <= 0` as the compositing loops use it: for `f32` a branch-free
    /// Cody-Waite + degree-7 polynomial (relative error ~2e-7, vectorisable, unlike a libm
    /// call); for `f64` the standard `exp`. Inputs below ~-87.3 give ~1e-38 (never an alpha).
    fn exp_splat(self) -> Self;
    /// Natural logarithm.
    fn ln(self) -> Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Smallest integer >= self.
    fn ceil(self) -> Self;
    /// Largest integer <= self.
    fn floor(self) -> Self;
    /// Neither NaN nor infinite.
    fn is_finite(self) -> bool;
    /// The larger of the two (the non-NaN one if one is NaN).
    fn max(self, o: Self) -> Self;
    /// The smaller of the two (the non-NaN one if one is NaN).
    fn min(self, o: Self) -> Self;
}

macro_rules! impl_float {
    ($t:ty, $exp_splat:expr) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const EPSILON: Self = <$t>::EPSILON;
            #[inline(always)]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline(always)]
            fn from_f32(v: f32) -> Self {
                v as $t
            }
            #[inline(always)]
            fn from_i32(v: i32) -> Self {
                v as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn to_f32(self) -> f32 {
                self as f32
            }
            #[inline(always)]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline(always)]
            fn exp_splat(self) -> Self {
                $exp_splat(self)
            }
            #[inline(always)]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn ceil(self) -> Self {
                <$t>::ceil(self)
            }
            #[inline(always)]
            fn floor(self) -> Self {
                <$t>::floor(self)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline(always)]
            fn max(self, o: Self) -> Self {
                <$t>::max(self, o)
            }
            #[inline(always)]
            fn min(self, o: Self) -> Self {
                <$t>::min(self, o)
            }
        }
    };
}

impl_float!(f32, exp_f32);
impl_float!(f64, f64::exp);

/// `e^x` in `f32`, branch-free (Cephes' `expf` scheme): `x = n ln2 + r` with `n` rounded by the
/// 1.5 * 2^23 trick and `ln2` split in two (Cody-Waite), `e^r` by its degree-7 minimax-style
/// polynomial, `2^n` assembled in the exponent bits.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // Written as compare-selects (maxps/minps); NaN maps to the lower bound.
    let x = if x > -87.336_55 { x } else { -87.336_55 };
    let x = if x < 88.0 { x } else { 88.0 };
    let rounded = x * LOG2E + ROUND;
    let n = rounded - ROUND;
    // The low mantissa bits of `rounded` hold n + 2^22: integer ops only (a float-to-int
    // cast is saturating in Rust and would keep the loop from vectorising).
    let n_bits = rounded.to_bits().wrapping_sub(0x4b40_0000);
    let r = (x - n * C1) - n * C2;
    let p = ((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

#[cfg(test)]
mod tests {
    use super::exp_f32;

    #[test]
    fn exp_f32_is_accurate_over_the_splat_range() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let want = f64::from(x).exp();
            let got = f64::from(exp_f32(x));
            worst = worst.max(((got - want) / want).abs());
            x += 1.0e-3;
        }
        assert!(worst < 3e-7, "relative error {worst:e}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), exp_f32(-100.0));
        assert!(exp_f32(-100.0) < 1e-37);
    }
}
