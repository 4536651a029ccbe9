//! The quartic family is affine in its free parameter `k`.
//!
//! Substituting (15)-(18) into (14) and collecting terms gives, with `Δ = q1 - q0`,
//! `s = t / tf`:
//!
//! ```text
//! q(t; k)   = q0 + Δ P(t)   + k R(t)      P(t) = s^3 (4 - 3s) = 4 s^3 - 3 s^4
//! qd(t; k)  =      Δ P'(t)  + k R'(t)     R(t) = t^2 (1 - s)^2
//! qdd(t; k) =      Δ P''(t) + k R''(t)
//!
//! P'  = 12 s^2 (1 - s) / tf          R'  = 2 t (1 - s) (1 - 2s)
//! P'' = 12 s (2 - 3s) / tf^2         R'' = 2 (1 - 6 s (1 - s))
//! P''' = 24 (1 - 3s) / tf^3          R''' = -12 (1 - 2s) / tf
//! ```
//!
//! (check: `a t^4 + b t^3 + k t^2 = Δ (4 s^3 - 3 s^4) + k (t^4/tf^2 - 2 t^3/tf + t^2)`, and
//! `t^4/tf^2 - 2t^3/tf + t^2 = t^2 (1 - t/tf)^2`.) A planner evaluating many `k` vectors at
//! fixed quadrature nodes can precompute these six numbers per node and get whole
//! populations' trajectories as matrix products (the paper's vector form (22)-(24)).
//!
//! The factored forms make `P'`, `R`, `R'` exactly zero at both ends and `P(tf) = 1`
//! exactly, so `Δ P' + k R'` is an exact (possibly negative) zero there.

/// The values of the basis functions `P, P', P'', R, R', R''` at one time `t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuarticBasis {
    /// `P(t) = s^3 (4 - 3s)` (dimensionless).
    pub p: f64,
    /// `P'(t)` (1/s).
    pub dp: f64,
    /// `P''(t)` (1/s^2).
    pub ddp: f64,
    /// `R(t) = t^2 (1 - s)^2` (s^2).
    pub r: f64,
    /// `R'(t)` (s).
    pub dr: f64,
    /// `R''(t)` (dimensionless).
    pub ddr: f64,
}

impl QuarticBasis {
    /// The basis at time `t` of a motion of duration `tf` (polynomial, so also defined
    /// outside `[0, tf]`; `tf` must be positive and finite for meaningful values).
    #[must_use]
    pub fn at(t: f64, tf: f64) -> Self {
        let s = t / tf;
        let r = (tf - t) / tf; // 1 - s, exactly 0 at t = tf
        let tr = t * r;
        Self {
            p: s * s * s * (4.0 - 3.0 * s),
            dp: 12.0 * s * s * r / tf,
            ddp: 12.0 * s * (2.0 * r - s) / (tf * tf),
            r: tr * tr,
            dr: 2.0 * tr * (r - s),
            ddr: 2.0 * (1.0 - 6.0 * s * r),
        }
    }

    /// The jerk basis `(P''', R''')` at `t` (1/s^3, 1/s).
    #[must_use]
    pub fn jerk_at(t: f64, tf: f64) -> (f64, f64) {
        let s = t / tf;
        let r = (tf - t) / tf;
        (
            24.0 * (1.0 - 3.0 * s) / (tf * tf * tf),
            -12.0 * (r - s) / tf,
        )
    }

    /// `q = q0 + Δ P + k R`.
    #[must_use]
    pub fn position(&self, q0: f64, delta: f64, k: f64) -> f64 {
        q0 + delta * self.p + k * self.r
    }

    /// `qd = Δ P' + k R'`.
    #[must_use]
    pub fn velocity(&self, delta: f64, k: f64) -> f64 {
        delta * self.dp + k * self.dr
    }

    /// `qdd = Δ P'' + k R''`.
    #[must_use]
    pub fn acceleration(&self, delta: f64, k: f64) -> f64 {
        delta * self.ddp + k * self.ddr
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::JointPolynomial;
    use crate::trajectory::test_util::Rng;

    #[test]
    fn basis_reproduces_the_quartic() {
        let mut rng = Rng::new(3);
        for _ in 0..2000 {
            let q0 = rng.uniform(-2.0, 2.0);
            let q1 = rng.uniform(-2.0, 2.0);
            let tf = rng.uniform(0.1, 20.0);
            let k = rng.uniform(-3.0, 3.0) / (tf * tf);
            let p = JointPolynomial::quartic(q0, q1, k, tf).unwrap();
            let delta = q1 - q0;
            let t = rng.uniform(0.0, tf);
            let b = QuarticBasis::at(t, tf);
            let scale = q0.abs() + delta.abs() + (k * tf * tf).abs();
            assert!((b.position(q0, delta, k) - p.position(t)).abs() <= 1e-14 * scale);
            assert!((b.velocity(delta, k) - p.velocity(t)).abs() <= 1e-13 * scale / tf);
            assert!(
                (b.acceleration(delta, k) - p.acceleration(t)).abs() <= 1e-13 * scale / (tf * tf)
            );
            let (jp, jr) = QuarticBasis::jerk_at(t, tf);
            assert!((delta * jp + k * jr - p.jerk(t)).abs() <= 1e-12 * scale / tf.powi(3));
            // R(t) = t^2 (1 - t/tf)^2 and R = (q - q0 - Δ P) / k.
            assert!((b.r - t * t * (1.0 - t / tf).powi(2)).abs() <= 1e-14 * tf * tf);
        }
    }

    #[test]
    fn exact_end_values() {
        for tf in [0.1, 0.3, 1.0, 7.0, 29.9] {
            let b0 = QuarticBasis::at(0.0, tf);
            let b1 = QuarticBasis::at(tf, tf);
            assert_eq!(
                (b0.p, b0.dp, b0.r, b0.dr, b0.ddr),
                (0.0, 0.0, 0.0, 0.0, 2.0)
            );
            assert_eq!(
                (b1.p, b1.dp, b1.r, b1.dr, b1.ddr),
                (1.0, 0.0, 0.0, 0.0, 2.0)
            );
            assert_eq!(b0.ddp, 0.0);
            assert!((b1.ddp + 12.0 / (tf * tf)).abs() <= 1e-15 / (tf * tf));
        }
    }
}
