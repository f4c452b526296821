//! Procedural, non-periodic texture functions: integer hashing, 2D gradient noise on a hashed
//! lattice, and its fractal sum with footprint-aware band limiting.
//!
//! Lattice values come from a 64-bit hash of the integer cell coordinates and a seed, so there
//! is no permutation table and no period (short of 2^64 cells). Each octave has its own seed and
//! a sub-cell offset, so lattices of different octaves never line up.
//!
//! Band limiting: an octave whose wavelength is below twice the sampling footprint cannot be
//! represented and would only alias, so [`fbm`] fades it out (full weight at wavelength >= 2 x
//! footprint, none at <= 1 x) - the analytic analogue of mip-mapping. The normalisation uses all
//! octaves, so removing fine octaves lowers contrast (as a blur does) instead of boosting coarse
//! ones.

/// SplitMix64's finaliser, shared with the crate's generators.
pub(crate) use crate::rng::mix64;

/// Hash of a seed and two integers.
pub(crate) fn hash2(seed: u64, a: i64, b: i64) -> u64 {
    let h = mix64(seed ^ 0x9e37_79b9_7f4a_7c15);
    let h = mix64(h ^ (a as u64));
    mix64(h.wrapping_add(0x632b_e59b_d9b4_e019) ^ (b as u64))
}

/// Hash of a seed and three integers.
pub(crate) fn hash3(seed: u64, a: i64, b: i64, c: i64) -> u64 {
    mix64(hash2(seed, a, b) ^ (c as u64).wrapping_mul(0xd6e8_feb8_6659_fd93))
}

/// Maps a hash to a uniform number in [0, 1).
pub(crate) fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Sixteen unit gradient directions, 22.5 degrees apart.
const GRADIENTS: [(f64, f64); 16] = {
    // cos / sin of k * 22.5 degrees (spelled out: const trigonometry is unavailable).
    [
        (1.0, 0.0),
        (0.923_879_532_511_286_7, 0.382_683_432_365_089_8),
        (
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ),
        (0.382_683_432_365_089_8, 0.923_879_532_511_286_7),
        (0.0, 1.0),
        (-0.382_683_432_365_089_8, 0.923_879_532_511_286_7),
        (
            -std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ),
        (-0.923_879_532_511_286_7, 0.382_683_432_365_089_8),
        (-1.0, 0.0),
        (-0.923_879_532_511_286_7, -0.382_683_432_365_089_8),
        (
            -std::f64::consts::FRAC_1_SQRT_2,
            -std::f64::consts::FRAC_1_SQRT_2,
        ),
        (-0.382_683_432_365_089_8, -0.923_879_532_511_286_7),
        (0.0, -1.0),
        (0.382_683_432_365_089_8, -0.923_879_532_511_286_7),
        (
            std::f64::consts::FRAC_1_SQRT_2,
            -std::f64::consts::FRAC_1_SQRT_2,
        ),
        (0.923_879_532_511_286_7, -0.382_683_432_365_089_8),
    ]
};

/// Quintic fade `6t^5 - 15t^4 + 10t^3`: C2 across cell borders.
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// 2D gradient noise at (x, y) in lattice units; range [-1, 1], mean 0, zero at lattice points.
pub(crate) fn gradient_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let (fx, fy) = (x - xf, y - yf);
    let dot = |cx: i64, cy: i64, dx: f64, dy: f64| {
        let (gx, gy) = GRADIENTS[(hash2(seed, cx, cy) >> 60) as usize];
        gx * dx + gy * dy
    };
    let n00 = dot(ix, iy, fx, fy);
    let n10 = dot(ix + 1, iy, fx - 1.0, fy);
    let n01 = dot(ix, iy + 1, fx, fy - 1.0);
    let n11 = dot(ix + 1, iy + 1, fx - 1.0, fy - 1.0);
    let (u, v) = (fade(fx), fade(fy));
    let nx0 = n00 + u * (n10 - n00);
    let nx1 = n01 + u * (n11 - n01);
    // The extreme of 2D gradient noise with unit gradients is sqrt(1/2); rescale to [-1, 1].
    std::f64::consts::SQRT_2 * (nx0 + v * (nx1 - nx0))
}

/// Fractal sum of [`gradient_noise`] at a point in metres: `octaves` octaves from
/// `wavelength_m` down by halves, amplitude ratio `gain`, octaves finer than the footprint
/// faded out (see the module docs). Range [-1, 1].
pub(crate) fn fbm(
    seed: u64,
    x_m: f64,
    y_m: f64,
    wavelength_m: f64,
    octaves: u32,
    gain: f64,
    footprint_m: f64,
) -> f64 {
    let mut lambda = wavelength_m;
    let mut amp = 1.0;
    let (mut acc, mut norm) = (0.0, 0.0);
    for o in 0..octaves {
        norm += amp;
        let w = (lambda / footprint_m.max(1e-12) - 1.0).clamp(0.0, 1.0);
        if w > 0.0 {
            let s = mix64(seed.wrapping_add(u64::from(o).wrapping_mul(0x51_7cc1_b727_220a)));
            let (ox, oy) = (unit(s), unit(mix64(s)));
            acc += amp * w * gradient_noise(s, x_m / lambda + ox * 97.0, y_m / lambda + oy * 89.0);
        }
        lambda *= 0.5;
        amp *= gain;
    }
    acc / norm
}

/// Area coverage of a 1D box `[lo, hi]` by a pixel footprint of width `fw` centred at `x`: a box
/// filter of the indicator, so hard-edged patterns (lane markings, windows) are anti-aliased
/// analytically before supersampling.
pub(crate) fn coverage(x: f64, lo: f64, hi: f64, fw: f64) -> f64 {
    let fw = fw.max(1e-9);
    let a = (x - 0.5 * fw).max(lo);
    let b = (x + 0.5 * fw).min(hi);
    ((b - a) / fw).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_are_deterministic_and_spread() {
        assert_eq!(hash2(7, 3, -4), hash2(7, 3, -4));
        assert_ne!(hash2(7, 3, -4), hash2(8, 3, -4));
        assert_ne!(hash2(7, 3, -4), hash2(7, -4, 3));
        assert_ne!(hash3(1, 2, 3, 4), hash3(1, 2, 3, 5));
        let mean: f64 = (0..10_000).map(|i| unit(hash2(1, i, 0))).sum::<f64>() / 10_000.0;
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
    }

    #[test]
    fn gradient_noise_is_bounded_continuous_and_zero_on_lattice() {
        let mut max_abs = 0.0f64;
        for i in 0..20_000 {
            let x = unit(hash2(3, i, 1)) * 200.0 - 100.0;
            let y = unit(hash2(3, i, 2)) * 200.0 - 100.0;
            let n = gradient_noise(11, x, y);
            max_abs = max_abs.max(n.abs());
            // Lipschitz: the gradient is bounded (|grad| < 4 for this construction).
            let d = (gradient_noise(11, x + 1e-4, y) - n).abs();
            assert!(d < 4e-4, "jump {d} at ({x}, {y})");
        }
        assert!(max_abs <= 1.0 && max_abs > 0.5, "max {max_abs}");
        assert_eq!(gradient_noise(11, 5.0, -3.0), 0.0);
    }

    #[test]
    fn noise_is_not_periodic_on_lattice_shifts() {
        // A permutation-table noise repeats after 256 cells; this one must not: compare a row
        // with itself shifted by candidate periods.
        for period in [1i64, 16, 64, 256, 1024] {
            let mut diff = 0.0;
            for i in 0..500 {
                let x = i as f64 * 0.37 + 0.11;
                diff +=
                    (gradient_noise(5, x, 0.5) - gradient_noise(5, x + period as f64, 0.5)).abs();
            }
            assert!(
                diff / 500.0 > 0.1,
                "period {period}: mean diff {}",
                diff / 500.0
            );
        }
    }

    #[test]
    fn fbm_band_limits_with_the_footprint() {
        // With a footprint wider than every octave the texture is flat; with a tiny one it varies.
        let flat = fbm(2, 3.3, 4.4, 1.0, 5, 0.5, 10.0);
        assert_eq!(flat, 0.0);
        let mut var_fine = 0.0;
        let mut var_coarse = 0.0;
        for i in 0..2000 {
            let x = i as f64 * 0.013;
            var_fine += fbm(2, x, 0.3, 1.0, 6, 0.6, 1e-4).powi(2);
            var_coarse += fbm(2, x, 0.3, 1.0, 6, 0.6, 0.3).powi(2);
        }
        assert!(var_fine > var_coarse, "{var_fine} <= {var_coarse}");
    }

    #[test]
    fn coverage_is_the_box_filtered_indicator() {
        assert!((coverage(0.5, 0.0, 1.0, 0.2) - 1.0).abs() < 1e-12);
        assert_eq!(coverage(2.0, 0.0, 1.0, 0.2), 0.0);
        assert!((coverage(1.0, 0.0, 1.0, 0.2) - 0.5).abs() < 1e-12);
        assert!((coverage(0.95, 0.0, 1.0, 0.2) - 0.75).abs() < 1e-12);
        // A box thinner than the footprint covers its width / footprint.
        assert!((coverage(0.5, 0.45, 0.55, 1.0) - 0.1).abs() < 1e-12);
    }
}
