//! Second-order finite differences on a non-uniform time grid.
//!
//! With `h0 = t[i] - t[i-1]` and `h1 = t[i+1] - t[i]`, the derivative of `f` at `t[i]` is
//! estimated by the three-point Lagrange formula that is exact for quadratics:
//!
//! * interior (central): `f'[i] ≈ -h1/(h0(h0+h1)) f[i-1] + (h1-h0)/(h0 h1) f[i] + h0/(h1(h0+h1)) f[i+1]`
//! * first sample (one-sided, `h0 = t1-t0`, `h1 = t2-t1`):
//!   `f'[0] ≈ -(2h0+h1)/(h0(h0+h1)) f0 + (h0+h1)/(h0 h1) f1 - h0/(h1(h0+h1)) f2`
//! * last sample (one-sided, `h0 = t[n-2]-t[n-3]`, `h1 = t[n-1]-t[n-2]`):
//!   `f'[n-1] ≈ h1/(h0(h0+h1)) f[n-3] - (h0+h1)/(h0 h1) f[n-2] + (h0+2h1)/(h1(h0+h1)) f[n-1]`
//!
//! All three are second-order accurate (error `O(h²)`) for any spacing.

/// The three weights of the derivative at sample `i` and the index of the first stencil point.
fn stencil(t: &[f64], i: usize) -> (usize, [f64; 3]) {
    let n = t.len();
    if i == 0 {
        let (h0, h1) = (t[1] - t[0], t[2] - t[1]);
        let w = [
            -(2.0 * h0 + h1) / (h0 * (h0 + h1)),
            (h0 + h1) / (h0 * h1),
            -h0 / (h1 * (h0 + h1)),
        ];
        (0, w)
    } else if i == n - 1 {
        let (h0, h1) = (t[n - 2] - t[n - 3], t[n - 1] - t[n - 2]);
        let w = [
            h1 / (h0 * (h0 + h1)),
            -(h0 + h1) / (h0 * h1),
            (h0 + 2.0 * h1) / (h1 * (h0 + h1)),
        ];
        (n - 3, w)
    } else {
        let (h0, h1) = (t[i] - t[i - 1], t[i + 1] - t[i]);
        let w = [
            -h1 / (h0 * (h0 + h1)),
            (h1 - h0) / (h0 * h1),
            h0 / (h1 * (h0 + h1)),
        ];
        (i - 1, w)
    }
}

/// Differentiates the `width` interleaved columns of `values` (row-major, `t.len()` rows of
/// `width` values) with respect to `t`.
///
/// Requires `t.len() >= 3`, `t` strictly increasing and `values.len() == t.len() * width`
/// (the callers guarantee it; the result is empty otherwise).
pub(crate) fn differentiate(t: &[f64], values: &[f64], width: usize) -> Vec<f64> {
    let n = t.len();
    if n < 3 || values.len() != n * width {
        return Vec::new();
    }
    let mut out = vec![0.0; values.len()];
    for i in 0..n {
        let (first, w) = stencil(t, i);
        for j in 0..width {
            let f = |k: usize| values[(first + k) * width + j];
            out[i * width + j] = w[0] * f(0) + w[1] * f(1) + w[2] * f(2);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Vec<f64> {
        // Deliberately non-uniform.
        let mut t = vec![0.0];
        for k in 1..25 {
            let prev = t[k - 1];
            t.push(prev + 0.05 + 0.03 * ((k * 7) % 5) as f64);
        }
        t
    }

    #[test]
    fn exact_for_quadratics_on_a_non_uniform_grid() {
        let t = grid();
        // Two interleaved columns: 3 - 2t + 0.5t^2 and -t^2.
        let values: Vec<f64> = t
            .iter()
            .flat_map(|&x| [3.0 - 2.0 * x + 0.5 * x * x, -x * x])
            .collect();
        let d = differentiate(&t, &values, 2);
        let dd = differentiate(&t, &d, 2);
        for (i, &x) in t.iter().enumerate() {
            assert!((d[2 * i] - (-2.0 + x)).abs() < 1e-9, "i = {i}");
            assert!((d[2 * i + 1] - (-2.0 * x)).abs() < 1e-9, "i = {i}");
            assert!((dd[2 * i] - 1.0).abs() < 1e-8, "i = {i}");
            assert!((dd[2 * i + 1] + 2.0).abs() < 1e-8, "i = {i}");
        }
    }

    #[test]
    fn second_order_convergence() {
        let err = |n: usize| {
            let t: Vec<f64> = (0..n)
                .map(|k| {
                    let x = k as f64 / (n - 1) as f64;
                    x + 0.1 * x * (1.0 - x)
                })
                .collect();
            let f: Vec<f64> = t.iter().map(|x| x.sin()).collect();
            let d = differentiate(&t, &f, 1);
            t.iter()
                .zip(&d)
                .map(|(x, d)| (d - x.cos()).abs())
                .fold(0.0, f64::max)
        };
        let (e1, e2) = (err(41), err(81));
        let order = (e1 / e2).log2();
        assert!(order > 1.8 && order < 2.3, "order {order}");
    }
}
