//! Dense linear algebra of the least-squares fit ([`super::fit`]): products on strided views
//! through nalgebra's blocked gemm (matrixmultiply), the Gram matrix's lower half, and a
//! blocked Cholesky factorisation. The evaluation's small products are [`super::gemm`]'s.

use nalgebra::{DMatrix, DVector, Dyn, MatrixView};
use rayon::prelude::*;

/// A strided read-only view (any row and column strides).
pub(super) type View<'a> = MatrixView<'a, f64, Dyn, Dyn, Dyn, Dyn>;

pub(super) fn view(
    data: &[f64],
    nrows: usize,
    ncols: usize,
    rstride: usize,
    cstride: usize,
) -> View<'_> {
    View::from_slice_with_strides_generic(data, Dyn(nrows), Dyn(ncols), Dyn(rstride), Dyn(cstride))
}

/// `c = alpha a b + beta c` on strided views. nalgebra hands products with every dimension above
/// 5 to matrixmultiply (any strides); smaller ones are done here, since nalgebra's own fallback
/// assumes unit row strides.
pub(super) fn gemm_strided<SC>(
    c: &mut nalgebra::Matrix<f64, Dyn, Dyn, SC>,
    alpha: f64,
    a: &View<'_>,
    b: &View<'_>,
    beta: f64,
) where
    SC: nalgebra::StorageMut<f64, Dyn, Dyn>,
{
    const SMALL: usize = 5;
    let (m, k) = a.shape();
    let n = b.ncols();
    assert_eq!(
        (k, c.nrows(), c.ncols()),
        (b.nrows(), m, n),
        "gemm_strided: shapes"
    );
    if m > SMALL && n > SMALL && k > SMALL {
        c.gemm(alpha, a, b, beta);
        return;
    }
    for j in 0..n {
        for i in 0..m {
            let mut s = 0.0;
            for l in 0..k {
                s += a[(i, l)] * b[(l, j)];
            }
            c[(i, j)] = alpha * s + if beta == 0.0 { 0.0 } else { beta * c[(i, j)] };
        }
    }
}

/// `a^T b` through the blocked gemm (nalgebra's `tr_mul` works dot product by dot product).
pub fn tr_mul_fast(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (m, k) = a.shape();
    assert_eq!(m, b.nrows(), "tr_mul_fast: row counts differ");
    let mut out = DMatrix::zeros(k, b.ncols());
    if m > 0 && k > 0 {
        // a is column-major m x k: its transpose is the same buffer with strides (m, 1).
        let at = view(a.as_slice(), k, m, m, 1);
        let bv = view(b.as_slice(), m, b.ncols(), 1, m);
        gemm_strided(&mut out, 1.0, &at, &bv, 0.0);
    }
    out
}

/// Lower triangle (and diagonal) of `X^T X` for `X = xt^T`, where `xt` is a column-major
/// `p x m` buffer (one column per equation), by [`syrk_lower`] (the upper triangle is
/// meaningless).
pub(super) fn gram_lower(xt: &[f64], p: usize, m: usize) -> DMatrix<f64> {
    let mut a = DMatrix::zeros(p, p);
    syrk_lower(&mut a, 1.0, xt, (p, m), (1, p), 0.0);
    a
}

/// `a = alpha x x^T + beta a` on the lower triangle and diagonal of `a` (`p x p`) for the
/// `p x k` matrix `x` stored in `data` with row and column strides `strides`. In strips of
/// [`SYRK_STRIP`] rows, each one product with the columns up to the end of its diagonal block
/// (so about half the work of `x x^T`), the strips in parallel (each is the product it would
/// be alone); the upper triangle is left as it is beyond the strips' diagonal blocks and is
/// meaningless within them.
pub(super) fn syrk_lower(
    a: &mut DMatrix<f64>,
    alpha: f64,
    data: &[f64],
    (p, k): (usize, usize),
    (rs, cs): (usize, usize),
    beta: f64,
) {
    assert_eq!((a.nrows(), a.ncols()), (p, p), "syrk_lower: shapes");
    let strips: Vec<(usize, usize)> = (0..p)
        .step_by(SYRK_STRIP)
        .map(|i0| (i0, SYRK_STRIP.min(p - i0)))
        .collect();
    let current = &*a;
    let products: Vec<DMatrix<f64>> = strips
        .par_iter()
        .map(|&(i0, bi)| {
            let end = i0 + bi;
            let mut c = if beta == 0.0 {
                DMatrix::zeros(bi, end)
            } else {
                current.view((i0, 0), (bi, end)).into_owned()
            };
            let xi = view(&data[i0 * rs..], bi, k, rs, cs);
            let xj_t = view(data, k, end, cs, rs);
            gemm_strided(&mut c, alpha, &xi, &xj_t, beta);
            c
        })
        .collect();
    for (&(i0, bi), c) in strips.iter().zip(&products) {
        a.view_mut((i0, 0), (bi, i0 + bi)).copy_from(c);
    }
}

/// Rows per strip of [`syrk_lower`]: narrow enough that little of the upper triangle is
/// computed, wide enough for efficient products.
const SYRK_STRIP: usize = 96;

/// Blocked Cholesky factorisation `A = L L^T` in place; reads and writes only the lower
/// triangle. `None` if `A` is not (numerically) positive-definite.
pub fn cholesky_lower(mut a: DMatrix<f64>) -> Option<DMatrix<f64>> {
    const NB: usize = 64;
    let p = a.nrows();
    assert_eq!(p, a.ncols(), "cholesky_lower: the matrix must be square");
    let mut panel = Vec::new();
    let mut k0 = 0;
    while k0 < p {
        let kb = NB.min(p - k0);
        {
            let data = a.as_mut_slice();
            for j in k0..k0 + kb {
                let (left, right) = data.split_at_mut(j * p);
                let col_j = &mut right[j..p];
                for c in k0..j {
                    let col_c = &left[c * p + j..c * p + p];
                    let f = col_c[0];
                    for (x, y) in col_j.iter_mut().zip(col_c) {
                        *x -= f * y;
                    }
                }
                let d = col_j[0];
                if !(d > 0.0 && d.is_finite()) {
                    return None;
                }
                let d = d.sqrt();
                col_j[0] = d;
                let inv = 1.0 / d;
                for x in &mut col_j[1..] {
                    *x *= inv;
                }
            }
        }
        let r0 = k0 + kb;
        if r0 < p {
            let rows = p - r0;
            panel.clear();
            for c in k0..k0 + kb {
                panel.extend_from_slice(&a.as_slice()[c * p + r0..c * p + p]);
            }
            let mut j0 = 0;
            while j0 < rows {
                let bj = NB.min(rows - j0);
                let lhs = view(&panel[j0..], rows - j0, kb, 1, rows);
                let rhs = view(&panel[j0..], kb, bj, rows, 1);
                gemm_strided(
                    &mut a.view_mut((r0 + j0, r0 + j0), (rows - j0, bj)),
                    -1.0,
                    &lhs,
                    &rhs,
                    1.0,
                );
                j0 += bj;
            }
        }
        k0 += kb;
    }
    Some(a)
}

/// Solves `L L^T x = b` in place with a factor from [`cholesky_lower`].
pub(super) fn cholesky_solve(l: &DMatrix<f64>, b: &mut DVector<f64>) {
    l.solve_lower_triangular_mut(b);
    l.tr_solve_lower_triangular_mut(b);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn syrk_lower_is_the_lower_half_of_the_full_product() {
        // Several strips and a partial one; the matrix stored column-major and row-major.
        let (p, k) = (2 * SYRK_STRIP + 17, 37);
        let x = DMatrix::from_fn(p, k, |i, j| ((i * 31 + j * 17) % 23) as f64 / 7.0 - 1.5);
        let a0 = DMatrix::from_fn(p, p, |i, j| ((i * 13 + j * 5) % 11) as f64 - 5.0);
        let expected = &x * x.transpose() * -0.75 + &a0 * 0.5;
        let row_major: Vec<f64> = x.transpose().as_slice().to_vec();
        for (data, strides) in [(x.as_slice(), (1, p)), (&row_major[..], (k, 1))] {
            let mut a = a0.clone();
            syrk_lower(&mut a, -0.75, data, (p, k), strides, 0.5);
            for i in 0..p {
                for j in 0..p {
                    if j <= i {
                        let e = expected[(i, j)];
                        assert!(
                            (a[(i, j)] - e).abs() < 1e-12 * (1.0 + e.abs()),
                            "({i}, {j})"
                        );
                    } else if j >= (i / SYRK_STRIP + 1) * SYRK_STRIP {
                        // Beyond the strip's own diagonal block.
                        assert_eq!(a[(i, j)].to_bits(), a0[(i, j)].to_bits(), "({i}, {j})");
                    }
                }
            }
        }
        let gram = gram_lower(x.transpose().as_slice(), k, p);
        let full = x.transpose() * &x;
        for i in 0..k {
            for j in 0..=i {
                assert!((gram[(i, j)] - full[(i, j)]).abs() < 1e-12 * (1.0 + full[(i, j)].abs()));
            }
        }
    }
}
