//! Reversals ramped: a dynamics' Coulomb friction `sign(qd)` replaced by a ramp across a band
//! around zero velocity, for the gradient searches.
//!
//! Coulomb friction `Fc sign(qd)` jumps where a joint reverses, in the known dynamics and in an
//! identified model's friction extension alike. The true energy integral is continuous in the
//! motion (the jump only moves), but a search's rule with fixed nodes sees the energy jump
//! whenever a reversal crosses a node. Measured on the reference robot (README, "Richer
//! trajectory families"): degree-8 refinements from the shipped model, kept inside its data,
//! ran into such steps; forward differences straddling one gave gradients of 5e6 J per unit
//! where the value rose by 16, the line searches failed, and the searches stopped after 33 to
//! 89 of 400 iterations, 2 % to 8 % of true energy above the known dynamics' plans, which the
//! model itself rated lower.
//!
//! [`ReversalRamp`] adds to the torques of a dynamics that declares its Coulomb friction
//! ([`InverseDynamics::coulomb_friction`]) the difference between `ramp(qd_k) = clamp(qd_k /
//! band, -1, 1)` and `sign(qd_k)` times that friction: the torque becomes continuous in the
//! state, equal to the dynamics' own wherever `|qd_k| >= band` and at rest (`ramp(0) =
//! sign(0) = 0`), at no cost beyond the dynamics' own evaluation. A dynamics that declares no
//! Coulomb friction (an MLP, whose friction is whatever its layers learnt) passes through
//! unchanged.
//!
//! The searches only rank and differentiate with it: every plan is scored on the dynamics
//! itself.

use super::{BatchKind, CoulombFriction, Domain, InverseDynamics, StateBatch, sign};
use crate::robot::MAX_JOINTS;

/// See the [module docs](self).
pub struct ReversalRamp<'a> {
    inner: &'a dyn InverseDynamics,
    /// The inner dynamics' declared friction; `None`: nothing to ramp.
    friction: Option<CoulombFriction<'a>>,
    /// Half-width of the band, rad/s (0: no band).
    band: f64,
}

impl<'a> ReversalRamp<'a> {
    /// `inner` with every joint's Coulomb friction ramped across `|qd_k| < band` (rad/s; a
    /// band that is not positive and finite is none).
    pub fn new(inner: &'a dyn InverseDynamics, band: f64) -> Self {
        Self {
            inner,
            friction: inner.coulomb_friction(),
            band: if band.is_finite() && band > 0.0 {
                band
            } else {
                0.0
            },
        }
    }

    /// Adds the ramp's change to the torques of `states` in `tau`.
    fn ramp(&self, states: StateBatch<'_>, tau: &mut [f64]) {
        let Some(friction) = self.friction.filter(|_| self.band > 0.0) else {
            return;
        };
        let (n, len, band) = (states.dof(), states.len(), self.band);
        for k in 0..n {
            // Column k of the friction: the torques joint k's reversal steps.
            let mut column = [0.0; MAX_JOINTS];
            for (i, f) in column[..n].iter_mut().enumerate() {
                *f = friction.coefficient(n, i, k);
            }
            let [_, qd, _] = states.joint(k, 0, len);
            for (s, &v) in qd.iter().enumerate().filter(|(_, v)| v.abs() < band) {
                let change = v / band - sign(v);
                for (i, f) in column[..n].iter().enumerate() {
                    tau[i * len + s] += f * change;
                }
            }
        }
    }
}

impl InverseDynamics for ReversalRamp<'_> {
    fn dof(&self) -> usize {
        self.inner.dof()
    }

    fn domain(&self) -> Option<&dyn Domain> {
        self.inner.domain()
    }

    fn physical_away_from_data(&self) -> bool {
        self.inner.physical_away_from_data()
    }

    /// The ramp depends on the velocities only.
    fn symmetric_inertia(&self) -> bool {
        self.inner.symmetric_inertia()
    }

    /// Ramped already: none left to declare.
    fn coulomb_friction(&self) -> Option<CoulombFriction<'_>> {
        None
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.inner.inverse_dynamics(q, qd, qdd, tau);
        self.ramp(StateBatch::one(q, qd, qdd), tau);
    }

    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.inner.evaluate_batch(kind, states, tau, scratch);
        self.ramp(states, tau);
    }
}
