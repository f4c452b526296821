//! The crate's seeded pseudo-random generators, written out here so that every run and every test
//! draws the same numbers on every platform without a `rand` dependency.
//!
//! - [`Pcg32`] is the production sampler (RANSAC, and the mapping's and pipeline's sampling): its
//!   streams are part of what a deterministic run reproduces.
//! - [`mix64`] is SplitMix64's finaliser, the hash behind the synthetic dataset's textures.
//! - `SplitMix64` and `Lcg64` (tests only) make test inputs. Each test's thresholds were set on
//!   the numbers it draws, so the variants the tests were written with (seeding, float conversion,
//!   Box-Muller form) are separate methods, each reproducing its stream exactly.

/// PCG32 (XSH-RR, O'Neill 2014): a tiny, seedable, portable generator, so that every run with the
/// same seed draws the same samples on every platform.
#[derive(Debug, Clone)]
pub(crate) struct Pcg32 {
    state: u64,
    inc: u64,
}

impl Pcg32 {
    const MULTIPLIER: u64 = 6_364_136_223_846_793_005;

    /// A generator seeded with `seed` (stream fixed).
    pub(crate) fn new(seed: u64) -> Self {
        let mut rng = Self {
            state: 0,
            inc: (0xda3e_39cb_94b9_5bdb << 1) | 1,
        };
        rng.next_u32();
        rng.state = rng.state.wrapping_add(seed);
        rng.next_u32();
        rng
    }

    /// The next 32 random bits.
    pub(crate) fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old.wrapping_mul(Self::MULTIPLIER).wrapping_add(self.inc);
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        let rot = (old >> 59) as u32;
        xorshifted.rotate_right(rot)
    }

    /// Uniform in `0..n` without modulo bias (Lemire's method with rejection); `n` must be > 0.
    pub(crate) fn below(&mut self, n: u32) -> u32 {
        debug_assert!(n > 0);
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = u64::from(self.next_u32()) * u64::from(n);
            if (m as u32) >= threshold {
                return (m >> 32) as u32;
            }
        }
    }

    /// Uniform in [0, 1) with 53 random bits; used by the tests' synthetic data.
    #[cfg(test)]
    pub(crate) fn next_f64(&mut self) -> f64 {
        let hi = u64::from(self.next_u32()) << 21;
        let lo = u64::from(self.next_u32()) >> 11;
        (hi | lo) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal deviate (Box-Muller); used by the tests' synthetic data.
    #[cfg(test)]
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // (0, 1]
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Fills `out` with distinct indices in `0..n` (rejection; `out.len()` is small and `<= n`).
    pub(crate) fn sample_distinct(&mut self, n: usize, out: &mut [usize]) {
        debug_assert!(out.len() <= n);
        let bound = u32::try_from(n).unwrap_or(u32::MAX);
        for k in 0..out.len() {
            loop {
                let c = self.below(bound) as usize;
                if !out[..k].contains(&c) {
                    out[k] = c;
                    break;
                }
            }
        }
    }
}

/// SplitMix64's finaliser (Steele, Lea & Flood 2014): a bijective 64-bit mix with full avalanche.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// SplitMix64: a Weyl sequence with step [`SplitMix64::GAMMA`] through [`mix64`]; small, seeded,
/// good enough for test inputs.
#[cfg(test)]
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64 {
    state: u64,
}

#[cfg(test)]
impl SplitMix64 {
    /// The Weyl step, `2^64 / phi` (odd).
    pub(crate) const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

    /// A generator whose state is `seed` itself.
    pub(crate) fn from_state(state: u64) -> Self {
        Self { state }
    }

    /// A generator seeded with `seed * GAMMA ^ 0xd1b5_4a32_d192_ed03`, so that small consecutive
    /// seeds start far apart (the geometry tests' seeding).
    pub(crate) fn new(seed: u64) -> Self {
        Self::from_state(seed.wrapping_mul(Self::GAMMA) ^ 0xd1b5_4a32_d192_ed03)
    }

    /// A generator seeded with `seed ^ GAMMA` (the render tests' seeding).
    pub(crate) fn from_seed_xor_gamma(seed: u64) -> Self {
        Self::from_state(seed ^ Self::GAMMA)
    }

    /// The next 64 random bits.
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(Self::GAMMA);
        mix64(self.state)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1) as an `f32` with 24 random bits (the top ones).
    pub(crate) fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform in the cube [-1, 1)^3.
    pub(crate) fn cube3(&mut self) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(
            self.range(-1.0, 1.0),
            self.range(-1.0, 1.0),
            self.range(-1.0, 1.0),
        )
    }

    /// Uniform on the unit sphere (rejection sampling in the cube).
    pub(crate) fn unit3(&mut self) -> nalgebra::Vector3<f64> {
        loop {
            let v = self.cube3();
            let n = v.norm();
            if n > 0.1 && n <= 1.0 {
                return v / n;
            }
        }
    }

    /// Standard normal deviate (Box-Muller, `u1 = 1 - uniform()` in (0, 1], then `u2`).
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
    }

    /// Standard normal deviate (Box-Muller with `u1 = uniform()` floored at `1e-300`, then `u2`):
    /// the render tests' form.
    pub(crate) fn normal_floored(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Knuth's 64-bit MMIX linear congruential generator, read through its top 24 bits: the
/// generator of the SSIM, PLY and Gaussian-Adam tests.
#[cfg(test)]
#[derive(Debug, Clone)]
pub(crate) struct Lcg64 {
    state: u64,
}

#[cfg(test)]
impl Lcg64 {
    /// A generator whose state is `state` itself.
    pub(crate) fn from_state(state: u64) -> Self {
        Self { state }
    }

    /// Uniform in [0, 1) as an `f32`: one LCG step, then its top 24 bits.
    pub(crate) fn uniform_f32(&mut self) -> f32 {
        self.state = self
            .state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.state >> 40) as f32) / (1u64 << 24) as f32
    }

    /// Uniform in [-1, 1) as an `f32`: `2 * uniform_f32() - 1`.
    pub(crate) fn symmetric_f32(&mut self) -> f32 {
        self.uniform_f32() * 2.0 - 1.0
    }
}
