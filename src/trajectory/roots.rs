//! Real polynomials of degree <= 12: Horner evaluation, derivatives, real roots on an interval
//! and exact extrema on an interval.
//!
//! Coefficients are stored highest power first, as in the paper's (14):
//! `[c_n, ..., c_1, c_0]` means `c_n t^n + ... + c_1 t + c_0`.
//!
//! The root finder isolates the real roots of `p` in `[lo, hi]` by *derivative bracketing*: the
//! roots of `p'` in `[lo, hi]` (found recursively, degree 1 in closed form) split the interval
//! into pieces on which `p` is monotone, so each piece holds at most one root, which a sign
//! change brackets. Each bracketed root is then bisected until the bracket cannot shrink any
//! more in `f64` (full machine precision). This is simple, needs no initial guesses, cannot
//! diverge and never misses a simple root; multiple roots without a sign change (which are
//! never extrema of an antiderivative) are not reported.

use super::error::TrajectoryError;

/// Largest number of coefficients handled here (degree 12: the richest trajectory family).
pub const MAX_COEFFS: usize = 13;

/// The real roots found in an interval, in increasing order (at most 12: no allocation).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Roots {
    vals: [f64; MAX_COEFFS - 1],
    len: usize,
}

impl Roots {
    /// The roots, increasing.
    #[must_use]
    pub fn as_slice(&self) -> &[f64] {
        &self.vals[..self.len]
    }

    /// Number of roots.
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no root was found.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn push(&mut self, x: f64) {
        // A polynomial of degree <= 12 has at most 12 roots; `push` is only fed distinct,
        // increasing points, one per monotone piece, so this never overflows. Stay safe anyway.
        if self.len < self.vals.len() && (self.len == 0 || self.vals[self.len - 1] < x) {
            self.vals[self.len] = x;
            self.len += 1;
        }
    }
}

/// `p(t)` by Horner's scheme.
#[must_use]
pub fn horner(c: &[f64], t: f64) -> f64 {
    c.iter().fold(0.0, |acc, &ci| acc * t + ci)
}

/// The `m`-th derivative `p^(m)(t)` by Horner's scheme on the differentiated coefficients.
#[must_use]
pub fn horner_derivative(c: &[f64], t: f64, m: usize) -> f64 {
    if c.len() <= m {
        return 0.0;
    }
    let n = c.len() - 1;
    c[..c.len() - m]
        .iter()
        .enumerate()
        .fold(0.0, |acc, (i, &ci)| acc * t + ci * falling(n - i, m))
}

/// `p (p-1) ... (p-m+1)` as `f64` (the factor of `t^p` under `m` differentiations).
fn falling(p: usize, m: usize) -> f64 {
    (0..m).fold(1.0, |f, j| f * (p - j) as f64)
}

/// Coefficients of `p'` (highest first) in a fixed buffer, with their count.
#[must_use]
pub fn derivative(c: &[f64]) -> ([f64; MAX_COEFFS], usize) {
    let mut out = [0.0; MAX_COEFFS];
    if c.len() <= 1 {
        return (out, 1); // the zero polynomial
    }
    let n = c.len() - 1;
    for (i, &ci) in c[..n].iter().enumerate().take(MAX_COEFFS) {
        out[i] = ci * (n - i) as f64;
    }
    (out, n.min(MAX_COEFFS))
}

/// Drop exactly-zero leading coefficients (keeps at least one).
fn strip(c: &[f64]) -> &[f64] {
    let first = c
        .iter()
        .position(|&x| x != 0.0)
        .unwrap_or(c.len().saturating_sub(1));
    &c[first.min(c.len().saturating_sub(1))..]
}

/// The real roots of the polynomial `c` (highest power first, at most 13 coefficients) in the
/// closed interval `[lo, hi]`, increasing, each to full `f64` precision.
///
/// Roots of even multiplicity (no sign change) may be missed; the zero polynomial has no
/// reported roots.
///
/// # Errors
/// [`TrajectoryError::CoefficientCount`] if `c` is empty or has more than 13 coefficients.
pub fn real_roots_in(c: &[f64], lo: f64, hi: f64) -> Result<Roots, TrajectoryError> {
    if c.is_empty() || c.len() > MAX_COEFFS {
        return Err(TrajectoryError::CoefficientCount { found: c.len() });
    }
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    Ok(roots_with_critical(c, lo, hi).0)
}

/// Roots of `c` in `[lo, hi]` and the roots of `c'` there (the break points that make `c`
/// monotone on each piece). `c` has at most [`MAX_COEFFS`] entries, `lo <= hi`.
pub(crate) fn roots_with_critical(c: &[f64], lo: f64, hi: f64) -> (Roots, Roots) {
    let c = strip(c);
    let mut roots = Roots::default();
    match c.len() {
        0 | 1 => (roots, Roots::default()),
        2 => {
            // c0 t + c1 = 0, c0 != 0 after `strip`.
            let x = -c[1] / c[0];
            if x >= lo && x <= hi {
                roots.push(x);
            }
            (roots, Roots::default())
        }
        _ => {
            let (d, dn) = derivative(c);
            let (crit, _) = roots_with_critical(&d[..dn], lo, hi);
            let mut a = lo;
            let mut fa = horner(c, a);
            let pieces = crit.as_slice().iter().copied().chain(std::iter::once(hi));
            for b in pieces {
                if b <= a {
                    continue;
                }
                let fb = horner(c, b);
                if fa == 0.0 {
                    roots.push(a);
                } else if fb != 0.0 && (fa < 0.0) != (fb < 0.0) {
                    roots.push(bisect(c, a, b, fa < 0.0));
                }
                a = b;
                fa = fb;
            }
            if fa == 0.0 {
                roots.push(a);
            }
            (roots, crit)
        }
    }
}

/// Bisection of the root of `c` bracketed by `[a, b]` (`c(a) < 0` iff `a_neg`) until the
/// bracket cannot shrink; returns the end point with the smaller `|c|`.
fn bisect(c: &[f64], mut a: f64, mut b: f64, a_neg: bool) -> f64 {
    // At most ~2100 halvings separate any two finite doubles; the loop ends much earlier when
    // the midpoint rounds onto an end point.
    for _ in 0..2200 {
        let m = a + 0.5 * (b - a);
        if !(m > a && m < b) {
            break;
        }
        let fm = horner(c, m);
        if fm == 0.0 {
            return m;
        }
        if (fm < 0.0) == a_neg {
            a = m;
        } else {
            b = m;
        }
    }
    if horner(c, a).abs() <= horner(c, b).abs() {
        a
    } else {
        b
    }
}

/// A value of a function and where it is taken.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Extremum {
    /// Time (s) at which the extremum is taken.
    pub t: f64,
    /// The extreme value.
    pub value: f64,
}

/// The minimum and maximum of a function over an interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Bounds {
    /// The minimum and where it is taken.
    pub min: Extremum,
    /// The maximum and where it is taken.
    pub max: Extremum,
}

impl Bounds {
    /// `max |f|` over the interval.
    #[must_use]
    pub fn max_abs(&self) -> f64 {
        self.min.value.abs().max(self.max.value.abs())
    }
}

/// Exact extrema over `[lo, hi]` of a function `f` whose derivative is the polynomial `df`:
/// `f` is evaluated at the end points, at the roots of `df` and, for robustness against
/// near-double roots, at the roots of `df'`.
pub(crate) fn bounds_with(f: impl Fn(f64) -> f64, df: &[f64], lo: f64, hi: f64) -> Bounds {
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    let (crit, crit2) = roots_with_critical(df, lo, hi);
    let v = f(lo);
    let mut min = Extremum { t: lo, value: v };
    let mut max = min;
    let candidates = crit
        .as_slice()
        .iter()
        .chain(crit2.as_slice())
        .copied()
        .chain(std::iter::once(hi));
    for t in candidates {
        let v = f(t);
        if v < min.value || min.value.is_nan() {
            min = Extremum { t, value: v };
        }
        if v > max.value || max.value.is_nan() {
            max = Extremum { t, value: v };
        }
    }
    Bounds { min, max }
}

/// The exact minimum and maximum over `[lo, hi]` of the polynomial `c` (highest power first,
/// at most 13 coefficients), evaluated by Horner's scheme.
///
/// # Errors
/// [`TrajectoryError::CoefficientCount`] if `c` is empty or has more than 13 coefficients.
pub fn polynomial_bounds(c: &[f64], lo: f64, hi: f64) -> Result<Bounds, TrajectoryError> {
    if c.is_empty() || c.len() > MAX_COEFFS {
        return Err(TrajectoryError::CoefficientCount { found: c.len() });
    }
    let (d, dn) = derivative(c);
    Ok(bounds_with(|t| horner(c, t), &d[..dn], lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::test_util::Rng;

    /// Coefficients (highest first) of `lead * prod (t - r_i)`.
    fn from_roots(lead: f64, rs: &[f64]) -> Vec<f64> {
        let mut c = vec![lead];
        for &r in rs {
            let mut next = c.clone();
            next.push(0.0);
            for (i, &ci) in c.iter().enumerate() {
                next[i + 1] -= r * ci;
            }
            c = next;
        }
        c
    }

    #[test]
    fn horner_and_derivatives() {
        // p = 2t^3 - t + 5
        let c = [2.0, 0.0, -1.0, 5.0];
        assert_eq!(horner(&c, 2.0), 19.0);
        assert_eq!(horner_derivative(&c, 2.0, 1), 23.0);
        assert_eq!(horner_derivative(&c, 2.0, 2), 24.0);
        assert_eq!(horner_derivative(&c, 2.0, 3), 12.0);
        assert_eq!(horner_derivative(&c, 2.0, 4), 0.0);
        let (d, n) = derivative(&c);
        assert_eq!(&d[..n], &[6.0, 0.0, -1.0]);
    }

    #[test]
    fn known_roots_recovered() {
        let cases: &[(f64, &[f64])] = &[
            (1.0, &[0.5]),
            (-3.0, &[0.1, 0.7]),
            (2.0, &[0.2, 0.3, 0.9]),
            (0.5, &[0.05, 0.25, 0.6, 0.95]),
            (1.5, &[0.01, 0.2, 0.4, 0.6, 0.99]),
            (1.0, &[0.3, 0.3, 0.8]), // double root: only the simple one is guaranteed
        ];
        for &(lead, rs) in cases {
            let c = from_roots(lead, rs);
            let found = real_roots_in(&c, 0.0, 1.0).unwrap();
            let mut simple: Vec<f64> = rs.to_vec();
            simple.dedup();
            for r in simple {
                let mult = rs.iter().filter(|&&x| x == r).count();
                let hit = found.as_slice().iter().any(|&x| (x - r).abs() < 1e-7);
                if mult % 2 == 1 {
                    assert!(hit, "root {r} of {c:?} missing in {found:?}");
                }
            }
            for &x in found.as_slice() {
                assert!(rs.iter().any(|&r| (x - r).abs() < 1e-7), "spurious {x}");
            }
        }
        assert!(real_roots_in(&[], 0.0, 1.0).is_err());
        assert!(real_roots_in(&[1.0; 14], 0.0, 1.0).is_err());
        // Degree 12: twelve simple roots, all found (equally spaced roots of a monomial form are
        // ill-conditioned, Wilkinson-like: about 1e-9 relative is what the coefficients hold).
        let rs: Vec<f64> = (1..=12).map(|i| f64::from(i) / 13.0).collect();
        let found = real_roots_in(&from_roots(1.0, &rs), 0.0, 1.0).unwrap();
        assert_eq!(found.len(), 12);
        for (x, r) in found.as_slice().iter().zip(&rs) {
            assert!((x - r).abs() < 1e-8, "{x} vs {r}");
        }
        assert!(real_roots_in(&[0.0, 0.0], 0.0, 1.0).unwrap().is_empty());
    }

    #[test]
    fn random_simple_roots_full_precision() {
        let mut rng = Rng::new(11);
        for _ in 0..500 {
            let n = rng.index(5) + 1;
            let rs: Vec<f64> = {
                let mut v: Vec<f64> = (0..n).map(|_| rng.uniform(-1.0, 3.0)).collect();
                v.sort_by(f64::total_cmp);
                v
            };
            let c = from_roots(rng.uniform(0.2, 4.0) * rng.sign(), &rs);
            let found = real_roots_in(&c, -0.5, 2.5).unwrap();
            let inside: Vec<f64> = rs
                .iter()
                .copied()
                .filter(|r| (-0.5..=2.5).contains(r))
                .collect();
            // Close roots may merge within their conditioning; check each found root is a root.
            for &x in found.as_slice() {
                let scale: f64 = c
                    .iter()
                    .enumerate()
                    .map(|(i, ci)| ci.abs() * x.abs().powi((c.len() - 1 - i) as i32))
                    .sum();
                assert!(
                    horner(&c, x).abs() <= 64.0 * f64::EPSILON * scale,
                    "{x} not a root of {c:?}"
                );
            }
            let min_gap = inside
                .windows(2)
                .map(|w| w[1] - w[0])
                .fold(f64::INFINITY, f64::min);
            if min_gap > 1e-3 {
                assert_eq!(found.len(), inside.len(), "{rs:?} vs {found:?}");
                for (x, &r) in found.as_slice().iter().zip(&inside) {
                    // Rounded coefficients move a root by up to ~ eps sum|c_i r^i| / |p'(r)|.
                    let scale: f64 = c
                        .iter()
                        .enumerate()
                        .map(|(i, ci)| ci.abs() * r.abs().powi((c.len() - 1 - i) as i32))
                        .sum();
                    let cond = scale / horner_derivative(&c, r, 1).abs();
                    assert!(
                        (x - r).abs() <= 1e-14 + 256.0 * f64::EPSILON * cond,
                        "{x} vs {r}"
                    );
                }
            }
        }
    }

    #[test]
    fn bounds_of_simple_polynomials() {
        // t^2 - t on [0, 1]: min -1/4 at 1/2, max 0 at the ends.
        let b = polynomial_bounds(&[1.0, -1.0, 0.0], 0.0, 1.0).unwrap();
        assert_eq!(b.min.t, 0.5);
        assert_eq!(b.min.value, -0.25);
        assert_eq!(b.max.value, 0.0);
        // Constant.
        let b = polynomial_bounds(&[3.0], -1.0, 1.0).unwrap();
        assert_eq!((b.min.value, b.max.value), (3.0, 3.0));
        // Reversed interval is accepted.
        let b = polynomial_bounds(&[1.0, 0.0], 2.0, -1.0).unwrap();
        assert_eq!((b.min.value, b.max.value), (-1.0, 2.0));
        assert_eq!(b.max_abs(), 2.0);
    }
}
