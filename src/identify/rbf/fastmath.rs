//! `exp` and `1 / sqrt` written so that loops over them vectorise quickly.
//!
//! The standard library's `f64::exp` is a call into libm, which stops the compiler from
//! vectorising the kernel loops of a batch prediction; `1.0 / x.sqrt()` vectorises but a vector
//! square root and a vector division take tens of cycles each, and the inverse multiquadric
//! kernel needs both for every neuron and state. [`inv_sqrt`] is the classic bit-level first
//! guess refined by four Newton steps (multiplications and additions only).
//!
//! For [`exp`]: [`exp`] is the textbook method (Cody and
//! Waite range reduction `x = k ln 2 + r`, `|r| <= ln 2 / 2`, a degree-12 Taylor polynomial for
//! `e^r`, and the scale `2^k` built from the exponent bits) in branch-free IEEE arithmetic
//! only, so every lane of a vector computes exactly what the scalar code computes: the scalar
//! and batch predictions of a model agree bit for bit on their activations, on any CPU.
//!
//! Accuracy: within 2 ulp of the correctly rounded value on the kernels' range (tested against
//! `f64::exp` below). Arguments below -708 return `e^-708` (about 3e-308) instead of a
//! subnormal or zero, an absolute error under 1e-307; arguments above 709 saturate likewise.

const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// `ln 2` split so that `k * LN2_HI` is exact for the `k` that occur (fdlibm's constants,
/// 6.93147180369123816490e-01 and 1.90821492927058770002e-10).
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
/// `1.5 * 2^52`: adding it rounds to an integer held in the low mantissa bits.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

/// `1 / j!` for `j = 12 .. 0`, highest first (Horner order).
const TAYLOR: [f64; 13] = [
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
    1.0,
    1.0,
];

/// `e^x` for finite `x` (see the module docs for the range and accuracy).
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let x = x.clamp(-708.0, 709.0);
    // Round x / ln 2 to the nearest integer k; t holds k in its low mantissa bits.
    let t = x * LOG2_E + ROUNDER;
    let k = t - ROUNDER;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let mut p = TAYLOR[0];
    for c in &TAYLOR[1..] {
        p = p * r + c;
    }
    // 2^k: the low 12 bits of (bits(t) + 1023) are k + 1023 (in 1..=2046 for the clamped x).
    let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    p * scale
}

/// `1 / sqrt(x)` for finite `x >= 1` (the inverse multiquadric's `1 + s`): within 4 ulp of
/// the correctly rounded value (tested against `1.0 / x.sqrt()` below).
///
/// The first guess `0x5fe6eb50c7b537a9 - bits(x) / 2` (Lomont's constant for doubles) is
/// within 3.5 % of the result; each Newton step `y (1.5 - 0.5 x y^2)` squares the relative
/// error (3.5e-2, 1.8e-3, 5e-6, 4e-11, then round-off).
#[inline(always)]
pub fn inv_sqrt(x: f64) -> f64 {
    let half = 0.5 * x;
    let mut y = f64::from_bits(0x5fe6_eb50_c7b5_37a9 - (x.to_bits() >> 1));
    for _ in 0..4 {
        y *= 1.5 - half * y * y;
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn agrees_with_libm_within_two_ulp() {
        let mut worst = 0;
        let mut x = -700.0;
        while x < 700.0 {
            worst = worst.max(ulps(exp(x), x.exp()));
            x += 0.012_345_678_9;
        }
        // The kernels' range, densely.
        let mut x = -40.0;
        while x <= 0.0 {
            worst = worst.max(ulps(exp(x), x.exp()));
            x += 1.0e-4;
        }
        assert!(worst <= 2, "worst error {worst} ulp");
    }

    #[test]
    fn inv_sqrt_agrees_with_sqrt_and_division_within_four_ulp() {
        let mut worst = 0;
        let mut x = 1.0;
        while x < 1.0e12 {
            worst = worst.max(ulps(inv_sqrt(x), 1.0 / x.sqrt()));
            x *= 1.000_37;
        }
        let mut x = 1.0;
        while x < 50.0 {
            worst = worst.max(ulps(inv_sqrt(x), 1.0 / x.sqrt()));
            x += 1.0e-4;
        }
        assert!(worst <= 4, "worst error {worst} ulp");
        assert_eq!(inv_sqrt(1.0), 1.0);
        assert_eq!(inv_sqrt(4.0), 0.5);
    }

    #[test]
    fn exact_points_and_saturation() {
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-0.0), 1.0);
        assert!((exp(1.0) - std::f64::consts::E).abs() <= f64::EPSILON * 3.0);
        let tiny = exp(-1.0e6);
        assert!(tiny > 0.0 && tiny < 1.0e-307, "{tiny}");
        assert!(exp(1.0e6).is_finite());
        assert!(exp(-708.0) > 0.0);
    }

    #[test]
    fn monotone_on_a_fine_grid() {
        let mut prev = 0.0;
        let mut x = -30.0;
        while x < 1.0 {
            let e = exp(x);
            assert!(e >= prev, "exp({x}) = {e} < {prev}");
            prev = e;
            x += 1.0e-3;
        }
    }
}
