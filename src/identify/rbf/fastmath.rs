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
//! and batch predictions of a model agree bit for bit on their activations, on any CPU. The
//! polynomial's Horner steps are fused multiply-adds (`f64::mul_add`, one rounding each, so the
//! same result on every path): vector instructions inside the FMA kernels, a library call in
//! the portable ones (slower, equal).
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
        p = p.mul_add(r, *c);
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

/// `col = e^(-s/2)` for `s = max(col + n + cn, 0) inv` in double precision, as the kernels'
/// loops compute it (`n` at least as long as `col`).
#[inline(always)]
pub fn gaussians<const WIDE: bool, const FMA: bool>(
    _isa: super::gemm::Isa<WIDE, FMA>,
    col: &mut [f64],
    n: &[f64],
    cn: f64,
    inv: f64,
) {
    for (o, n) in col.iter_mut().zip(n) {
        *o = exp(-0.5 * ((*o + n + cn).max(0.0) * inv));
    }
}

/// Single-precision kernels: the Gaussian's `exp` in `f32` arithmetic, on 16 lanes with AVX-512
/// and 8 with AVX2, for the single-precision evaluation
/// ([`Accuracy::Single`](crate::identify::rbf::Accuracy::Single)).
///
/// A model's own error (about 1 % of the torque) is some 1e5 times the `f32` round-off of an
/// activation (about 1e-7 relative); the distances before it and the output weights after it
/// are in `f32` too, so the predictions move by round-off of that order times the weights'
/// sum of magnitudes (about 1e-4 of `1 + |tau|` on the shipped model, bounded in the tests).
pub mod single {
    use crate::identify::rbf::gemm::{Isa, Real};

    /// `log2 e` and `ln 2` split for the range reduction (Cephes' `expf`: `C1` has few bits,
    /// so `k C1` is exact for the `k` that occur).
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    /// `1.5 * 2^23`: adding it rounds to an integer held in the low mantissa bits.
    const ROUNDER: f32 = 12_582_912.0;
    /// Cephes' minimax polynomial of `(e^r - 1 - r) / r^2` on `|r| <= ln 2 / 2`.
    const P: [f32; 6] = [
        1.987_569_2e-4,
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ];

    /// `e^x` for finite `x`, in `f32`: within 2e-7 relative on the kernels' range (tested);
    /// arguments below -87 return about `e^-87` (1.6e-38).
    #[inline(always)]
    pub fn exp(x: f32) -> f32 {
        let x = x.clamp(-87.0, 88.0);
        let t = x * LOG2_E + ROUNDER;
        let k = t - ROUNDER;
        let r = (x - k * C1) - k * C2;
        let mut p = P[0];
        for c in &P[1..] {
            p = p * r + c;
        }
        let e = (p * r * r + r) + 1.0;
        // 2^k: the low 9 bits of (bits(t) + 127) are k + 127 (in 1..=254 for the clamped x).
        e * f32::from_bits(t.to_bits().wrapping_add(127) << 23)
    }

    /// The kernels' Gaussian `psi = e^(-s/2)` of `s = max(d + n + cn, 0) inv` for a column of
    /// distance products `d` (in place) and the inputs' squared norms `n`: on 16 lanes with
    /// AVX-512, 8 with AVX2, else one by one ([`exp`]; the vector paths fuse the multiply-adds,
    /// so the paths agree to round-off).
    ///
    /// # Panics
    ///
    /// If `n` is shorter than `col` or, on the vector paths, `col.len()` is not a multiple of
    /// 16 (the single-precision blocks' row padding).
    #[inline(always)]
    pub fn gaussians<const WIDE: bool, const FMA: bool>(
        _isa: Isa<WIDE, FMA>,
        col: &mut [f32],
        n: &[f32],
        cn: f32,
        inv: f32,
    ) {
        let n = &n[..col.len()];
        #[cfg(target_arch = "x86_64")]
        if WIDE || FMA {
            assert!(col.len().is_multiple_of(<f32 as Real>::PAD));
            // SAFETY: `Isa<true, _>` proves AVX-512F and FMA, `Isa<_, true>` AVX2 and FMA;
            // both slices hold `col.len()` values, a multiple of 16.
            unsafe {
                if WIDE {
                    gaussians_avx512(col, n, cn, inv);
                } else {
                    gaussians_avx2(col, n, cn, inv);
                }
            }
            return;
        }
        for (o, n) in col.iter_mut().zip(n) {
            *o = exp(-0.5 * ((*o + n + cn).max(0.0) * inv));
        }
    }

    /// A vector kernel of [`gaussians`]: `$lanes` values at a time with the intrinsics of
    /// one vector type (`$v`, `$vi` its integer twin).
    macro_rules! simd_gaussians {
        ($name:ident, $feature:literal, $width:literal, $v:ident, $vi:ident, $lanes:literal,
         $set1:ident, $zero:ident, $load:ident, $store:ident, $add:ident, $sub:ident,
         $mul:ident, $max:ident, $min:ident, $fmadd:ident, $fnmadd:ident, $set1i:ident,
         $addi:ident, $slli:ident, $tosi:ident, $tops:ident) => {
            #[doc = concat!("[`gaussians`] on ", $width, ", ", $lanes, " lanes at a time.")]
            ///
            /// # Safety
            ///
            #[doc = concat!("The CPU supports ", $width, " and FMA; `col.len()` is a multiple of ", $lanes, " and `n` as long.")]
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = $feature)]
            unsafe fn $name(col: &mut [f32], n: &[f32], cn: f32, inv: f32) {
                use std::arch::x86_64::*;
                let len = col.len();
                let (o, n) = (col.as_mut_ptr(), n.as_ptr());
                // SAFETY (whole body): offsets stay below `len`, a multiple of the lanes (the
                // caller's).
                unsafe {
                    let (vcn, vinv, zero) = ($set1(cn), $set1(inv), $zero());
                    let mut i = 0;
                    while i < len {
                        let d: $v = $add($add($load(o.add(i)), $load(n.add(i))), vcn);
                        let x = $mul($mul($max(d, zero), vinv), $set1(-0.5));
                        let x = $min($max(x, $set1(-87.0)), $set1(88.0));
                        let t = $fmadd(x, $set1(LOG2_E), $set1(ROUNDER));
                        let k = $sub(t, $set1(ROUNDER));
                        let r = $fnmadd(k, $set1(C1), x);
                        let r = $fnmadd(k, $set1(C2), r);
                        let mut p = $set1(P[0]);
                        for c in &P[1..] {
                            p = $fmadd(p, r, $set1(*c));
                        }
                        let e = $add($fmadd(p, $mul(r, r), r), $set1(1.0));
                        let bits: $vi = $addi($tosi(t), $set1i(127));
                        $store(o.add(i), $mul(e, $tops($slli::<23>(bits))));
                        i += $lanes;
                    }
                }
            }
        };
    }

    simd_gaussians!(
        gaussians_avx512,
        "avx512f,fma",
        "AVX-512F",
        __m512,
        __m512i,
        16,
        _mm512_set1_ps,
        _mm512_setzero_ps,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps,
        _mm512_max_ps,
        _mm512_min_ps,
        _mm512_fmadd_ps,
        _mm512_fnmadd_ps,
        _mm512_set1_epi32,
        _mm512_add_epi32,
        _mm512_slli_epi32,
        _mm512_castps_si512,
        _mm512_castsi512_ps
    );
    simd_gaussians!(
        gaussians_avx2,
        "avx2,fma",
        "AVX2",
        __m256,
        __m256i,
        8,
        _mm256_set1_ps,
        _mm256_setzero_ps,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps,
        _mm256_max_ps,
        _mm256_min_ps,
        _mm256_fmadd_ps,
        _mm256_fnmadd_ps,
        _mm256_set1_epi32,
        _mm256_add_epi32,
        _mm256_slli_epi32,
        _mm256_castps_si256,
        _mm256_castsi256_ps
    );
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

    /// The single-precision Gaussians on every kernel the CPU has against the portable loop
    /// and against double precision, on distance products with negative round-off too.
    #[test]
    fn single_precision_gaussians_agree_on_every_path() {
        use crate::identify::rbf::gemm::Isa;
        let len = 64;
        let d: Vec<f32> = (0..len).map(|i| -0.37 * i as f32 + 0.011).collect();
        let n: Vec<f32> = (0..len).map(|i| 0.29 * i as f32).collect();
        let (cn, inv) = (0.8f32, 1.7f32);
        let want: Vec<f64> = d
            .iter()
            .zip(&n)
            .map(|(&d, &n)| {
                let s = (f64::from(d) + f64::from(n) + f64::from(cn)).max(0.0) * f64::from(inv);
                (-0.5 * s).exp()
            })
            .collect();
        let mut runs = Vec::new();
        let mut col = d.clone();
        single::gaussians(Isa::PORTABLE, &mut col, &n, cn, inv);
        runs.push(col);
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::arch::is_x86_feature_detected!("fma");
            if fma && std::arch::is_x86_feature_detected!("avx512f") {
                let mut col = d.clone();
                // SAFETY: the CPU has AVX-512F and FMA (checked above).
                single::gaussians(
                    unsafe { Isa::<true, true>::assume() },
                    &mut col,
                    &n,
                    cn,
                    inv,
                );
                runs.push(col);
            }
            if fma && std::arch::is_x86_feature_detected!("avx2") {
                let mut col = d.clone();
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                single::gaussians(
                    unsafe { Isa::<false, true>::assume() },
                    &mut col,
                    &n,
                    cn,
                    inv,
                );
                runs.push(col);
            }
        }
        for col in &runs {
            for (k, (&g, &w)) in col.iter().zip(&want).enumerate() {
                let err = (f64::from(g) - w).abs();
                assert!(err <= 1e-6 * w + 1e-30, "{k}: {g} against {w}");
            }
        }
        // Where `d + n + cn` is negative (the distance product's round-off, here from state 11
        // on) the squared distance is clamped at zero: `psi = 1` exactly, on every path.
        for col in &runs {
            assert!(col[11..].iter().all(|&g| g == 1.0), "{:?}", &col[11..]);
        }
    }

    #[test]
    fn single_precision_exp_is_within_two_parts_in_ten_million() {
        let mut worst: f64 = 0.0;
        let mut x = -80.0f32;
        while x <= 0.0 {
            let want = (x as f64).exp();
            worst = worst.max((single::exp(x) as f64 - want).abs() / want);
            x += 1.0e-3;
        }
        assert!(worst <= 2.0e-7, "worst relative error {worst:e}");
        assert_eq!(single::exp(0.0), 1.0);
        let tiny = single::exp(-1.0e6);
        assert!(tiny > 0.0 && tiny < 1.0e-37, "{tiny}");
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
