//! A counter-based random number generator: every random number is a pure function of
//! `(seed, counter)`, so a plan is the same whatever the thread count, and the GPU evaluator's
//! shader (which computes the same hash in `u32` arithmetic) draws the same samples from the
//! same seed. The mixing function is the PCG output permutation applied in three rounds over the
//! counter and both halves of the seed.
//!
//! Keep in sync with `shaders/rng.wgsl` once it exists (issue "Compute-shader evaluator").

/// PCG's output permutation (RXS-M-XS) on 32 bits.
#[inline(always)]
pub fn pcg_hash(x: u32) -> u32 {
    let state = x.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// 32 random bits for `counter` under `seed`.
#[inline(always)]
pub fn random_u32(seed: u64, counter: u32) -> u32 {
    let (lo, hi) = (seed as u32, (seed >> 32) as u32);
    pcg_hash(pcg_hash(pcg_hash(counter) ^ lo).wrapping_add(hi) ^ 0x9e37_79b9)
}

/// Uniform in `(0, 1)`: 24 random bits, centred in their interval so 0 never comes out.
#[inline(always)]
pub fn uniform(seed: u64, counter: u32) -> f32 {
    ((random_u32(seed, counter) >> 8) as f32 + 0.5) * (1.0 / 16_777_216.0)
}

/// Standard normal (Box-Muller on counters `2 c` and `2 c + 1`).
#[inline(always)]
pub fn normal(seed: u64, counter: u32) -> f32 {
    let u1 = uniform(seed, counter.wrapping_mul(2));
    let u2 = uniform(seed, counter.wrapping_mul(2).wrapping_add(1));
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A seed for one use (`stream`, e.g. a CEM round) derived from a request's seed.
pub fn substream(seed: u64, stream: u32) -> u64 {
    let lo = random_u32(seed, stream.wrapping_mul(2));
    let hi = random_u32(seed ^ 0x5bd1_e995_1234_5678, stream.wrapping_mul(2).wrapping_add(1));
    ((hi as u64) << 32) | lo as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_and_normal_have_the_right_moments() {
        let n = 200_000u32;
        let (mut su, mut sn, mut sn2) = (0.0f64, 0.0f64, 0.0f64);
        for c in 0..n {
            let u = uniform(42, c);
            assert!(u > 0.0 && u < 1.0);
            su += u as f64;
            let z = normal(42, c) as f64;
            sn += z;
            sn2 += z * z;
        }
        let n = n as f64;
        assert!((su / n - 0.5).abs() < 0.005, "uniform mean {}", su / n);
        assert!((sn / n).abs() < 0.01, "normal mean {}", sn / n);
        assert!((sn2 / n - 1.0).abs() < 0.02, "normal variance {}", sn2 / n);
    }

    #[test]
    fn pure_function_of_seed_and_counter() {
        assert_eq!(random_u32(7, 3), random_u32(7, 3));
        assert_ne!(random_u32(7, 3), random_u32(8, 3));
        assert_ne!(random_u32(7, 3), random_u32(7, 4));
        assert_ne!(random_u32(1 << 32, 3), random_u32(0, 3), "the high half of the seed matters");
        assert_ne!(substream(7, 0), substream(7, 1));
    }
}
