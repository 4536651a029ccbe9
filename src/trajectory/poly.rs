//! One joint's motion as a polynomial of degree <= 12 in time.

use serde::{Deserialize, Serialize};

use super::error::TrajectoryError;
use super::roots::{self, Bounds, MAX_COEFFS};
use super::shape::Anchored;

/// Which family a [`JointPolynomial`] belongs to, with the parameters it was built from.
///
/// Family members are evaluated in a factored, end-point-anchored form (exact end positions,
/// exact zero end velocities); a [`Family::General`] polynomial by Horner's scheme on its
/// coefficients.
// `Anchored` holds both end expansions inline (26 numbers): a polynomial per joint, copied by
// value throughout the module; boxing it would cost `Copy` for no measurable gain.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Family {
    /// Any polynomial, known only by its coefficients.
    General,
    /// The paper's quartic (14)-(18) with zero end velocities and free parameter `k`
    /// (the cubic is the member `k = 3 (q1 - q0) / tf^2`).
    Quartic {
        /// Start position (rad).
        q0: f64,
        /// Goal position (rad).
        q1: f64,
        /// The free parameter `k` (rad/s^2), the `t^2` coefficient.
        k: f64,
        /// Duration (s).
        tf: f64,
    },
    /// The quintic minimum-jerk profile `q0 + (q1 - q0) (10 s^3 - 15 s^4 + 6 s^5)`, `s = t/tf`.
    Quintic {
        /// Start position (rad).
        q0: f64,
        /// Goal position (rad).
        q1: f64,
        /// Duration (s).
        tf: f64,
    },
    /// A member of a richer family ([`PolyFamily`](super::PolyFamily)), or a polynomial of
    /// degree > 5 recognised as having zero end velocities: evaluated from whichever end is
    /// nearer, so that both ends are exact.
    Anchored(Anchored),
}

/// The motion of one joint: `q(t) = c_n t^n + ... + c_0`, `n <= 12`.
///
/// Serialised as the bare coefficient array, highest power first: `[a, b, k, d, e]` for the
/// quartic (14) and the cubic (with `a = 0`), six coefficients for the quintic.
///
/// Evaluation is valid for every `t` (it is a polynomial); members of the quartic and quintic
/// families additionally return *exactly* `q0`, `q1` and `0.0` for position and velocity at
/// `t = 0` and `t = tf` (and, for the quintic, `0.0` acceleration there); their velocities
/// are `+0.0`, never `-0.0`, wherever they are mathematically zero. A [`Family::General`]
/// polynomial has `q(0) = e` and `qd(0) = d` exactly, nothing is guaranteed at its far end.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<f64>", into = "Vec<f64>")]
pub struct JointPolynomial {
    /// Coefficients, highest power first, right-aligned: the polynomial is `c[MAX - len..]`.
    c: [f64; MAX_COEFFS],
    len: usize,
    family: Family,
}

fn finite(field: &'static str, value: f64) -> Result<f64, TrajectoryError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(TrajectoryError::NonFinite {
            joint: 0,
            field,
            value,
        })
    }
}

fn duration(tf: f64) -> Result<f64, TrajectoryError> {
    if tf.is_finite() && tf > 0.0 {
        Ok(tf)
    } else {
        Err(TrajectoryError::InvalidDuration { value: tf })
    }
}

/// `(s, r) = (t / tf, (tf - t) / tf)`; `r` is computed from `tf - t` so that it is exactly 0
/// at `t = tf` (and exact by Sterbenz's lemma on `[tf/2, tf]`).
#[inline]
fn s_r(t: f64, tf: f64) -> (f64, f64) {
    (t / tf, (tf - t) / tf)
}

impl JointPolynomial {
    /// A general polynomial from its coefficients, highest power first (1 to 13 of them).
    ///
    /// # Errors
    /// [`TrajectoryError::CoefficientCount`] or [`TrajectoryError::NonFinite`].
    pub fn from_coefficients(coeffs: &[f64]) -> Result<Self, TrajectoryError> {
        if coeffs.is_empty() || coeffs.len() > MAX_COEFFS {
            return Err(TrajectoryError::CoefficientCount {
                found: coeffs.len(),
            });
        }
        for &x in coeffs {
            finite("coefficient", x)?;
        }
        Ok(Self::raw(coeffs, Family::General))
    }

    fn raw(coeffs: &[f64], family: Family) -> Self {
        let mut c = [0.0; MAX_COEFFS];
        c[MAX_COEFFS - coeffs.len()..].copy_from_slice(coeffs);
        Self {
            c,
            len: coeffs.len(),
            family,
        }
    }

    fn checked(coeffs: &[f64], family: Family) -> Result<Self, TrajectoryError> {
        for &x in coeffs {
            finite("coefficient", x)?;
        }
        Ok(Self::raw(coeffs, family))
    }

    /// The paper's quartic (14)-(18): `q(0) = q0`, `q(tf) = q1`, `qd(0) = qd(tf) = 0`,
    /// `a = -3 Δ/tf^4 + k/tf^2`, `b = 4 Δ/tf^3 - 2 k/tf`, `d = 0`, `e = q0`, `Δ = q1 - q0`.
    ///
    /// # Errors
    /// [`TrajectoryError::NonFinite`] (inputs or derived coefficients) or
    /// [`TrajectoryError::InvalidDuration`].
    pub fn quartic(q0: f64, q1: f64, k: f64, tf: f64) -> Result<Self, TrajectoryError> {
        let q0 = finite("q0", q0)?;
        let q1 = finite("q1", q1)?;
        let k = finite("k", k)?;
        let tf = duration(tf)?;
        let delta = finite("q1 - q0", q1 - q0)?;
        let tf2 = tf * tf;
        let a = -3.0 * delta / (tf2 * tf2) + k / tf2;
        let b = 4.0 * delta / (tf2 * tf) - 2.0 * k / tf;
        Self::checked(&[a, b, k, 0.0, q0], Family::Quartic { q0, q1, k, tf })
    }

    /// The cubic baseline: the quartic with `k = 3 Δ / tf^2`, stored with `a = 0` exactly.
    ///
    /// # Errors
    /// As [`JointPolynomial::quartic`].
    pub fn cubic(q0: f64, q1: f64, tf: f64) -> Result<Self, TrajectoryError> {
        let q0 = finite("q0", q0)?;
        let q1 = finite("q1", q1)?;
        let tf = duration(tf)?;
        let delta = finite("q1 - q0", q1 - q0)?;
        let tf2 = tf * tf;
        let k = 3.0 * delta / tf2;
        let b = -2.0 * delta / (tf2 * tf);
        Self::checked(&[0.0, b, k, 0.0, q0], Family::Quartic { q0, q1, k, tf })
    }

    /// The quintic minimum-jerk baseline `q0 + Δ (10 s^3 - 15 s^4 + 6 s^5)`, `s = t / tf`:
    /// zero velocity and acceleration at both ends.
    ///
    /// # Errors
    /// As [`JointPolynomial::quartic`].
    pub fn quintic(q0: f64, q1: f64, tf: f64) -> Result<Self, TrajectoryError> {
        let q0 = finite("q0", q0)?;
        let q1 = finite("q1", q1)?;
        let tf = duration(tf)?;
        let delta = finite("q1 - q0", q1 - q0)?;
        let tf2 = tf * tf;
        let tf3 = tf2 * tf;
        let c5 = 6.0 * delta / (tf3 * tf2);
        let c4 = -15.0 * delta / (tf2 * tf2);
        let c3 = 10.0 * delta / tf3;
        Self::checked(&[c5, c4, c3, 0.0, 0.0, q0], Family::Quintic { q0, q1, tf })
    }

    /// A member of a richer family (see [`PolyFamily::member`](super::PolyFamily::member)).
    #[must_use]
    pub fn from_anchored(a: Anchored) -> Self {
        Self::raw(&a.t_coefficients(), Family::Anchored(a))
    }

    /// Recognise a quartic or quintic family member among general coefficients (used when a
    /// trajectory is deserialised), so that its end points evaluate exactly again. A
    /// polynomial is taken as a quartic member if its degree is <= 4, `d = 0` and
    /// `qd(tf) = 0` within `1e-9` relative; as the minimum-jerk quintic if its coefficients
    /// match `Δ (6, -15, 10, 0, 0)/tf^(5,4,3,..)` within `1e-9` relative. `q1` becomes the
    /// Horner value `q(tf)`. A polynomial of higher degree with `d = 0` and `qd(tf) = 0` within
    /// `1e-9` relative becomes [`Family::Anchored`], and so does a quintic with those ends that
    /// is not the minimum-jerk one. Anything else stays [`Family::General`].
    #[must_use]
    pub fn recognise(self, tf: f64) -> Self {
        if self.family != Family::General || !(tf.is_finite() && tf > 0.0) {
            return self;
        }
        if self.len > 6 {
            return match Anchored::recognise(self.coefficients(), tf) {
                Some(a) => Self {
                    family: Family::Anchored(a),
                    ..self
                },
                None => self,
            };
        }
        const TOL: f64 = 1e-9;
        let [c5, c4, c3, c2, c1, c0] = [
            self.c[MAX_COEFFS - 6],
            self.c[MAX_COEFFS - 5],
            self.c[MAX_COEFFS - 4],
            self.c[MAX_COEFFS - 3],
            self.c[MAX_COEFFS - 2],
            self.c[MAX_COEFFS - 1],
        ];
        let q0 = c0;
        let q1 = self.position(tf);
        if c1 != 0.0 || !q1.is_finite() {
            return self;
        }
        let tf2 = tf * tf;
        if c5 == 0.0 {
            // qd(tf) = 4a tf^3 + 3b tf^2 + 2k tf
            let terms = [4.0 * c4 * tf2 * tf, 3.0 * c3 * tf2, 2.0 * c2 * tf];
            let sum: f64 = terms.iter().sum();
            let scale: f64 = terms.iter().map(|x| x.abs()).sum();
            if sum.abs() <= TOL * scale {
                return Self {
                    family: Family::Quartic { q0, q1, k: c2, tf },
                    ..self
                };
            }
        } else if c2 == 0.0 {
            let delta = q1 - q0;
            let tf3 = tf2 * tf;
            let want = [
                6.0 * delta / (tf3 * tf2),
                -15.0 * delta / (tf2 * tf2),
                10.0 * delta / tf3,
            ];
            let ok = [c5, c4, c3]
                .iter()
                .zip(want)
                .all(|(&got, w)| (got - w).abs() <= TOL * w.abs());
            if ok {
                return Self {
                    family: Family::Quintic { q0, q1, tf },
                    ..self
                };
            }
        }
        // A degree-5 member of the richer family that is neither of those.
        if c5 != 0.0
            && let Some(a) = Anchored::recognise(self.coefficients(), tf)
        {
            return Self {
                family: Family::Anchored(a),
                ..self
            };
        }
        self
    }

    /// The same motion ending exactly at `goal`: a recognised member's end position
    /// ([`recognise`](Self::recognise) takes it from the coefficients, so it carries their
    /// round-off, about 1e-15 rad) replaced by the goal it was planned for, if the two agree
    /// within `1e-9 (1 + |goal|)`. A general polynomial, or a goal that is not this motion's,
    /// leaves it unchanged.
    #[must_use]
    pub fn with_end(self, goal: f64) -> Self {
        let close = |q1: f64| (goal - q1).abs() <= 1e-9 * (1.0 + goal.abs());
        let family = match self.family {
            Family::Quartic { q0, q1, k, tf } if close(q1) => Family::Quartic {
                q0,
                q1: goal,
                k,
                tf,
            },
            Family::Quintic { q0, q1, tf } if close(q1) => Family::Quintic { q0, q1: goal, tf },
            Family::Anchored(a) if close(a.q1) => Family::Anchored(Anchored { q1: goal, ..a }),
            other => other,
        };
        Self { family, ..self }
    }

    /// The coefficients, highest power first (`[a, b, k, d, e]` for the quartic).
    #[must_use]
    pub fn coefficients(&self) -> &[f64] {
        &self.c[MAX_COEFFS - self.len..]
    }

    /// Nominal degree: number of coefficients minus one (4 for the quartic and the cubic).
    #[must_use]
    pub fn degree(&self) -> usize {
        self.len - 1
    }

    /// The family and its parameters.
    #[must_use]
    pub fn family(&self) -> Family {
        self.family
    }

    /// Position `q(t)` (rad).
    #[must_use]
    pub fn position(&self, t: f64) -> f64 {
        match self.family {
            Family::General => roots::horner(self.coefficients(), t),
            Family::Quartic { q0, q1, k, tf } => {
                if t == 0.0 {
                    return q0;
                }
                if t == tf {
                    return q1;
                }
                let delta = q1 - q0;
                let (s, r) = s_r(t, tf);
                let tr = t * r;
                if s <= 0.5 {
                    // q0 + Δ s^3 (4 - 3s) + k t^2 (1-s)^2
                    q0 + delta * s * s * s * (4.0 - 3.0 * s) + k * tr * tr
                } else {
                    // q1 - Δ (1-s)^2 (1 + 2s + 3s^2) + k t^2 (1-s)^2
                    q1 + (k * t * t - delta * (1.0 + s * (2.0 + 3.0 * s))) * r * r
                }
            }
            Family::Quintic { q0, q1, tf } => {
                if t == 0.0 {
                    return q0;
                }
                if t == tf {
                    return q1;
                }
                let delta = q1 - q0;
                let (s, r) = s_r(t, tf);
                if s <= 0.5 {
                    q0 + delta * s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
                } else {
                    // 1 - (10 s^3 - 15 s^4 + 6 s^5) = (1-s)^3 (1 + 3s + 6s^2)
                    q1 - delta * r * r * r * (1.0 + s * (3.0 + 6.0 * s))
                }
            }
            Family::Anchored(a) => a.derivative(t, 0),
        }
    }

    /// Velocity `qd(t)` (rad/s).
    #[must_use]
    pub fn velocity(&self, t: f64) -> f64 {
        match self.family {
            Family::General => roots::horner_derivative(self.coefficients(), t, 1),
            Family::Quartic { q0, q1, k, tf } => {
                if t == 0.0 || t == tf {
                    return 0.0;
                }
                // qd = t (tf - t) (2k/tf - 4a t) = s (1-s) (12 Δ s / tf + 2 k tf (1 - 2s))
                let (s, r) = s_r(t, tf);
                s * r * (12.0 * (q1 - q0) * s / tf + 2.0 * k * tf * (r - s)) + 0.0
            }
            Family::Quintic { q0, q1, tf } => {
                if t == 0.0 || t == tf {
                    return 0.0;
                }
                let (s, r) = s_r(t, tf);
                let sr = s * r;
                30.0 * (q1 - q0) * sr * sr / tf + 0.0
            }
            Family::Anchored(a) => a.derivative(t, 1),
        }
    }

    /// Acceleration `qdd(t)` (rad/s^2).
    #[must_use]
    pub fn acceleration(&self, t: f64) -> f64 {
        match self.family {
            Family::General => roots::horner_derivative(self.coefficients(), t, 2),
            Family::Quartic { q0, q1, k, tf } => {
                // Δ P'' + k R'' = 12 Δ s (2 - 3s) / tf^2 + 2k (1 - 6 s (1-s))
                let (s, r) = s_r(t, tf);
                12.0 * (q1 - q0) * s * (2.0 * r - s) / (tf * tf) + 2.0 * k * (1.0 - 6.0 * s * r)
            }
            Family::Quintic { q0, q1, tf } => {
                if t == 0.0 || t == tf {
                    return 0.0;
                }
                let (s, r) = s_r(t, tf);
                60.0 * (q1 - q0) * s * r * (r - s) / (tf * tf) + 0.0
            }
            Family::Anchored(a) => a.derivative(t, 2),
        }
    }

    /// Jerk `d^3 q / dt^3` (rad/s^3).
    #[must_use]
    pub fn jerk(&self, t: f64) -> f64 {
        match self.family {
            Family::General => roots::horner_derivative(self.coefficients(), t, 3),
            Family::Quartic { q0, q1, k, tf } => {
                // Δ P''' + k R''' = 24 Δ (1 - 3s) / tf^3 - 12 k (1 - 2s) / tf
                let (s, r) = s_r(t, tf);
                24.0 * (q1 - q0) * (1.0 - 3.0 * s) / (tf * tf * tf) - 12.0 * k * (r - s) / tf
            }
            Family::Quintic { q0, q1, tf } => {
                let (s, r) = s_r(t, tf);
                60.0 * (q1 - q0) * (1.0 - 6.0 * s * r) / (tf * tf * tf)
            }
            Family::Anchored(a) => a.derivative(t, 3),
        }
    }

    /// `(q, qd, qdd)` at `t`.
    #[must_use]
    pub fn eval(&self, t: f64) -> (f64, f64, f64) {
        (self.position(t), self.velocity(t), self.acceleration(t))
    }

    /// Exact minimum and maximum of the position over `[t0, t1]` (roots of `qd`).
    #[must_use]
    pub fn position_bounds(&self, t0: f64, t1: f64) -> Bounds {
        let (d, n) = roots::derivative(self.coefficients());
        roots::bounds_with(|t| self.position(t), &d[..n], t0, t1)
    }

    /// The times strictly inside `(0, tf)` where the velocity changes sign, increasing (the
    /// roots of `qd` at least `1e-9 tf` from both ends; roots of even multiplicity, where the
    /// sign does not change, may be missed).
    #[must_use]
    pub fn reversals(&self, tf: f64) -> Vec<f64> {
        let (d, n) = roots::derivative(self.coefficients());
        let margin = 1e-9 * tf;
        roots::real_roots_in(&d[..n], 0.0, tf)
            .map(|r| {
                r.as_slice()
                    .iter()
                    .copied()
                    .filter(|&t| t > margin && t < tf - margin)
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Exact minimum and maximum of the velocity over `[t0, t1]` (roots of `qdd`).
    #[must_use]
    pub fn velocity_bounds(&self, t0: f64, t1: f64) -> Bounds {
        let (d, n) = roots::derivative(self.coefficients());
        let (dd, m) = roots::derivative(&d[..n]);
        roots::bounds_with(|t| self.velocity(t), &dd[..m], t0, t1)
    }

    /// Exact minimum and maximum of the acceleration over `[t0, t1]` (roots of the jerk).
    #[must_use]
    pub fn acceleration_bounds(&self, t0: f64, t1: f64) -> Bounds {
        let (d, n) = roots::derivative(self.coefficients());
        let (dd, m) = roots::derivative(&d[..n]);
        let (ddd, l) = roots::derivative(&dd[..m]);
        roots::bounds_with(|t| self.acceleration(t), &ddd[..l], t0, t1)
    }

    /// Exact minimum and maximum of the jerk over `[t0, t1]` (roots of its derivative).
    #[must_use]
    pub fn jerk_bounds(&self, t0: f64, t1: f64) -> Bounds {
        let (d, n) = roots::derivative(self.coefficients());
        let (dd, m) = roots::derivative(&d[..n]);
        let (ddd, l) = roots::derivative(&dd[..m]);
        let (snap, k) = roots::derivative(&ddd[..l]);
        roots::bounds_with(|t| self.jerk(t), &snap[..k], t0, t1)
    }

    /// Exact extrema of position, velocity, acceleration and jerk over `[0, tf]`.
    #[must_use]
    pub fn extrema(&self, tf: f64) -> MotionExtrema {
        MotionExtrema {
            position: self.position_bounds(0.0, tf),
            velocity: self.velocity_bounds(0.0, tf),
            acceleration: self.acceleration_bounds(0.0, tf),
            jerk: self.jerk_bounds(0.0, tf),
        }
    }
}

/// Exact extrema of one joint's position, velocity and acceleration over an interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionExtrema {
    /// Position bounds (rad).
    pub position: Bounds,
    /// Velocity bounds (rad/s).
    pub velocity: Bounds,
    /// Acceleration bounds (rad/s^2).
    pub acceleration: Bounds,
    /// Jerk bounds (rad/s^3).
    pub jerk: Bounds,
}

impl TryFrom<Vec<f64>> for JointPolynomial {
    type Error = TrajectoryError;

    fn try_from(v: Vec<f64>) -> Result<Self, Self::Error> {
        Self::from_coefficients(&v)
    }
}

impl From<JointPolynomial> for Vec<f64> {
    fn from(p: JointPolynomial) -> Self {
        p.coefficients().to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::test_util::Rng;

    fn random_members(rng: &mut Rng, n: usize) -> Vec<(JointPolynomial, f64)> {
        (0..n)
            .map(|i| {
                let q0 = rng.uniform(-3.0, 3.0);
                let q1 = if i % 17 == 0 {
                    q0
                } else {
                    rng.uniform(-3.0, 3.0)
                };
                let tf = rng.uniform(0.05, 30.0);
                let kc = 3.0 * (q1 - q0) / (tf * tf);
                let k = kc + rng.uniform(-4.0, 4.0) * (kc.abs() + 1.0 / (tf * tf));
                let p = match i % 3 {
                    0 => JointPolynomial::quartic(q0, q1, k, tf),
                    1 => JointPolynomial::cubic(q0, q1, tf),
                    _ => JointPolynomial::quintic(q0, q1, tf),
                };
                (p.unwrap(), tf)
            })
            .collect()
    }

    fn endpoints(f: Family) -> (f64, f64) {
        match f {
            Family::Quartic { q0, q1, .. } | Family::Quintic { q0, q1, .. } => (q0, q1),
            Family::General | Family::Anchored(_) => unreachable!(),
        }
    }

    #[test]
    fn exact_boundary_conditions_of_every_family() {
        let mut rng = Rng::new(1);
        for (p, tf) in random_members(&mut rng, 3000) {
            let (q0, q1) = endpoints(p.family());
            assert_eq!(p.position(0.0), q0);
            assert_eq!(p.position(tf), q1);
            for t in [0.0, tf] {
                let v = p.velocity(t);
                assert!(v == 0.0 && v.is_sign_positive(), "qd({t}) = {v:?}");
            }
            if let Family::Quintic { .. } = p.family() {
                assert_eq!(p.acceleration(0.0), 0.0);
                assert_eq!(p.acceleration(tf), 0.0);
            }
            // The stored coefficients describe the same polynomial.
            let c = p.coefficients();
            let scale = c.iter().map(|x| x.abs()).fold(0.0, f64::max) * (1.0 + tf.powi(5));
            for j in 0..=8 {
                let t = tf * f64::from(j) / 8.0;
                let (q, qd, qdd) = p.eval(t);
                assert!((q - roots::horner(c, t)).abs() <= 1e-13 * scale);
                assert!((qd - roots::horner_derivative(c, t, 1)).abs() <= 1e-13 * scale);
                assert!((qdd - roots::horner_derivative(c, t, 2)).abs() <= 1e-13 * scale);
                let j3 = roots::horner_derivative(c, t, 3);
                assert!((p.jerk(t) - j3).abs() <= 1e-13 * scale);
            }
        }
    }

    #[test]
    fn coefficient_layout_and_cubic() {
        let (q0, q1, tf) = (0.25, 1.5, 2.0);
        let delta = q1 - q0;
        let k = 0.7;
        let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
        let want = [
            -3.0 * delta / tf.powi(4) + k / (tf * tf),
            4.0 * delta / tf.powi(3) - 2.0 * k / tf,
            k,
            0.0,
            q0,
        ];
        assert_eq!(p.coefficients(), &want);
        assert_eq!(p.degree(), 4);
        let c = JointPolynomial::cubic(q0, q1, tf).unwrap();
        assert_eq!(c.coefficients()[0], 0.0);
        assert_eq!(c.coefficients()[2], 3.0 * delta / (tf * tf));
        // Cubic: qdd(0) = 6Δ/tf^2, qdd(tf) = -6Δ/tf^2, peak velocity 1.5 Δ / tf at tf/2.
        assert!((c.acceleration(0.0) - 6.0 * delta / (tf * tf)).abs() < 1e-15);
        assert!((c.acceleration(tf) + 6.0 * delta / (tf * tf)).abs() < 1e-15);
        assert!((c.velocity(1.0) - 1.5 * delta / tf).abs() < 1e-15);
        let q = JointPolynomial::quintic(q0, q1, tf).unwrap();
        assert_eq!(q.degree(), 5);
        assert!((q.velocity(1.0) - 1.875 * delta / tf).abs() < 1e-15);
        assert!(q.acceleration(1.0).abs() < 1e-15);
    }

    #[test]
    fn invalid_inputs_are_rejected() {
        use TrajectoryError as E;
        assert!(matches!(
            JointPolynomial::quartic(f64::NAN, 1.0, 0.0, 1.0),
            Err(E::NonFinite { field: "q0", .. })
        ));
        assert!(matches!(
            JointPolynomial::quartic(0.0, f64::INFINITY, 0.0, 1.0),
            Err(E::NonFinite { field: "q1", .. })
        ));
        assert!(matches!(
            JointPolynomial::quartic(0.0, 1.0, f64::NAN, 1.0),
            Err(E::NonFinite { field: "k", .. })
        ));
        assert!(matches!(
            JointPolynomial::cubic(0.0, 1.0, 0.0),
            Err(E::InvalidDuration { .. })
        ));
        assert!(matches!(
            JointPolynomial::quintic(0.0, 1.0, -1.0),
            Err(E::InvalidDuration { .. })
        ));
        assert!(matches!(
            JointPolynomial::quintic(0.0, 1.0, 1e-70),
            Err(E::NonFinite {
                field: "coefficient",
                ..
            })
        ));
        assert!(matches!(
            JointPolynomial::from_coefficients(&[0.0; 14]),
            Err(E::CoefficientCount { found: 14 })
        ));
        assert!(JointPolynomial::from_coefficients(&[]).is_err());
    }

    #[test]
    fn serde_is_the_coefficient_array_and_recognise_restores_families() {
        let mut rng = Rng::new(5);
        for (p, tf) in random_members(&mut rng, 300) {
            let json = serde_json::to_string(&p).unwrap();
            // serde_json without its `float_roundtrip` feature may parse 1 ulp off.
            let close = |a: &[f64], b: &[f64]| {
                a.len() == b.len()
                    && a.iter()
                        .zip(b)
                        .all(|(x, y)| (x - y).abs() <= 2.0 * f64::EPSILON * x.abs())
            };
            let v: Vec<f64> = serde_json::from_str(&json).unwrap();
            assert!(close(&v, p.coefficients()));
            let back: JointPolynomial = serde_json::from_str(&json).unwrap();
            assert_eq!(back.family(), Family::General);
            assert!(close(back.coefficients(), p.coefficients()));
            let rec = back.recognise(tf);
            match (p.family(), rec.family()) {
                (Family::Quartic { q0, k, .. }, Family::Quartic { q0: r0, k: rk, .. }) => {
                    assert!(close(&[q0, k], &[r0, rk]));
                }
                (Family::Quintic { q0, .. }, Family::Quintic { q0: r0, .. }) => {
                    assert!(close(&[q0], &[r0]));
                }
                // A stationary quintic has the coefficients of a stationary quartic.
                (Family::Quintic { q0, q1, .. }, Family::Quartic { k, .. }) if q0 == q1 => {
                    assert_eq!(k, 0.0);
                }
                (a, b) => panic!("{a:?} recognised as {b:?}"),
            }
            assert_eq!(rec.velocity(0.0), 0.0);
            assert_eq!(rec.velocity(tf), 0.0);
            assert_eq!(rec.position(tf), back.position(tf));
        }
        // A polynomial with non-zero end velocity stays general.
        let g = JointPolynomial::from_coefficients(&[1.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap()
            .recognise(1.0);
        assert_eq!(g.family(), Family::General);
        assert!(
            serde_json::from_str::<JointPolynomial>("[1,2,3,4,5,6,7,8,9,10,11,12,13,14]").is_err()
        );
    }

    /// A member read back from its coefficients ends exactly at the goal it is given, at rest,
    /// and moves nowhere else by more than round-off; a goal that is not its own, or a general
    /// polynomial, changes nothing.
    #[test]
    fn with_end_puts_a_read_back_member_exactly_on_its_goal() {
        let mut rng = Rng::new(11);
        let mut moved = 0;
        for (p, tf) in random_members(&mut rng, 300) {
            let goal = p.position(tf);
            let back = JointPolynomial::from_coefficients(p.coefficients())
                .unwrap()
                .recognise(tf);
            moved += usize::from(back.position(tf) != goal);
            let pinned = back.with_end(goal);
            assert_eq!(pinned.position(tf), goal);
            assert_eq!(pinned.velocity(tf), 0.0);
            assert_eq!(pinned.position(0.0), back.position(0.0));
            for s in [0.1, 0.5, 0.93] {
                let t = s * tf;
                assert!((pinned.position(t) - back.position(t)).abs() <= 1e-12);
                assert!((pinned.velocity(t) - back.velocity(t)).abs() <= 1e-11);
            }
            let far = back.with_end(goal + 1e-3);
            assert_eq!(far.position(tf), back.position(tf));
        }
        // The case the pinning is for: some members' coefficients miss their goal.
        assert!(moved > 0, "no member's coefficients missed its goal");
        let g = JointPolynomial::from_coefficients(&[1.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap()
            .recognise(1.0);
        assert_eq!(g.with_end(1.0 + 1e-12).position(1.0), 1.0);
    }

    /// Dense sampling never beats the exact extrema, and comes within 1e-9 of them.
    fn check_bounds(b: Bounds, f: impl Fn(f64) -> f64, tf: f64, n: usize) {
        let (mut smin, mut smax) = (f64::INFINITY, f64::NEG_INFINITY);
        for j in 0..=n {
            let v = f(tf * j as f64 / n as f64);
            smin = smin.min(v);
            smax = smax.max(v);
        }
        let scale = b.max_abs().max(f64::MIN_POSITIVE);
        let round = 1e-14 * scale;
        assert!(b.max.value >= smax - round, "max {b:?} < sampled {smax}");
        assert!(b.min.value <= smin + round, "min {b:?} > sampled {smin}");
        assert!(
            b.max.value - smax <= 1e-9 * scale,
            "max {b:?} vs sampled {smax}"
        );
        assert!(
            smin - b.min.value <= 1e-9 * scale,
            "min {b:?} vs sampled {smin}"
        );
        assert!((f(b.max.t) - b.max.value).abs() <= round);
        assert!((0.0..=tf).contains(&b.max.t) && (0.0..=tf).contains(&b.min.t));
    }

    #[test]
    fn exact_extrema_match_dense_sampling_on_random_polynomials() {
        let mut rng = Rng::new(7);
        const N: usize = 100_000;
        for i in 0..72 {
            let n = 2 + i % 12; // 2..=13 coefficients (degree 1 to 12)
            let tf = rng.uniform(0.3, 4.0);
            // Random coefficients scaled so every term matters on [0, tf].
            let coeffs: Vec<f64> = (0..n)
                .map(|j| rng.uniform(-1.0, 1.0) / tf.powi(n - 1 - j))
                .collect();
            let p = JointPolynomial::from_coefficients(&coeffs).unwrap();
            let e = p.extrema(tf);
            check_bounds(e.position, |t| p.position(t), tf, N);
            check_bounds(e.velocity, |t| p.velocity(t), tf, N);
            check_bounds(e.acceleration, |t| p.acceleration(t), tf, N);
        }
        for (p, tf) in random_members(&mut rng, 30) {
            let e = p.extrema(tf);
            check_bounds(e.position, |t| p.position(t), tf, N);
            check_bounds(e.velocity, |t| p.velocity(t), tf, N);
            check_bounds(e.acceleration, |t| p.acceleration(t), tf, N);
        }
    }

    #[test]
    fn extrema_with_multiple_roots_of_the_derivative() {
        // qd = (t - 1)^2 (t - 2): q has an inflection at 1 and a minimum at 2.
        // q = t^4/4 - 4t^3/3 + 5t^2/2 - 2t.
        let p = JointPolynomial::from_coefficients(&[0.25, -4.0 / 3.0, 2.5, -2.0, 0.0]).unwrap();
        let b = p.position_bounds(0.0, 3.0);
        assert!((b.min.t - 2.0).abs() < 1e-7);
        assert!((b.min.value - (4.0 - 32.0 / 3.0 + 10.0 - 4.0)).abs() < 1e-14);
        check_bounds(b, |t| p.position(t), 3.0, 100_000);
        // qd = (t - 1)^3: q = (t - 1)^4 / 4, minimum 0 at t = 1.
        let p = JointPolynomial::from_coefficients(&[0.25, -1.0, 1.5, -1.0, 0.25]).unwrap();
        let b = p.position_bounds(0.0, 2.0);
        assert!(b.min.value.abs() < 1e-15 && (b.min.t - 1.0).abs() < 1e-4);
    }
}
