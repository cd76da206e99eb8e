//! A counter-based random number generator: every random number is a pure function of
//! `(seed, counter)`, so a plan is the same whatever the thread count, and the GPU evaluator's
//! shader (which computes the same hash in `u32` arithmetic) draws the same samples from the
//! same seed. The mixing function is the PCG output permutation applied in three rounds over the
//! counter and both halves of the seed.
//!
//! Keep in sync with `shaders/rng.wgsl`.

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

/// `out[i] = normal(seed, first + i)` (counters wrap), 16 at a time with AVX-512 where the CPU
/// has it: the hashes and uniforms are the same bits as [`normal`]'s; `ln` and `cos` are
/// polynomials (Cephes' `logf`, a degree-11 sine) within a few float32 ulp of the library
/// functions, so a draw differs from [`normal`]'s by about 1e-6 at most.
pub fn normals(seed: u64, first: u32, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        x86::normals_checked(seed, first, out);
        return;
    }
    for (i, z) in out.iter_mut().enumerate() {
        *z = normal(seed, first.wrapping_add(i as u32));
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code, reason = "AVX-512 intrinsics behind a runtime feature check")]
mod x86 {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    #[inline]
    fn pcg16(x: __m512i) -> __m512i {
        let state = _mm512_add_epi32(
            _mm512_mullo_epi32(x, _mm512_set1_epi32(747_796_405)),
            _mm512_set1_epi32(2_891_336_453u32 as i32),
        );
        let shift = _mm512_add_epi32(_mm512_srli_epi32::<28>(state), _mm512_set1_epi32(4));
        let word = _mm512_mullo_epi32(
            _mm512_xor_si512(_mm512_srlv_epi32(state, shift), state),
            _mm512_set1_epi32(277_803_737),
        );
        _mm512_xor_si512(_mm512_srli_epi32::<22>(word), word)
    }

    /// [`super::uniform`] of 16 counters.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn uniform16(lo: __m512i, hi: __m512i, counter: __m512i) -> __m512 {
        let a = _mm512_xor_si512(pcg16(counter), lo);
        let b = _mm512_xor_si512(
            _mm512_add_epi32(pcg16(a), hi),
            _mm512_set1_epi32(0x9e37_79b9u32 as i32),
        );
        let bits = _mm512_srli_epi32::<8>(pcg16(b));
        let f = _mm512_add_ps(_mm512_cvtepi32_ps(bits), _mm512_set1_ps(0.5));
        _mm512_mul_ps(f, _mm512_set1_ps(1.0 / 16_777_216.0))
    }

    /// `ln(x)` for positive normal `x` (Cephes `logf`).
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn ln16(x: __m512) -> __m512 {
        let c = _mm512_set1_ps;
        // x = m 2^e with m in [0.5, 1), then m moved to [sqrt(1/2), sqrt(2)).
        let mut e = _mm512_getexp_ps(x); // floor(log2 x): x = m' 2^e, m' in [1, 2)
        let mut m = _mm512_getmant_ps::<_MM_MANT_NORM_1_2, _MM_MANT_SIGN_SRC>(x);
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, c(std::f32::consts::SQRT_2));
        m = _mm512_mask_mul_ps(m, big, m, c(0.5));
        e = _mm512_mask_add_ps(e, big, e, c(1.0));
        let x = _mm512_sub_ps(m, c(1.0));
        let z = _mm512_mul_ps(x, x);
        let mut y = c(7.037_683_6e-2);
        for k in [
            -1.151_461e-1,
            1.167_699_9e-1,
            -1.242_014_1e-1,
            1.424_932_3e-1,
            -1.666_805_8e-1,
            2.000_071_4e-1,
            -2.499_999_4e-1,
            3.333_333e-1,
        ] {
            y = _mm512_fmadd_ps(y, x, c(k));
        }
        y = _mm512_mul_ps(_mm512_mul_ps(y, x), z);
        y = _mm512_fmadd_ps(e, c(-2.121_944_4e-4), y);
        y = _mm512_fnmadd_ps(z, c(0.5), y);
        _mm512_fmadd_ps(e, c(0.693_359_4), _mm512_add_ps(x, y))
    }

    /// `cos(2 pi u)` for `u` in `[0, 1)`: `sin(2 pi (1/4 - |u - round(u)|))`, a degree-11 odd
    /// polynomial on `[-pi/2, pi/2]`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn cos_turn16(u: __m512) -> __m512 {
        let c = _mm512_set1_ps;
        let t = _mm512_sub_ps(u, _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT }>(u));
        let t = _mm512_abs_ps(t);
        let z = _mm512_mul_ps(_mm512_sub_ps(c(0.25), t), c(std::f32::consts::TAU));
        let z2 = _mm512_mul_ps(z, z);
        let mut p = c(-2.505_210_8e-8);
        for k in [2.755_731_9e-6, -1.984_127e-4, 8.333_333e-3, -1.666_666_7e-1] {
            p = _mm512_fmadd_ps(p, z2, c(k));
        }
        _mm512_fmadd_ps(_mm512_mul_ps(p, z2), z, z)
    }

    /// [`normals`] after the caller checked avx512f.
    pub(super) fn normals_checked(seed: u64, first: u32, out: &mut [f32]) {
        // SAFETY: the caller checked that the CPU has avx512f.
        unsafe { normals(seed, first, out) }
    }

    /// # Safety
    /// avx512f present.
    #[target_feature(enable = "avx512f")]
    unsafe fn normals(seed: u64, first: u32, out: &mut [f32]) {
        let lo = _mm512_set1_epi32(seed as u32 as i32);
        let hi = _mm512_set1_epi32((seed >> 32) as u32 as i32);
        let lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        for (chunk, block) in out.chunks_mut(16).enumerate() {
            let base = first.wrapping_add(16 * chunk as u32);
            let counter = _mm512_add_epi32(_mm512_set1_epi32(base as i32), lanes);
            let twice = _mm512_add_epi32(counter, counter);
            let u1 = uniform16(lo, hi, twice);
            let u2 = uniform16(lo, hi, _mm512_add_epi32(twice, _mm512_set1_epi32(1)));
            let r = _mm512_sqrt_ps(_mm512_mul_ps(_mm512_set1_ps(-2.0), ln16(u1)));
            let z = _mm512_mul_ps(r, cos_turn16(u2));
            let mask: u16 = if block.len() == 16 { 0xffff } else { (1u16 << block.len()) - 1 };
            // SAFETY: the mask covers exactly the block's elements.
            unsafe { _mm512_mask_storeu_ps(block.as_mut_ptr(), mask, z) };
        }
    }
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
    fn batched_normals_match_the_scalar_ones() {
        for (seed, first) in [(42u64, 0u32), (0x1234_5678_9abc_def0, u32::MAX - 20), (7, 1000)] {
            let mut out = vec![0.0f32; 1000 + 7];
            normals(seed, first, &mut out);
            for (i, &z) in out.iter().enumerate() {
                let want = normal(seed, first.wrapping_add(i as u32));
                assert!(
                    (z - want).abs() <= 2e-6 * want.abs().max(1.0),
                    "seed {seed} counter {}: {z} vs {want}",
                    first.wrapping_add(i as u32)
                );
            }
        }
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
