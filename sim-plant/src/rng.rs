//! A small deterministic random generator for the sensor noise.
//!
//! Written out here instead of depending on `rand` so the noise sequence for a seed is
//! fixed by this file alone: a dependency upgrade can never change a recorded trace.
//! xoshiro256** (Blackman and Vigna) seeded through SplitMix64, and Box-Muller for the
//! normal deviates.

/// SplitMix64: turns one 64-bit seed into a well-mixed stream, used only to seed xoshiro
/// (its authors' recommendation: xoshiro must not start from a mostly-zero state).
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// xoshiro256**: the uniform generator behind the noise.
#[derive(Debug, Clone)]
pub struct Xoshiro256StarStar {
    s: [u64; 4],
}

impl Xoshiro256StarStar {
    /// Seeds the four state words from SplitMix64, so every seed (0 included) is usable.
    pub fn seed_from_u64(seed: u64) -> Self {
        let mut sm = SplitMix64::new(seed);
        Self {
            s: [sm.next_u64(), sm.next_u64(), sm.next_u64(), sm.next_u64()],
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in (0, 1]: never 0, so `ln` in Box-Muller is always finite.
    pub fn next_open01(&mut self) -> f64 {
        // The top 53 bits give every representable multiple of 2^-53; adding one moves the
        // range from [0, 1) to (0, 1].
        ((self.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64)
    }
}

/// Standard normal deviates by Box-Muller, keeping the second value of each pair.
#[derive(Debug, Clone)]
pub struct Gaussian {
    uniform: Xoshiro256StarStar,
    spare: Option<f64>,
}

impl Gaussian {
    pub fn new(seed: u64) -> Self {
        Self {
            uniform: Xoshiro256StarStar::seed_from_u64(seed),
            spare: None,
        }
    }

    /// One N(0, 1) deviate.
    pub fn next_standard(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let u1 = self.uniform.next_open01();
        let u2 = self.uniform.next_open01();
        let radius = (-2.0 * u1.ln()).sqrt();
        let angle = std::f64::consts::TAU * u2;
        self.spare = Some(radius * angle.sin());
        radius * angle.cos()
    }
}

#[cfg(test)]
// Tests fail loudly on a broken fixture; that is what unwrap is for there.
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_reference_vector() {
        // First outputs for seed 1234567 from the reference C implementation.
        let mut sm = SplitMix64::new(1_234_567);
        assert_eq!(sm.next_u64(), 6_457_827_717_110_365_317);
        assert_eq!(sm.next_u64(), 3_203_168_211_198_807_973);
    }

    #[test]
    fn same_seed_same_stream_other_seed_other_stream() {
        let mut a = Gaussian::new(7);
        let mut b = Gaussian::new(7);
        let mut c = Gaussian::new(8);
        let xs: Vec<u64> = (0..100).map(|_| a.next_standard().to_bits()).collect();
        let ys: Vec<u64> = (0..100).map(|_| b.next_standard().to_bits()).collect();
        let zs: Vec<u64> = (0..100).map(|_| c.next_standard().to_bits()).collect();
        assert_eq!(xs, ys);
        assert_ne!(xs, zs);
    }

    #[test]
    fn gaussian_has_unit_variance_and_zero_mean() {
        let mut g = Gaussian::new(42);
        let n = 200_000;
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for _ in 0..n {
            let z = g.next_standard();
            sum += z;
            sum_sq += z * z;
        }
        let mean = sum / n as f64;
        let var = sum_sq / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
    }

    #[test]
    fn uniform_is_never_zero() {
        let mut u = Xoshiro256StarStar::seed_from_u64(0);
        for _ in 0..10_000 {
            let x = u.next_open01();
            assert!(x > 0.0 && x <= 1.0);
        }
    }
}
