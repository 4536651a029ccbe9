//! The small matrix products of the batched evaluation: `C = A B` with `A` a block of states
//! (`ld x k`, column-major, states fastest), `B` a model constant stored row-major (`k x m`,
//! packed once when the model is built) and `C` column-major like `A`.
//!
//! The shapes are tall and skinny (`ld` = 128 states against `k`, `m` of 6 to 121), the
//! weights are reused by every block and `A` is produced column by column, so a plain register
//! tile beats a general GEMM here: nothing is packed per call, no thread pool is asked, and
//! the column count needs no padding. Each tile keeps `L` states by `NR` output columns in
//! registers; for every inner index it loads `L` contiguous values of `A` and broadcasts `NR`
//! weights. The caller pads `ld` to a multiple of [`PAD`]; padding rows never mix with real
//! ones (row `i` of `C` depends on row `i` of `A` only).
//!
//! The vector kernels use fused multiply-adds, the portable loop does not: results differ
//! between the two in the last bits, deterministically on a given CPU.

use super::fastmath;

/// Row padding the double-precision products need: `ld` is a multiple of it
/// ([`Real::PAD`] of each precision).
pub const PAD: usize = 8;

/// The two precisions of the evaluation: `f64` for everything that reports or differences
/// torques, `f32` (16 lanes with AVX-512, 8 with AVX2) for ranking candidates
/// ([`Accuracy::Single`](super::Accuracy::Single)). The layers and the model's steps are
/// written once over this trait.
pub trait Real:
    Copy
    + Default
    + PartialOrd
    + std::fmt::Debug
    + Send
    + Sync
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
    + std::ops::MulAssign
    + 'static
{
    /// Row padding: `ld` is a multiple of it (the widest vector's lanes in this precision).
    const PAD: usize;
    const ZERO: Self;
    const ONE: Self;
    /// `x` rounded to this precision.
    fn of(x: f64) -> Self;
    /// The value as a double (exact).
    fn f64(self) -> f64;
    fn max(self, other: Self) -> Self;
    /// Whether this is the single precision, whose Gaussians have their own kernels.
    const SINGLE: bool;
    /// `col = e^(-s/2)` for `s = max(col + n + cn, 0) inv`, element by element, in this
    /// precision (`col.len()` a multiple of [`PAD`](Self::PAD), `n` at least as long).
    fn gaussians<const WIDE: bool, const FMA: bool>(
        isa: Isa<WIDE, FMA>,
        col: &mut [Self],
        n: &[Self],
        cn: Self,
        inv: Self,
    );
    /// `c = a b` on the kernels of `isa` (see [`gemm`]).
    ///
    /// # Safety
    ///
    /// The operands hold [`gemm`]'s shapes, which it checks.
    unsafe fn product<const WIDE: bool, const FMA: bool>(
        isa: Isa<WIDE, FMA>,
        c: *mut Self,
        a: *const Self,
        b: *const Self,
        shape: (usize, usize, usize),
    );
}

/// [`Real`] for one precision: its padding and its two vector kernels.
macro_rules! real {
    ($t:ty, $pad:expr, $single:expr, $gaussians:path, $avx512:ident, $avx2:ident) => {
        impl Real for $t {
            const PAD: usize = $pad;
            const SINGLE: bool = $single;
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            #[inline(always)]
            fn of(x: f64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn f64(self) -> f64 {
                f64::from(self)
            }
            #[inline(always)]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn gaussians<const WIDE: bool, const FMA: bool>(
                isa: Isa<WIDE, FMA>,
                col: &mut [Self],
                n: &[Self],
                cn: Self,
                inv: Self,
            ) {
                $gaussians(isa, col, n, cn, inv)
            }
            #[inline(always)]
            unsafe fn product<const WIDE: bool, const FMA: bool>(
                _isa: Isa<WIDE, FMA>,
                c: *mut Self,
                a: *const Self,
                b: *const Self,
                (ld, k, m): (usize, usize, usize),
            ) {
                #[cfg(target_arch = "x86_64")]
                {
                    if WIDE {
                        // SAFETY: `Isa<true, _>` proves AVX-512F and FMA; the caller's shapes.
                        unsafe { x86::$avx512(c, a, b, ld, k, m) };
                        return;
                    }
                    if FMA {
                        // SAFETY: `Isa<false, true>` proves AVX2 and FMA; the caller's shapes.
                        unsafe { x86::$avx2(c, a, b, ld, k, m) };
                        return;
                    }
                }
                // SAFETY: the caller's shapes.
                unsafe { portable(c, a, b, ld, k, m) }
            }
        }
    };
}

real!(f64, PAD, false, fastmath::gaussians, gemm_avx512, gemm_avx2);
real!(
    f32,
    16,
    true,
    fastmath::single::gaussians,
    gemm_avx512_f32,
    gemm_avx2_f32
);

/// Portable: column by column, each an accumulation of scaled columns of `a` (a CPU without
/// AVX2 and FMA, or not x86-64).
///
/// # Safety
///
/// `c`, `a` and `b` hold `ld * m`, `ld * k` and `k * m` values.
unsafe fn portable<T: Real>(c: *mut T, a: *const T, b: *const T, ld: usize, k: usize, m: usize) {
    // SAFETY: the caller's lengths.
    let (c, a, b) = unsafe {
        (
            std::slice::from_raw_parts_mut(c, ld * m),
            std::slice::from_raw_parts(a, ld * k),
            std::slice::from_raw_parts(b, k * m),
        )
    };
    for (j, cj) in c.chunks_exact_mut(ld).enumerate() {
        cj.fill(T::ZERO);
        for (l, al) in a.chunks_exact(ld).enumerate() {
            let w = b[l * m + j];
            for (o, &x) in cj.iter_mut().zip(al) {
                *o += x * w;
            }
        }
    }
}

/// Proof that the CPU has what the `(WIDE, FMA)` kernels need: AVX-512F and FMA for `WIDE`,
/// AVX2 and FMA for `FMA` alone, nothing for the portable `(false, false)`.
#[derive(Debug, Clone, Copy)]
pub struct Isa<const WIDE: bool, const FMA: bool>(());

impl Isa<false, false> {
    /// The portable kernels, on any CPU.
    pub const PORTABLE: Self = Isa(());
}

impl<const WIDE: bool, const FMA: bool> Isa<WIDE, FMA> {
    /// # Safety
    ///
    /// The CPU has the features listed on [`Isa`] for these flags.
    pub const unsafe fn assume() -> Self {
        Isa(())
    }
}

/// Which kernels a computation runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// The widest vectors the CPU has (AVX-512 or AVX2 with FMA, else portable).
    Best,
    /// The portable kernels whatever the CPU has (for tests).
    #[cfg(test)]
    Portable,
}

/// Work compiled for the kernels of an [`Isa`]: [`dispatch`] runs it inside a function with
/// the CPU's features enabled, so that everything `run` inlines is vectorised for them.
pub trait Vectorised {
    type Output;

    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) -> Self::Output;
}

/// Runs `job` on the `kernels` asked for (detected once per call; the detection is cached).
pub fn dispatch<J: Vectorised>(job: J, kernels: Kernels) -> J::Output {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if kernels == Kernels::Best && has!("fma") {
            if has!("avx512f") {
                // SAFETY: the CPU supports AVX-512F and FMA, checked just above.
                return unsafe { run_avx512(job) };
            }
            if has!("avx2") {
                // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                return unsafe { run_avx2(job) };
            }
        }
    }
    let _ = kernels;
    job.run(Isa::PORTABLE)
}

/// # Safety
///
/// The CPU supports AVX-512F and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn run_avx512<J: Vectorised>(job: J) -> J::Output {
    // SAFETY: the caller checked the features.
    job.run(unsafe { Isa::<true, true>::assume() })
}

/// # Safety
///
/// The CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2<J: Vectorised>(job: J) -> J::Output {
    // SAFETY: the caller checked the features.
    job.run(unsafe { Isa::<false, true>::assume() })
}

/// `c = a b`: `a` is `ld x k` and `c` is `ld x m`, both column-major with leading dimension
/// `ld` (a multiple of [`Real::PAD`]); `b` is `k x m` row-major. `WIDE` uses AVX-512 (tiles of
/// 16 double or 32 single-precision states by 8 columns in 16 of its 32 vector registers),
/// otherwise `FMA` uses AVX2 (8 or 16 states by 6 columns: 12 accumulators, two loads and a
/// broadcast fill 15 of its 16 registers, and the common `m` of 6 is one tile); with neither,
/// portable code.
#[inline(always)]
pub fn gemm<T: Real, const WIDE: bool, const FMA: bool>(
    isa: Isa<WIDE, FMA>,
    c: &mut [T],
    a: &[T],
    b: &[T],
    ld: usize,
    k: usize,
    m: usize,
) {
    assert!(
        ld.is_multiple_of(T::PAD) && a.len() >= ld * k && b.len() >= k * m && c.len() >= ld * m,
        "gemm: operands do not match the shapes"
    );
    // SAFETY: the shapes were checked above.
    unsafe { T::product(isa, c.as_mut_ptr(), a.as_ptr(), b.as_ptr(), (ld, k, m)) }
}

/// Register tiles with explicit vectors: left to itself the compiler vectorises the tile's
/// accumulators across columns, through gathers.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    macro_rules! simd_gemm {
        ($gemm:ident, $tile:ident, $feature:literal, $t:ty, $v:ty, $lanes:literal, $nr:literal,
         $zero:ident, $load:ident, $splat:ident, $fma:ident, $store:ident) => {
            /// One tile: `VECS * lanes` rows at `c`, `a`, by `NR` columns at `c`, `b`.
            #[inline(always)]
            unsafe fn $tile<const VECS: usize, const NR: usize>(
                c: *mut $t,
                a: *const $t,
                b: *const $t,
                ld: usize,
                k: usize,
                m: usize,
            ) {
                // SAFETY (whole body): the caller keeps every offset inside the operands.
                unsafe {
                    let mut acc = [[$zero(); VECS]; NR];
                    for l in 0..k {
                        let ap = a.add(l * ld);
                        let av: [$v; VECS] = std::array::from_fn(|v| $load(ap.add($lanes * v)));
                        let bp = b.add(l * m);
                        for (j, acc) in acc.iter_mut().enumerate() {
                            let w = $splat(*bp.add(j));
                            for (o, &x) in acc.iter_mut().zip(&av) {
                                *o = $fma(x, w, *o);
                            }
                        }
                    }
                    for (j, acc) in acc.iter().enumerate() {
                        for (v, &x) in acc.iter().enumerate() {
                            $store(c.add(j * ld + $lanes * v), x);
                        }
                    }
                }
            }

            /// See [`super::gemm`]; `ld` is a multiple of the lanes.
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $gemm(
                c: *mut $t,
                a: *const $t,
                b: *const $t,
                ld: usize,
                k: usize,
                m: usize,
            ) {
                // SAFETY (whole body): offsets stay below `ld * k`, `k * m` and `ld * m`.
                unsafe {
                    macro_rules! panel {
                        ($vecs:literal, $s0:expr) => {{
                            let s0 = $s0;
                            let mut j0 = 0;
                            while j0 + $nr <= m {
                                $tile::<$vecs, $nr>(
                                    c.add(j0 * ld + s0),
                                    a.add(s0),
                                    b.add(j0),
                                    ld,
                                    k,
                                    m,
                                );
                                j0 += $nr;
                            }
                            let (c, b) = (c.add(j0 * ld + s0), b.add(j0));
                            match m - j0 {
                                0 => {}
                                1 => $tile::<$vecs, 1>(c, a.add(s0), b, ld, k, m),
                                2 => $tile::<$vecs, 2>(c, a.add(s0), b, ld, k, m),
                                3 => $tile::<$vecs, 3>(c, a.add(s0), b, ld, k, m),
                                4 => $tile::<$vecs, 4>(c, a.add(s0), b, ld, k, m),
                                5 => $tile::<$vecs, 5>(c, a.add(s0), b, ld, k, m),
                                6 => $tile::<$vecs, 6>(c, a.add(s0), b, ld, k, m),
                                7 => $tile::<$vecs, 7>(c, a.add(s0), b, ld, k, m),
                                _ => unreachable!("gemm: remainder below the tile width"),
                            }
                        }};
                    }
                    let step = 2 * $lanes;
                    let mut s0 = 0;
                    while s0 + step <= ld {
                        panel!(2, s0);
                        s0 += step;
                    }
                    while s0 < ld {
                        panel!(1, s0);
                        s0 += $lanes;
                    }
                }
            }
        };
    }

    simd_gemm!(
        gemm_avx512,
        tile_avx512,
        "avx512f,fma",
        f64,
        __m512d,
        8,
        8,
        _mm512_setzero_pd,
        _mm512_loadu_pd,
        _mm512_set1_pd,
        _mm512_fmadd_pd,
        _mm512_storeu_pd
    );
    simd_gemm!(
        gemm_avx2,
        tile_avx2,
        "avx2,fma",
        f64,
        __m256d,
        4,
        6,
        _mm256_setzero_pd,
        _mm256_loadu_pd,
        _mm256_set1_pd,
        _mm256_fmadd_pd,
        _mm256_storeu_pd
    );
    simd_gemm!(
        gemm_avx512_f32,
        tile_avx512_f32,
        "avx512f,fma",
        f32,
        __m512,
        16,
        8,
        _mm512_setzero_ps,
        _mm512_loadu_ps,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        _mm512_storeu_ps
    );
    simd_gemm!(
        gemm_avx2_f32,
        tile_avx2_f32,
        "avx2,fma",
        f32,
        __m256,
        8,
        6,
        _mm256_setzero_ps,
        _mm256_loadu_ps,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        _mm256_storeu_ps
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the textbook triple loop (in double precision), for every tile remainder and
    /// both tilings, in both precisions (`tol` relative).
    fn products_in<T: Real>(tol: f64) {
        // One and two vectors per panel and their remainders, in each precision's lanes.
        for (rows, k, m) in [(1, 1, 1), (2, 7, 21), (3, 13, 6), (16, 97, 21), (5, 5, 36)] {
            let ld = rows * T::PAD;
            let a: Vec<f64> = (0..ld * k)
                .map(|i| ((i * 37 % 101) as f64) / 50.0 - 1.0)
                .collect();
            let b: Vec<f64> = (0..k * m)
                .map(|i| ((i * 53 % 89) as f64) / 40.0 - 1.0)
                .collect();
            let mut want = vec![0.0; ld * m];
            for j in 0..m {
                for s in 0..ld {
                    want[j * ld + s] = (0..k).map(|l| a[l * ld + s] * b[l * m + j]).sum();
                }
            }
            let (a, b): (Vec<T>, Vec<T>) = (
                a.iter().map(|&x| T::of(x)).collect(),
                b.iter().map(|&x| T::of(x)).collect(),
            );
            let mut kinds = vec![(false, false)];
            #[cfg(target_arch = "x86_64")]
            {
                let fma = std::arch::is_x86_feature_detected!("fma");
                if fma && std::arch::is_x86_feature_detected!("avx512f") {
                    kinds.push((true, true));
                }
                if fma && std::arch::is_x86_feature_detected!("avx2") {
                    kinds.push((false, true));
                }
            }
            for kind in kinds {
                let mut got = vec![T::of(f64::NAN); ld * m];
                // SAFETY: each kind was pushed above only if the CPU has its features.
                match kind {
                    (true, _) => gemm(
                        unsafe { Isa::<true, true>::assume() },
                        &mut got,
                        &a,
                        &b,
                        ld,
                        k,
                        m,
                    ),
                    (false, true) => gemm(
                        unsafe { Isa::<false, true>::assume() },
                        &mut got,
                        &a,
                        &b,
                        ld,
                        k,
                        m,
                    ),
                    (false, false) => gemm(Isa::PORTABLE, &mut got, &a, &b, ld, k, m),
                }
                // The sum of magnitudes bounds the round-off of a dot product.
                for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                    let g = g.f64();
                    let scale = 1.0 + k as f64 * 2.3;
                    assert!(
                        (g - w).abs() <= tol * scale,
                        "{kind:?} {ld}x{k}x{m} at {j}: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn products_match_the_definition() {
        products_in::<f64>(1e-13);
        products_in::<f32>(4e-7);
    }
}
