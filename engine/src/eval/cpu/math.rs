//! Activation functions the compiler can vectorize: a rational `tanh` (no `exp`, no branch) and
//! `sigmoid(x) = 0.5 * tanh(x / 2) + 0.5`. Scalar `exp`/`tanh` in the LSTM gates cost more than
//! every matrix product of a rollout together (docs/ARCHITECTURE.md section 5); these are a handful of
//! multiply-adds and one division, and run 16 lanes wide under AVX-512.
//!
//! The approximation is the classic odd rational minimax fit of degree 13/6 on `[-7.9, 7.9]`
//! (beyond that `tanh` is 1 in float32); its error is a few ulp (tested against `f32::tanh`).
//! [`exp`], for the attention's softmax, is `2^k 2^f` with the exponent `k` put into the float's
//! bits and a polynomial for `2^f`, `f` in `[-0.5, 0.5]`.

/// Past this magnitude `tanh` rounds to +-1 in float32.
const TANH_CLAMP: f32 = 7.905_311;

/// `tanh(x)`, max abs error about 1e-6 over all finite `x`.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    // NaN propagates through the clamp and the polynomial.
    let x = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p + -8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let p = x * p;
    let q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    p / q
}

/// `1 / (1 + exp(-x))` through [`tanh`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    0.5 * tanh(0.5 * x) + 0.5
}

/// `exp(x)`, relative error below 5e-6 for `x` in `[-87, 88]` (most of it the rounding of
/// `x log2(e)` at large `|x|`; clamped there: no infinities,
/// no subnormals). NaN gives NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // Adding 1.5 x 2^23 rounds to the nearest integer `k`, which then sits in the sum's low
    // mantissa bits: no floor and no (saturating) float-to-int conversion in the vector loops.
    const SHIFT: f32 = 12_582_912.0;
    const SHIFT_BITS: i32 = 0x4B40_0000;
    let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
    let r = t + SHIFT;
    let k = r - SHIFT;
    // 2^f = e^(f ln 2), Taylor to degree 6: the remainder is below 1.3e-7 for |f| <= 0.5.
    let g = (t - k) * std::f32::consts::LN_2;
    let p = g * (1.0 / 720.0) + 1.0 / 120.0;
    let p = g * p + 1.0 / 24.0;
    let p = g * p + 1.0 / 6.0;
    let p = g * p + 0.5;
    let p = g * p + 1.0;
    let p = g * p + 1.0;
    p * f32::from_bits(((r.to_bits() as i32).wrapping_sub(SHIFT_BITS - 127) << 23) as u32)
}

/// `atan(z)` for `z` in `[0, 1]` (Abramowitz & Stegun 4.4.49, error below 1e-5 rad).
#[inline(always)]
fn atan_unit(z: f32) -> f32 {
    let z2 = z * z;
    z * (0.999_866 + z2 * (-0.330_299_5 + z2 * (0.180_141 + z2 * (-0.085_133 + z2 * 0.020_835_1))))
}

/// `atan2(y, x)` in `(-pi, pi]`, branch-free (selects only), error below 1e-5 rad; `(0, 0)` gives 0.
#[inline(always)]
pub fn atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ax < ay { (ax, ay) } else { (ay, ax) };
    let z = if hi > 0.0 { lo / hi } else { 0.0 };
    let mut r = atan_unit(z);
    r = if ay > ax { std::f32::consts::FRAC_PI_2 - r } else { r };
    r = if x < 0.0 { std::f32::consts::PI - r } else { r };
    if y < 0.0 { -r } else { r }
}

/// `a` wrapped into `[-pi, pi]`.
#[inline(always)]
pub fn wrap(a: f32) -> f32 {
    a - std::f32::consts::TAU * (a * (1.0 / std::f32::consts::TAU)).round()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atan2_and_wrap_match_std() {
        let mut worst = 0.0f32;
        for i in 0..4000 {
            let a = i as f32 * 0.00157 - std::f32::consts::PI;
            for r in [1e-3f32, 0.5, 7.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((atan2(y, x) - y.atan2(x)).abs());
            }
            let b = a * 5.0;
            assert!(
                (wrap(b).sin() - b.sin()).abs() < 1e-4
                    && wrap(b).abs() <= std::f32::consts::PI + 1e-5
            );
        }
        assert!(worst < 2e-5, "worst atan2 error {worst}");
        assert_eq!(atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn tanh_matches_std_everywhere() {
        let mut worst = 0.0f32;
        let mut x = -20.0f32;
        while x < 20.0 {
            worst = worst.max((tanh(x) - x.tanh()).abs());
            x += 1e-3;
        }
        assert!(worst < 2e-6, "worst tanh error {worst}");
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(1e30), 1.0);
        assert_eq!(tanh(-1e30), -1.0);
        assert!(tanh(f32::NAN).is_nan());
    }

    #[test]
    fn exp_matches_std() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let exact = (x as f64).exp();
            worst = worst.max(((exp(x) as f64 - exact) / exact).abs());
            x += 1e-3;
        }
        assert!(worst < 5e-6, "worst relative exp error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e30) > 0.0 && exp(1e30).is_finite());
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn sigmoid_matches_definition() {
        let mut worst = 0.0f32;
        let mut x = -30.0f32;
        while x < 30.0 {
            let exact = 1.0 / (1.0 + (-x as f64).exp());
            worst = worst.max((sigmoid(x) as f64 - exact).abs() as f32);
            x += 1e-3;
        }
        assert!(worst < 2e-6, "worst sigmoid error {worst}");
    }
}
