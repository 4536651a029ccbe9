//! Segments of a work cycle: degree-N polynomials with given end velocities (and accelerations).
//!
//! A cycle passes through fly-by points without stopping, so its segments start and end with
//! velocities (and, for continuity of acceleration, accelerations) that the planner chooses. A
//! segment fixes, at each end, the position and velocity (order 2: a stop, the acceleration free
//! as in the paper's quartic) or the position, velocity and acceleration (order 3: a fly-by
//! point, or a stop with [`super::RestToRest::Acceleration`]). With `s = t / tf`, `r = 1 - s`,
//! `Δ = q1 - q0` and the end data `v0, a0, v1, a1`,
//!
//! ```text
//! q(s) = q0 + Δ H_q1(s) + tf v0 H_v0(s) + tf v1 H_v1(s) + tf^2 a0 H_a0(s) + tf^2 a1 H_a1(s)
//!        + s^p0 r^p1 sum_{j=0..m} c_j B_{j,m}(s)
//! ```
//!
//! where the `H` are the two-point Hermite basis polynomials of degree `p0 + p1 - 1` for the
//! end orders `p0, p1` (the unique polynomials with one unit datum and all others zero; the
//! `a` terms are present only at an order-3 end) and `B_{j,m}` the Bernstein polynomials of
//! degree `m = N - p0 - p1`: `N + 1 - p0 - p1` free shape coefficients per joint. This is the
//! [`PolyFamily`](super::PolyFamily) construction with the base generalised from "rest" to any
//! end data, and for zero end data and equal orders it is that family exactly (base
//! `H_q1 = s^2 (3 - 2s)` or the quintic's, weight `s^p r^p`), with the same reasons for
//! Bernstein shape coefficients: a well-conditioned basis, local coordinates, and positions,
//! velocities and accelerations affine in the coefficients and in the end data.

use super::error::TrajectoryError;
use super::poly::JointPolynomial;
use super::roots::MAX_COEFFS;
use super::shape::{MAX_DEGREE, MAX_FREE, bernstein_velocity_gram, derivatives, shape_monomials};

/// The data at one end of a segment: position, velocity and acceleration (the acceleration is
/// used only at an end of order 3).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EndState {
    pub q: f64,
    pub v: f64,
    pub a: f64,
}

/// Hermite basis polynomials, lowest power first, for end orders `(p0, p1)`:
/// `[H_q1, H_v0, H_v1, H_a0, H_a1]` (the `a` entries zero where that end has order 2).
fn hermite(p0: usize, p1: usize) -> [&'static [f64]; 5] {
    match (p0, p1) {
        (2, 2) => [
            &[0.0, 0.0, 3.0, -2.0],
            &[0.0, 1.0, -2.0, 1.0],
            &[0.0, 0.0, -1.0, 1.0],
            &[],
            &[],
        ],
        (2, 3) => [
            &[0.0, 0.0, 6.0, -8.0, 3.0],
            &[0.0, 1.0, -3.0, 3.0, -1.0],
            &[0.0, 0.0, -3.0, 5.0, -2.0],
            &[],
            &[0.0, 0.0, 0.5, -1.0, 0.5],
        ],
        (3, 2) => [
            &[0.0, 0.0, 0.0, 4.0, -3.0],
            &[0.0, 1.0, 0.0, -3.0, 2.0],
            &[0.0, 0.0, 0.0, -1.0, 1.0],
            &[0.0, 0.0, 0.5, -1.0, 0.5],
            &[],
        ],
        _ => [
            &[0.0, 0.0, 0.0, 10.0, -15.0, 6.0],
            &[0.0, 1.0, 0.0, -6.0, 8.0, -3.0],
            &[0.0, 0.0, 0.0, -4.0, 7.0, -3.0],
            &[0.0, 0.0, 0.5, -1.5, 1.5, -0.5],
            &[0.0, 0.0, 0.0, 0.5, -1.0, 0.5],
        ],
    }
}

/// A family of segments: one degree, one order at each end.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SegmentFamily {
    degree: usize,
    /// Derivatives fixed at the start (2: position and velocity; 3: and acceleration).
    start_order: usize,
    end_order: usize,
}

/// Values at one phase `s` of a [`SegmentFamily`]'s basis with their first three derivatives
/// with respect to `s` (divide the k-th by `tf^k` for time derivatives).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentBasis {
    /// `H_q1, H_v0, H_v1, H_a0, H_a1`, each `[H, H', H'', H''']`.
    pub ends: [[f64; 4]; 5],
    /// Per shape coefficient j: `W_j` and its derivatives.
    pub shape: [[f64; 4]; MAX_FREE],
    pub len: usize,
}

/// The end data of one joint's segment scaled to the phase variable: `[Δ, tf v0, tf v1,
/// tf^2 a0, tf^2 a1]` (zero accelerations at order-2 ends).
#[must_use]
pub fn end_weights(start: EndState, end: EndState, tf: f64) -> [f64; 5] {
    [
        end.q - start.q,
        tf * start.v,
        tf * end.v,
        tf * tf * start.a,
        tf * tf * end.a,
    ]
}

impl SegmentBasis {
    /// Derivative `order` (0 to 3) with respect to `s` of `q - q0`, for end weights `e`
    /// ([`end_weights`]) and shape coefficients `c`.
    #[inline]
    #[must_use]
    pub fn eval(&self, order: usize, e: &[f64; 5], c: &[f64]) -> f64 {
        let mut v = 0.0;
        for (h, &w) in self.ends.iter().zip(e) {
            v += w * h[order];
        }
        for (w, &cj) in self.shape[..self.len].iter().zip(c) {
            v += cj * w[order];
        }
        v
    }

    /// Derivatives 0 to 3 with respect to `s` of `q - q0` at once: `[eval(0, ..), ..,
    /// eval(3, ..)]`, the same sums in the same order (so equal to the bit), as one pass over
    /// the basis in four lanes.
    #[inline]
    #[must_use]
    pub fn eval_all(&self, e: &[f64; 5], c: &[f64]) -> [f64; 4] {
        let mut v = [0.0; 4];
        for (h, &w) in self.ends.iter().zip(e) {
            for (v, h) in v.iter_mut().zip(h) {
                *v += w * h;
            }
        }
        for (h, &cj) in self.shape[..self.len].iter().zip(c) {
            for (v, h) in v.iter_mut().zip(h) {
                *v += cj * h;
            }
        }
        v
    }
}

impl SegmentFamily {
    /// Degree `degree` with the acceleration fixed at the start and/or the end.
    ///
    /// # Errors
    /// [`TrajectoryError::InvalidFamily`] unless the degree leaves at least one free shape
    /// coefficient (`degree >= p0 + p1`) and is at most [`MAX_DEGREE`].
    pub fn new(
        degree: usize,
        start_acceleration: bool,
        end_acceleration: bool,
    ) -> Result<Self, TrajectoryError> {
        let start_order = 2 + usize::from(start_acceleration);
        let end_order = 2 + usize::from(end_acceleration);
        let lowest = start_order + end_order;
        if !(lowest..=MAX_DEGREE).contains(&degree) {
            return Err(TrajectoryError::InvalidFamily {
                degree,
                lowest,
                highest: MAX_DEGREE,
                rest: match (start_acceleration, end_acceleration) {
                    (false, false) => "velocity",
                    (true, true) => "acceleration",
                    _ => "mixed",
                },
            });
        }
        Ok(Self {
            degree,
            start_order,
            end_order,
        })
    }

    #[must_use]
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// Whether the start (end) acceleration is fixed.
    #[must_use]
    pub fn fixes_acceleration(&self) -> (bool, bool) {
        (self.start_order == 3, self.end_order == 3)
    }

    /// Free shape coefficients per joint, `N + 1 - p0 - p1`.
    #[must_use]
    pub fn free(&self) -> usize {
        self.degree + 1 - self.start_order - self.end_order
    }

    /// The Gram matrix of the shape functions' phase velocities, `G_ij = integral_0^1 W_i'(s)
    /// W_j'(s) ds` (`free() x free()`, row-major, symmetric to the bit, positive-definite), in
    /// closed form as [`PolyFamily::velocity_gram`](super::PolyFamily::velocity_gram)'s: the
    /// fly-by search whitens every segment's shape coordinates with it.
    #[must_use]
    pub fn velocity_gram(&self) -> Vec<f64> {
        bernstein_velocity_gram(self.degree, self.start_order, self.free())
    }

    /// The basis at phase `s`.
    #[must_use]
    pub fn basis_at(&self, s: f64) -> SegmentBasis {
        let (p0, p1) = (self.start_order, self.end_order);
        let mut ends = [[0.0; 4]; 5];
        for (out, h) in ends.iter_mut().zip(hermite(p0, p1)) {
            if !h.is_empty() {
                *out = derivatives(h, s);
            }
        }
        let m = self.free() - 1;
        let mut shape = [[0.0; 4]; MAX_FREE];
        for (j, out) in shape.iter_mut().enumerate().take(m + 1) {
            *out = derivatives(&shape_monomials(p0, p1, m, j)[..=self.degree], s);
        }
        SegmentBasis {
            ends,
            shape,
            len: m + 1,
        }
    }

    /// The member from `start` to `end` over `tf` with shape coefficients `c`, as a polynomial
    /// in the segment's time, exact at the start (`q(0) = q0`, `qd(0) = v0`, `qdd(0) = a0`
    /// to round-off of one product) and at the end to round-off.
    ///
    /// # Errors
    /// Length mismatch, non-finite input, bad duration.
    pub fn member(
        &self,
        start: EndState,
        end: EndState,
        tf: f64,
        c: &[f64],
    ) -> Result<JointPolynomial, TrajectoryError> {
        if c.len() != self.free() {
            return Err(TrajectoryError::LengthMismatch {
                field: "shape",
                expected: self.free(),
                found: c.len(),
            });
        }
        if !(tf.is_finite() && tf > 0.0) {
            return Err(TrajectoryError::InvalidDuration { value: tf });
        }
        let e = end_weights(start, end, tf);
        let (p0, p1) = (self.start_order, self.end_order);
        let mut a = [0.0; MAX_COEFFS];
        a[0] = start.q;
        for (h, w) in hermite(p0, p1).iter().zip(e) {
            for (k, hk) in h.iter().enumerate() {
                a[k] += w * hk;
            }
        }
        let m = self.free() - 1;
        for (j, &cj) in c.iter().enumerate() {
            for (k, wk) in shape_monomials(p0, p1, m, j)
                .iter()
                .enumerate()
                .take(self.degree + 1)
            {
                a[k] += cj * wk;
            }
        }
        // s^k = t^k / tf^k; highest power first.
        let mut scale = 1.0;
        let mut t = [0.0; MAX_COEFFS];
        for (k, ak) in a.iter().enumerate().take(self.degree + 1) {
            t[self.degree - k] = ak * scale;
            scale /= tf;
        }
        JointPolynomial::from_coefficients(&t[..=self.degree])
    }

    /// Least-squares shape coefficients of the member from `start` to `end` over `tf` closest
    /// to `target(s)` (a position at phase `s`) at `samples` phases: used to start a search
    /// from a motion outside the family.
    #[must_use]
    pub fn fit(
        &self,
        start: EndState,
        end: EndState,
        tf: f64,
        target: impl Fn(f64) -> f64,
        samples: usize,
    ) -> Vec<f64> {
        let m = self.free();
        let e = end_weights(start, end, tf);
        let rows = samples.max(m + 1);
        let mut a = nalgebra::DMatrix::<f64>::zeros(rows, m);
        let mut b = nalgebra::DVector::<f64>::zeros(rows);
        for r in 0..rows {
            let s = (r as f64 + 0.5) / rows as f64;
            let basis = self.basis_at(s);
            for j in 0..m {
                a[(r, j)] = basis.shape[j][0];
            }
            b[r] = target(s) - start.q - basis.eval(0, &e, &[]);
        }
        match a.svd(true, true).solve(&b, 1e-12) {
            Ok(x) if x.iter().all(|v| v.is_finite()) => x.iter().copied().collect(),
            _ => vec![0.0; m],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::test_util::assert_velocity_gram;
    use crate::trajectory::{PolyFamily, RestToRest};

    fn ends() -> (EndState, EndState) {
        (
            EndState {
                q: 0.3,
                v: -0.7,
                a: 2.5,
            },
            EndState {
                q: -1.1,
                v: 0.4,
                a: -1.5,
            },
        )
    }

    #[test]
    fn every_order_meets_its_end_data() {
        let (a, b) = ends();
        let tf = 1.7;
        for (sa, ea) in [(false, false), (false, true), (true, false), (true, true)] {
            for degree in (4 + usize::from(sa) + usize::from(ea))..=12 {
                let f = SegmentFamily::new(degree, sa, ea).unwrap();
                let c: Vec<f64> = (0..f.free()).map(|j| 0.3 * j as f64 - 0.2).collect();
                let p = f.member(a, b, tf, &c).unwrap();
                assert_eq!(p.degree(), degree);
                let close = |x: f64, y: f64| (x - y).abs() < 1e-9 * (1.0 + y.abs());
                assert!(close(p.position(0.0), a.q) && close(p.position(tf), b.q));
                assert!(close(p.velocity(0.0), a.v) && close(p.velocity(tf), b.v));
                if sa {
                    assert!(close(p.acceleration(0.0), a.a), "{degree} start acc");
                }
                if ea {
                    assert!(close(p.acceleration(tf), b.a), "{degree} end acc");
                }
                // The basis evaluation agrees with the polynomial.
                let e = end_weights(a, b, tf);
                for k in 0..=10 {
                    let s = k as f64 / 10.0;
                    let basis = f.basis_at(s);
                    let t = s * tf;
                    assert!(close(a.q + basis.eval(0, &e, &c), p.position(t)));
                    assert!(close(basis.eval(1, &e, &c) / tf, p.velocity(t)));
                    assert!(close(basis.eval(2, &e, &c) / (tf * tf), p.acceleration(t)));
                    assert!(close(basis.eval(3, &e, &c) / tf.powi(3), p.jerk(t)));
                    // All four orders at once are the same sums, to the bit.
                    let all = basis.eval_all(&e, &c);
                    for (order, v) in all.iter().enumerate() {
                        assert_eq!(v.to_bits(), basis.eval(order, &e, &c).to_bits());
                    }
                }
            }
        }
    }

    #[test]
    fn rest_ends_give_the_rest_to_rest_family() {
        let tf = 2.3;
        let (q0, q1) = (0.4, -0.9);
        for (rest, acc) in [
            (RestToRest::Velocity, false),
            (RestToRest::Acceleration, true),
        ] {
            let family = PolyFamily::new(8, rest).unwrap();
            let seg = SegmentFamily::new(8, acc, acc).unwrap();
            assert_eq!(family.free(), seg.free());
            let c: Vec<f64> = (0..seg.free()).map(|j| (j as f64).sin()).collect();
            let at = |q| EndState { q, v: 0.0, a: 0.0 };
            let p = seg.member(at(q0), at(q1), tf, &c).unwrap();
            let r = crate::trajectory::Trajectory::member(&family, &[q0], &[q1], &c, tf).unwrap();
            for k in 0..=20 {
                let t = tf * k as f64 / 20.0;
                assert!((p.position(t) - r.joints[0].position(t)).abs() < 1e-12);
                assert!((p.acceleration(t) - r.joints[0].acceleration(t)).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn degrees_without_a_free_coefficient_are_rejected() {
        assert!(SegmentFamily::new(5, true, true).is_err());
        assert!(SegmentFamily::new(4, false, true).is_err());
        assert!(SegmentFamily::new(13, false, false).is_err());
        assert_eq!(SegmentFamily::new(6, true, true).unwrap().free(), 1);
    }

    #[test]
    fn the_velocity_gram_is_the_integral_of_the_basis_slopes_products() {
        for degree in 4..=MAX_DEGREE {
            for (sa, ea) in [(false, false), (false, true), (true, false), (true, true)] {
                let Ok(f) = SegmentFamily::new(degree, sa, ea) else {
                    continue;
                };
                assert_velocity_gram(&format!("{f:?}"), &f.velocity_gram(), f.free(), |s, j| {
                    f.basis_at(s).shape[j][1]
                });
            }
        }
    }

    #[test]
    fn fit_recovers_a_member() {
        let (a, b) = ends();
        let tf = 1.2;
        let f = SegmentFamily::new(9, true, false).unwrap();
        let c: Vec<f64> = (0..f.free()).map(|j| 0.1 * j as f64 - 0.15).collect();
        let p = f.member(a, b, tf, &c).unwrap();
        let fitted = f.fit(a, b, tf, |s| p.position(s * tf), 40);
        for (x, y) in fitted.iter().zip(&c) {
            assert!((x - y).abs() < 1e-8, "{x} vs {y}");
        }
    }
}
