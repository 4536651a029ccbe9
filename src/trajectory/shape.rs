//! Richer trajectory families: degree-N polynomials with the quartic's boundary conditions.
//!
//! # The family
//! A degree-`N` member moves joint i from `q0` to `q1` in `tf` with zero end velocities (and,
//! with [`RestToRest::Acceleration`], zero end accelerations too). With `s = t / tf`,
//! `r = 1 - s` and `Δ = q1 - q0` every member is
//!
//! ```text
//! q(s) = q0 + Δ P(s) + w(s) sum_{j=0..m} c_j B_{j,m}(s)
//!
//!   velocity rest:      P = s^2 (3 - 2s)             (cubic),   w = s^2 r^2,  m = N - 4
//!   acceleration rest:  P = s^3 (10 - 15s + 6s^2)    (quintic), w = s^3 r^3,  m = N - 6
//! ```
//!
//! where `B_{j,m} = C(m, j) s^j r^(m-j)` are the Bernstein polynomials of degree `m`. The base
//! `P` meets the boundary conditions on its own and `w` vanishes to the right order at both
//! ends, so every choice of the `m + 1` shape coefficients `c_j` (rad) is a member: `N - 3`
//! free coefficients per joint (`N - 5` with acceleration rest), as many as a degree-`N`
//! polynomial has left after the boundary conditions. The velocity family of degree 4 is the
//! paper's quartic: since `sum_j B_{j,m} = 1`, the quartic with free parameter `k` is the member
//! with every `c_j = k tf^2 - 3Δ` ([`PolyFamily::quartic_shape`]), in every degree, so each
//! richer family contains the quartic family exactly; all `c_j = 0` is the cubic (the quintic
//! with acceleration rest).
//!
//! # Why Bernstein coefficients
//! * Conditioning: the Bernstein basis is the best-conditioned polynomial basis on `[0, 1]`
//!   among the usual ones for evaluation (its condition number grows like `2^m`, monomials' in
//!   `t` like `tf^N` times much more), and the coefficients of `w B_j` are all of one scale, so
//!   a search moves coordinates of similar effect.
//! * Meaning: `c_j` shapes the motion mostly near `s = j / m` (the basis is local and
//!   non-negative), so a coordinate is "how far ahead of or behind the cubic the joint is at
//!   that phase of the move", and the quartic is the flat control polygon.
//! * Linearity: position, velocity and acceleration at any time are affine in `c`, so each
//!   kinematic limit at a fixed duration is a convex constraint (the feasible set is convex:
//!   the segment between two feasible members is feasible).
//! * Exact ends: both the `s` expansion and the mirrored `r` expansion of a member are built
//!   term by term from these factors, so their low coefficients are exact zeros, and the
//!   [`Anchored`] evaluation returns exactly `q0`, `q1` and `+0.0` end velocities (and end
//!   accelerations with acceleration rest).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::TrajectoryError;
use super::roots::MAX_COEFFS;

/// Lowest and highest polynomial degree of a family.
pub const MIN_DEGREE: usize = 4;
pub const MAX_DEGREE: usize = MAX_COEFFS - 1;
/// Largest number of free shape coefficients per joint (degree 12 with velocity rest).
pub const MAX_FREE: usize = MAX_DEGREE - 3;

/// Which derivatives are pinned to zero at both ends of a move.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RestToRest {
    /// Zero velocity at both ends (the paper's quartic and its richer relatives).
    #[default]
    Velocity,
    /// Zero velocity and acceleration at both ends (a jerk-bounded start and stop).
    Acceleration,
}

impl RestToRest {
    /// The name as the API and CLI spell it.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Velocity => "velocity",
            Self::Acceleration => "acceleration",
        }
    }

    /// Parses `velocity` or `acceleration`.
    #[must_use]
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "velocity" => Some(Self::Velocity),
            "acceleration" => Some(Self::Acceleration),
            _ => None,
        }
    }

    /// Order of the zero of `w` at each end (2 or 3).
    fn order(self) -> usize {
        match self {
            Self::Velocity => 2,
            Self::Acceleration => 3,
        }
    }

    /// `P(s)` in monomials of `s`, lowest power first.
    fn base(self) -> &'static [f64] {
        match self {
            Self::Velocity => &[0.0, 0.0, 3.0, -2.0],
            Self::Acceleration => &[0.0, 0.0, 0.0, 10.0, -15.0, 6.0],
        }
    }
}

/// A family of joint motions: polynomials of one degree with one rest condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PolyFamily {
    degree: usize,
    rest: RestToRest,
}

impl Default for PolyFamily {
    fn default() -> Self {
        Self::paper()
    }
}

/// Values of a family's basis at one phase `s`: `P` and the shape functions `w B_j` with their
/// first three derivatives with respect to `s` (divide the k-th by `tf^k` for time
/// derivatives).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShapeBasis {
    /// `P, P', P'', P'''`.
    pub base: [f64; 4],
    /// Per shape coefficient j: `W_j, W_j', W_j'', W_j'''` (`W_j = w B_{j,m}`).
    pub shape: [[f64; 4]; MAX_FREE],
    /// Number of shape functions in use.
    pub len: usize,
}

impl ShapeBasis {
    /// Derivative `order` (0 to 3) with respect to `s` of `Δ P + sum c_j W_j`.
    #[inline]
    #[must_use]
    pub fn eval(&self, order: usize, delta: f64, c: &[f64]) -> f64 {
        let mut v = delta * self.base[order];
        for (w, &cj) in self.shape[..self.len].iter().zip(c) {
            v += cj * w[order];
        }
        v
    }

    /// Derivatives 0 to 3 at once: `[eval(0, ..), .., eval(3, ..)]`, the same sums in the
    /// same order (so equal to the bit), as one pass over the basis in four lanes.
    #[inline]
    #[must_use]
    pub fn eval_all(&self, delta: f64, c: &[f64]) -> [f64; 4] {
        let mut v = self.base.map(|b| delta * b);
        for (w, &cj) in self.shape[..self.len].iter().zip(c) {
            for (v, w) in v.iter_mut().zip(w) {
                *v += cj * w;
            }
        }
        v
    }
}

pub(super) fn binomial(n: usize, k: usize) -> f64 {
    if k > n {
        return 0.0;
    }
    let k = k.min(n - k);
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// The Gram matrix `G_ij = integral_0^1 W_i'(s) W_j'(s) ds` (`k x k`, row-major, symmetric to
/// the bit) of the shape functions `W_j = C(m, j) s^(p + j) (1 - s)^(N - p - j)`, `j < k = m +
/// 1`, of a degree-`N` family whose start fixes `p >= 2` derivatives: those of
/// [`PolyFamily`] (`p` its rest order) and of `SegmentFamily` (`p` its start order).
///
/// The closed form is [`PolyFamily::velocity_gram`]'s, with `p` for the rest order.
pub(super) fn bernstein_velocity_gram(n: usize, p: usize, k: usize) -> Vec<f64> {
    debug_assert!(p >= 2 && k >= 1 && p + k <= n + 1);
    // integral_0^1 B_{a,n-1} B_{b,n-1}, zero where an index leaves 0..=n-1.
    let product = |a: usize, b: usize| {
        let d = n - 1;
        if a > d || b > d {
            return 0.0;
        }
        binomial(d, a) * binomial(d, b) / ((2 * d + 1) as f64 * binomial(2 * d, a + b))
    };
    // W_j' = scale_j (B_{p+j-1,N-1} - B_{p+j,N-1}) (p >= 2, so p + j - 1 >= 0).
    let scale = |j: usize| n as f64 * binomial(k - 1, j) / binomial(n, p + j);
    let mut gram = vec![0.0; k * k];
    for i in 0..k {
        for j in i..k {
            let (a, b) = (p + i, p + j);
            let g = scale(i)
                * scale(j)
                * ((product(a - 1, b - 1) + product(a, b))
                    - (product(a - 1, b) + product(a, b - 1)));
            gram[i * k + j] = g;
            gram[j * k + i] = g;
        }
    }
    gram
}

/// Monomial coefficients (lowest power first) of `C(m, j) s^(p0 + j) (1 - s)^(p1 + m - j)`:
/// shape function `j` of a family whose start fixes `p0` derivatives and whose end fixes `p1`
/// ([`PolyFamily`]: both its rest order; `SegmentFamily`: its two end orders).
pub(super) fn shape_monomials(p0: usize, p1: usize, m: usize, j: usize) -> [f64; MAX_COEFFS] {
    let mut out = [0.0; MAX_COEFFS];
    let lead = binomial(m, j);
    let tail = p1 + m - j;
    for l in 0..=tail {
        let sign = if l.is_multiple_of(2) { 1.0 } else { -1.0 };
        out[p0 + j + l] = lead * sign * binomial(tail, l);
    }
    out
}

/// Value and first three derivatives of the polynomial `a` (lowest power first) at `s`.
pub(super) fn derivatives(a: &[f64], s: f64) -> [f64; 4] {
    let mut d = [0.0; 4];
    // Horner for the value and the derivatives at once (d[k] holds the k-th derivative / k!).
    for &ak in a.iter().rev() {
        d[3] = d[3] * s + d[2];
        d[2] = d[2] * s + d[1];
        d[1] = d[1] * s + d[0];
        d[0] = d[0] * s + ak;
    }
    [d[0], d[1], 2.0 * d[2], 6.0 * d[3]]
}

impl PolyFamily {
    /// The paper's quartic family (degree 4, velocity rest).
    #[must_use]
    pub const fn paper() -> Self {
        Self {
            degree: 4,
            rest: RestToRest::Velocity,
        }
    }

    /// The family of degree `degree` (4 to 12; 6 to 12 with acceleration rest).
    ///
    /// # Errors
    /// [`TrajectoryError::InvalidFamily`] with the allowed range.
    pub fn new(degree: usize, rest: RestToRest) -> Result<Self, TrajectoryError> {
        let lowest = match rest {
            RestToRest::Velocity => MIN_DEGREE,
            RestToRest::Acceleration => MIN_DEGREE + 2,
        };
        if !(lowest..=MAX_DEGREE).contains(&degree) {
            return Err(TrajectoryError::InvalidFamily {
                degree,
                lowest,
                highest: MAX_DEGREE,
                rest: rest.name(),
            });
        }
        Ok(Self { degree, rest })
    }

    /// Polynomial degree `N`.
    #[must_use]
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// The rest condition.
    #[must_use]
    pub fn rest(&self) -> RestToRest {
        self.rest
    }

    /// Whether this is the paper's quartic family.
    #[must_use]
    pub fn is_quartic(&self) -> bool {
        *self == Self::paper()
    }

    /// Free shape coefficients per joint: `N - 3` (velocity rest) or `N - 5`.
    #[must_use]
    pub fn free(&self) -> usize {
        self.degree + 1 - 2 * self.rest.order()
    }

    /// The basis at phase `s` (any real `s`; `[0, 1]` is the move).
    #[must_use]
    pub fn basis_at(&self, s: f64) -> ShapeBasis {
        let p = self.rest.order();
        let m = self.free() - 1;
        let mut shape = [[0.0; 4]; MAX_FREE];
        for (j, out) in shape.iter_mut().enumerate().take(m + 1) {
            *out = derivatives(&shape_monomials(p, p, m, j)[..=self.degree], s);
        }
        ShapeBasis {
            base: derivatives(self.rest.base(), s),
            shape,
            len: m + 1,
        }
    }

    /// The shape coefficients of the paper's quartic with free parameter `k` (all equal to
    /// `k tf^2 - 3 Δ`); `None` for an acceleration-rest family, which holds no quartic (a
    /// quartic's end accelerations are not zero).
    #[must_use]
    pub fn quartic_shape(&self, q0: f64, q1: f64, k: f64, tf: f64) -> Option<Vec<f64>> {
        (self.rest == RestToRest::Velocity)
            .then(|| vec![k * tf * tf - 3.0 * (q1 - q0); self.free()])
    }

    /// The Gram matrix of the shape functions' phase velocities, `G_ij = integral_0^1 W_i'(s)
    /// W_j'(s) ds` (`free() x free()`, row-major, symmetric to the bit, positive-definite):
    /// `c^T G c` is the squared L2 norm over the move of the velocity the shape term adds, in
    /// `rad^2` per unit phase.
    ///
    /// Computed in closed form, with no quadrature and no cancelling monomial sums: with `N`
    /// the degree, `p` the rest order and `m = free() - 1`, `W_j = C(m, j) / C(N, p + j)
    /// B_{p+j,N}`, a Bernstein derivative is `B_{k,N}' = N (B_{k-1,N-1} - B_{k,N-1})`, and
    /// `integral_0^1 B_{a,n} B_{b,n} = C(n, a) C(n, b) / ((2n + 1) C(2n, a + b))`.
    ///
    /// The refinement searches in coordinates in which this norm is Euclidean
    /// (`planner::refine`): neighbouring Bernstein functions overlap, so raw coefficients make
    /// long narrow valleys along their differences.
    #[must_use]
    pub fn velocity_gram(&self) -> Vec<f64> {
        bernstein_velocity_gram(self.degree, self.rest.order(), self.free())
    }

    /// The member with shape coefficients `c` (`free()` of them, rad).
    ///
    /// # Errors
    /// Length mismatch, non-finite input, bad duration.
    pub fn member(
        &self,
        q0: f64,
        q1: f64,
        tf: f64,
        c: &[f64],
    ) -> Result<Anchored, TrajectoryError> {
        if c.len() != self.free() {
            return Err(TrajectoryError::LengthMismatch {
                field: "shape",
                expected: self.free(),
                found: c.len(),
            });
        }
        for (field, v) in [("q0", q0), ("q1", q1)] {
            if !v.is_finite() {
                return Err(TrajectoryError::NonFinite {
                    joint: 0,
                    field,
                    value: v,
                });
            }
        }
        if let Some(&v) = c.iter().find(|v| !v.is_finite()) {
            return Err(TrajectoryError::NonFinite {
                joint: 0,
                field: "shape",
                value: v,
            });
        }
        if !(tf.is_finite() && tf > 0.0) {
            return Err(TrajectoryError::InvalidDuration { value: tf });
        }
        let delta = q1 - q0;
        let p = self.rest.order();
        let m = self.free() - 1;
        // s expansion of q - q0 and r expansion of q - q1 (1 - P(s) = P(r), W_j(s) = W_(m-j)(r)).
        let (mut a, mut b) = ([0.0; MAX_COEFFS], [0.0; MAX_COEFFS]);
        for (k, &pk) in self.rest.base().iter().enumerate() {
            a[k] += delta * pk;
            b[k] -= delta * pk;
        }
        for (j, &cj) in c.iter().enumerate() {
            let wa = shape_monomials(p, p, m, j);
            let wb = shape_monomials(p, p, m, m - j);
            for k in 0..=self.degree {
                a[k] += cj * wa[k];
                b[k] += cj * wb[k];
            }
        }
        Anchored::new(q0, q1, tf, a, b, self.degree)
    }
}

/// A polynomial motion on `[0, tf]` anchored at both ends: `q = q0 + sum a_k s^k` evaluated on
/// the first half, `q = q1 + sum b_k r^k` on the second (`s = t / tf`, `r = (tf - t) / tf`).
///
/// The low coefficients that the boundary conditions make zero (`a_0, b_0`, `a_1, b_1` for
/// zero end velocities, `a_2, b_2` for zero end accelerations) are stored as exact zeros, so
/// the ends evaluate exactly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchored {
    pub(super) q0: f64,
    pub(super) q1: f64,
    pub(super) tf: f64,
    pub(super) a: [f64; MAX_COEFFS],
    pub(super) b: [f64; MAX_COEFFS],
    pub(super) degree: usize,
}

impl Anchored {
    fn new(
        q0: f64,
        q1: f64,
        tf: f64,
        mut a: [f64; MAX_COEFFS],
        mut b: [f64; MAX_COEFFS],
        degree: usize,
    ) -> Result<Self, TrajectoryError> {
        a[0] = 0.0;
        b[0] = 0.0;
        a[1] = 0.0;
        b[1] = 0.0;
        if let Some(&v) = a.iter().chain(&b).find(|v| !v.is_finite()) {
            return Err(TrajectoryError::NonFinite {
                joint: 0,
                field: "coefficient",
                value: v,
            });
        }
        Ok(Self {
            q0,
            q1,
            tf,
            a,
            b,
            degree,
        })
    }

    /// A member recognised from monomial coefficients in `t` (highest power first) whose
    /// `t^1` coefficient is zero and whose velocity at `tf` is zero within `1e-9` relative
    /// (what a plan document stores); `None` otherwise.
    pub(super) fn recognise(coeffs: &[f64], tf: f64) -> Option<Self> {
        let n = coeffs.len().checked_sub(1)?;
        if n < 2 || coeffs[n - 1] != 0.0 {
            return None;
        }
        let q0 = coeffs[n];
        // a_k = c_k tf^k (relative to q0).
        let mut a = [0.0; MAX_COEFFS];
        let mut scale = 1.0;
        for k in 1..=n {
            scale *= tf;
            a[k] = coeffs[n - k] * scale;
        }
        // Mirror around s = 1: s^j = sum_k C(j, k) (-r)^k.
        let mut b = [0.0; MAX_COEFFS];
        for (j, &aj) in a.iter().enumerate().take(n + 1) {
            for (k, bk) in b.iter_mut().enumerate().take(j + 1) {
                let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
                *bk += sign * binomial(j, k) * aj;
            }
        }
        let q1 = q0 + b[0];
        let speed_scale: f64 = a.iter().enumerate().map(|(k, x)| k as f64 * x.abs()).sum();
        if !(q1.is_finite() && b[1].abs() <= 1e-9 * speed_scale.max(f64::MIN_POSITIVE)) {
            return None;
        }
        Self::new(q0, q1, tf, a, b, n).ok()
    }

    /// Monomial coefficients in `t`, highest power first (`N + 1` of them).
    pub(super) fn t_coefficients(&self) -> Vec<f64> {
        let mut c = vec![0.0; self.degree + 1];
        let mut scale = 1.0;
        for k in 1..=self.degree {
            scale /= self.tf;
            c[self.degree - k] = self.a[k] * scale;
        }
        c[self.degree] = self.q0;
        c
    }

    /// The `order`-th time derivative (0 to 3) at `t`.
    #[inline]
    pub(super) fn derivative(&self, t: f64, order: usize) -> f64 {
        let tf = self.tf;
        if t == 0.0 && order == 0 {
            return self.q0;
        }
        if t == tf && order == 0 {
            return self.q1;
        }
        let s = t / tf;
        let (coeffs, x, anchor, sign) = if s <= 0.5 {
            (&self.a, s, self.q0, 1.0)
        } else {
            // d/dt = -(1/tf) d/dr
            (
                &self.b,
                (tf - t) / tf,
                self.q1,
                if order.is_multiple_of(2) { 1.0 } else { -1.0 },
            )
        };
        let d = derivatives(&coeffs[..=self.degree], x);
        let v = if order == 0 {
            anchor + d[0]
        } else {
            sign * d[order] / tf.powi(order as i32)
        };
        v + 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::test_util::{Rng, assert_velocity_gram};
    use crate::trajectory::{JointPolynomial, roots};

    fn families() -> Vec<PolyFamily> {
        let mut out = Vec::new();
        for n in MIN_DEGREE..=MAX_DEGREE {
            out.push(PolyFamily::new(n, RestToRest::Velocity).unwrap());
            if n >= 6 {
                out.push(PolyFamily::new(n, RestToRest::Acceleration).unwrap());
            }
        }
        out
    }

    /// The Gram matrix against dense quadrature of the basis's own phase derivatives, and
    /// symmetric positive-definite, in every family.
    #[test]
    fn the_velocity_gram_is_the_integral_of_the_basis_slopes_products() {
        for family in families() {
            assert_velocity_gram(
                &format!("{family:?}"),
                &family.velocity_gram(),
                family.free(),
                |s, j| family.basis_at(s).shape[j][1],
            );
        }
    }

    #[test]
    fn degrees_and_free_coefficients() {
        assert_eq!(PolyFamily::paper().free(), 1);
        assert_eq!(PolyFamily::new(8, RestToRest::Velocity).unwrap().free(), 5);
        assert_eq!(
            PolyFamily::new(8, RestToRest::Acceleration).unwrap().free(),
            3
        );
        for (n, rest) in [
            (3, RestToRest::Velocity),
            (13, RestToRest::Velocity),
            (5, RestToRest::Acceleration),
        ] {
            let e = PolyFamily::new(n, rest).unwrap_err();
            assert!(matches!(e, TrajectoryError::InvalidFamily { degree, .. } if degree == n));
        }
    }

    /// Exact zeros at both ends, in every degree and for random shapes.
    #[test]
    fn boundary_conditions_are_exact_in_every_degree() {
        let mut rng = Rng::new(3);
        for f in families() {
            for _ in 0..50 {
                let q0 = rng.uniform(-3.0, 3.0);
                let q1 = rng.uniform(-3.0, 3.0);
                let tf = rng.uniform(0.1, 12.0);
                let c: Vec<f64> = (0..f.free()).map(|_| rng.uniform(-4.0, 4.0)).collect();
                let p = JointPolynomial::from_anchored(f.member(q0, q1, tf, &c).unwrap());
                assert_eq!(p.degree(), f.degree());
                assert_eq!(p.position(0.0), q0);
                assert_eq!(p.position(tf), q1);
                for t in [0.0, tf] {
                    let v = p.velocity(t);
                    assert!(v == 0.0 && v.is_sign_positive(), "{f:?} qd({t}) = {v:?}");
                    if f.rest() == RestToRest::Acceleration {
                        let a = p.acceleration(t);
                        assert!(a == 0.0 && a.is_sign_positive(), "{f:?} qdd({t}) = {a:?}");
                    }
                }
                // The monomial coefficients in t describe the same polynomial.
                let coeffs = p.coefficients();
                assert_eq!(coeffs.len(), f.degree() + 1);
                // Horner in t loses a few digits per derivative at degree 12 (the monomial
                // coefficients of a Bernstein form alternate in sign and grow like 2^N).
                let scale = q0.abs() + q1.abs() + c.iter().map(|x| x.abs()).sum::<f64>();
                for i in 0..=10 {
                    let t = tf * f64::from(i) / 10.0;
                    let tol = 1e-11 * scale;
                    assert!((p.position(t) - roots::horner(coeffs, t)).abs() <= tol);
                    let v = roots::horner_derivative(coeffs, t, 1);
                    assert!((p.velocity(t) - v).abs() <= 1e1 * tol / tf);
                    let a = roots::horner_derivative(coeffs, t, 2);
                    assert!((p.acceleration(t) - a).abs() <= 1e2 * tol / (tf * tf));
                    let j = roots::horner_derivative(coeffs, t, 3);
                    let err = (p.jerk(t) - j).abs() * tf.powi(3) / scale;
                    assert!(err <= 1e-8, "{f:?} jerk relative error {err:e}");
                    // The basis' four orders at once are its single sums, to the bit.
                    let basis = f.basis_at(f64::from(i) / 10.0);
                    let all = basis.eval_all(q1 - q0, &c);
                    for (order, v) in all.iter().enumerate() {
                        assert_eq!(v.to_bits(), basis.eval(order, q1 - q0, &c).to_bits());
                    }
                }
            }
        }
    }

    /// The quartic with parameter k is the member with every shape coefficient k tf^2 - 3 Δ.
    #[test]
    fn every_velocity_family_contains_the_quartic() {
        let mut rng = Rng::new(11);
        for f in families()
            .into_iter()
            .filter(|f| f.rest() == RestToRest::Velocity)
        {
            for _ in 0..40 {
                let q0 = rng.uniform(-3.0, 3.0);
                let q1 = rng.uniform(-3.0, 3.0);
                let tf = rng.uniform(0.2, 10.0);
                let k = rng.uniform(-2.0, 2.0);
                let quartic = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
                let c = f.quartic_shape(q0, q1, k, tf).unwrap();
                let member = JointPolynomial::from_anchored(f.member(q0, q1, tf, &c).unwrap());
                let scale = 1.0 + q0.abs() + q1.abs() + k.abs() * tf * tf;
                for i in 0..=20 {
                    let t = tf * f64::from(i) / 20.0;
                    let (a, b) = (quartic.eval(t), member.eval(t));
                    assert!((a.0 - b.0).abs() <= 1e-13 * scale, "{f:?} q({t})");
                    assert!((a.1 - b.1).abs() <= 1e-13 * scale / tf, "{f:?} qd({t})");
                    assert!((a.2 - b.2).abs() <= 1e-12 * scale / (tf * tf), "{f:?}");
                }
                // Its monomial coefficients are the quartic's, zeros above degree 4.
                let mc = member.coefficients();
                let qc = quartic.coefficients();
                let pad = mc.len() - qc.len();
                for (i, &x) in mc.iter().enumerate() {
                    let want = if i < pad { 0.0 } else { qc[i - pad] };
                    let tol = 1e-12 * scale / tf.powi((mc.len() - 1 - i) as i32);
                    assert!(
                        (x - want).abs() <= tol,
                        "{f:?} coefficient {i}: {x} vs {want}"
                    );
                }
            }
        }
        // Zero shape: the cubic (velocity rest) and the quintic (acceleration rest).
        let cubic = JointPolynomial::cubic(0.3, 1.1, 2.0).unwrap();
        let quintic = JointPolynomial::quintic(0.3, 1.1, 2.0).unwrap();
        for (f, base) in [
            (PolyFamily::new(9, RestToRest::Velocity).unwrap(), cubic),
            (
                PolyFamily::new(9, RestToRest::Acceleration).unwrap(),
                quintic,
            ),
        ] {
            let m = JointPolynomial::from_anchored(
                f.member(0.3, 1.1, 2.0, &vec![0.0; f.free()]).unwrap(),
            );
            for i in 0..=8 {
                let t = 0.25 * f64::from(i);
                assert!((m.position(t) - base.position(t)).abs() < 1e-14);
            }
        }
    }

    /// The basis reproduces the member's derivatives.
    #[test]
    fn basis_matches_the_member() {
        let mut rng = Rng::new(5);
        for f in families() {
            let (q0, q1, tf) = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), 2.5);
            let c: Vec<f64> = (0..f.free()).map(|_| rng.uniform(-2.0, 2.0)).collect();
            let p = JointPolynomial::from_anchored(f.member(q0, q1, tf, &c).unwrap());
            for i in 0..=10 {
                let s = f64::from(i) / 10.0;
                let b = f.basis_at(s);
                let t = s * tf;
                let delta = q1 - q0;
                assert!((q0 + b.eval(0, delta, &c) - p.position(t)).abs() < 1e-12);
                assert!((b.eval(1, delta, &c) / tf - p.velocity(t)).abs() < 1e-12);
                assert!((b.eval(2, delta, &c) / (tf * tf) - p.acceleration(t)).abs() < 1e-12);
                assert!((b.eval(3, delta, &c) / tf.powi(3) - p.jerk(t)).abs() < 1e-11);
            }
        }
    }

    #[test]
    fn members_are_recognised_from_their_coefficients() {
        let mut rng = Rng::new(9);
        for f in families() {
            let tf = rng.uniform(0.5, 8.0);
            let c: Vec<f64> = (0..f.free()).map(|_| rng.uniform(-2.0, 2.0)).collect();
            let p = JointPolynomial::from_anchored(f.member(0.2, -0.9, tf, &c).unwrap());
            let back = JointPolynomial::from_coefficients(p.coefficients())
                .unwrap()
                .recognise(tf);
            assert_eq!(back.velocity(0.0), 0.0);
            assert_eq!(back.velocity(tf), 0.0, "{f:?}");
            // The goal is the polynomial's value at tf: equal to the original up to round-off
            // of the monomial coefficients.
            assert!((back.position(tf) + 0.9).abs() < 1e-10, "{f:?}");
            assert!((back.position(0.37 * tf) - p.position(0.37 * tf)).abs() < 1e-10);
            // Given the goal it was planned for, it ends exactly there, at rest.
            let pinned = back.with_end(-0.9);
            assert_eq!(pinned.position(tf), -0.9, "{f:?}");
            assert_eq!(pinned.velocity(tf), 0.0, "{f:?}");
            assert_eq!(pinned.position(0.0), 0.2, "{f:?}");
            assert!((pinned.position(0.37 * tf) - back.position(0.37 * tf)).abs() < 1e-12);
        }
        // Non-zero end velocity: stays general.
        let g = JointPolynomial::from_coefficients(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap()
            .recognise(1.0);
        assert_eq!(g.family(), crate::trajectory::Family::General);
    }

    #[test]
    fn bad_members_are_rejected() {
        let f = PolyFamily::new(8, RestToRest::Velocity).unwrap();
        assert!(matches!(
            f.member(0.0, 1.0, 1.0, &[0.0; 4]),
            Err(TrajectoryError::LengthMismatch { expected: 5, .. })
        ));
        assert!(
            f.member(0.0, 1.0, 1.0, &[0.0, f64::NAN, 0.0, 0.0, 0.0])
                .is_err()
        );
        assert!(f.member(0.0, 1.0, 0.0, &[0.0; 5]).is_err());
        assert!(f.member(f64::INFINITY, 1.0, 1.0, &[0.0; 5]).is_err());
    }
}
