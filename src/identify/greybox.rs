//! Grey-box identification: the classical linear-in-parameters model on the D-H regressor
//! (rigid bodies, armature, viscous and Coulomb friction; [`super::physical`]) plus the paper's
//! RBF networks fitted to its residual by the same IWOA machinery ([`super::train`]).
//!
//! ```text
//! tau^ = Y(q, qd, qdd) p  +  w(q, qd) RBF(q, qd, qdd)
//! ```
//!
//! The structured part carries what physics knows (and extrapolates like physics); the
//! networks learn what it misses (Stribeck friction, an unmodelled coupling or payload, a
//! drive's nonlinearity). Away from the training data the networks have no evidence, so their
//! contribution is faded out: `w = exp(-(d / width)^2)` with `d` the state's distance beyond the
//! training data's coverage ([`Coverage::distance`], 0 near the data), and `width` chosen on the
//! validation set among a few multiples of the coverage's radius (or no fading at all). Far from
//! the data the grey-box model is the physical model.

use serde::{Deserialize, Serialize};

use super::coverage::Coverage;
use super::physical::PhysicalModel;
use super::rbf::RbfModel;
use super::{IdentifyError, SampleSet, Samples};
use crate::dynamics::{BatchKind, InverseDynamics, StateBatch};
use crate::robot::MAX_JOINTS;

/// Fading of the residual networks away from the data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gate {
    /// The training data's coverage the distance is measured against.
    pub coverage: Coverage,
    /// Distance (dimensionless, see [`Coverage`]) at which the residual is faded to `1/e`.
    pub width: f64,
}

impl Gate {
    /// The residual's weight at `(q, qd)`, in `[0, 1]`.
    pub fn weight(&self, q: &[f64], qd: &[f64]) -> f64 {
        self.of_distance(self.coverage.distance(q, qd))
    }

    /// [`weight`](Self::weight) of every state of `states` into `out` (one per state).
    pub fn weights(&self, states: &StateBatch<'_>, out: &mut [f64]) {
        self.coverage.distances(states, out);
        for w in &mut out[..states.len()] {
            *w = self.of_distance(*w);
        }
    }

    fn of_distance(&self, d: f64) -> f64 {
        if d <= 0.0 {
            1.0
        } else if d.is_finite() {
            (-(d / self.width).powi(2)).exp()
        } else {
            0.0
        }
    }
}

/// A physical model plus RBF networks on its residual.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GreyBoxModel {
    pub physical: PhysicalModel,
    pub residual: RbfModel,
    /// `None`: the residual counts everywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<Gate>,
}

impl GreyBoxModel {
    /// Checks that the parts agree on the joint count and that the gate is sound.
    pub fn validate(&self) -> Result<(), IdentifyError> {
        let n = self.physical.dof();
        if self.residual.dof() != n {
            return Err(IdentifyError::Invalid(format!(
                "grey-box: the physical part has {n} joints, the residual {}",
                self.residual.dof()
            )));
        }
        if let Some(gate) = &self.gate {
            gate.coverage.validate(n)?;
            if !(gate.width.is_finite() && gate.width > 0.0) {
                return Err(IdentifyError::Invalid(
                    "grey-box: gate width must be finite and positive".into(),
                ));
            }
        }
        Ok(())
    }
}

/// `samples` with the torques replaced by the residual `tau - physical(q, qd, qdd)`.
pub fn residual_set(physical: &PhysicalModel, samples: &Samples<'_>) -> SampleSet {
    let n = samples.dof();
    let mut set = SampleSet {
        dof: n,
        ..SampleSet::default()
    };
    let mut tau = vec![0.0; n];
    for s in 0..samples.len() {
        let (q, qd, qdd, measured) = samples.row(s);
        physical.inverse_dynamics(q, qd, qdd, &mut tau);
        set.q.extend_from_slice(q);
        set.qd.extend_from_slice(qd);
        set.qdd.extend_from_slice(qdd);
        set.tau
            .extend(measured.iter().zip(&tau).map(|(m, p)| m - p));
    }
    set
}

impl InverseDynamics for GreyBoxModel {
    fn dof(&self) -> usize {
        self.physical.dof()
    }

    /// The physical model's plus the residual's, weighted by a gate of `(q, qd)` only.
    fn symmetric_inertia(&self) -> bool {
        self.physical.symmetric_inertia() && self.residual.symmetric_inertia()
    }

    /// The physical model's: the residual's friction extension, if it has one, is gated by a
    /// weight of the state and so is no constant matrix; it stays a step.
    fn coulomb_friction(&self) -> Option<crate::dynamics::CoulombFriction<'_>> {
        self.physical.coulomb_friction()
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        let n = self.dof();
        let mut r = [0.0; MAX_JOINTS];
        self.residual.inverse_dynamics(q, qd, qdd, &mut r[..n]);
        self.physical.inverse_dynamics(q, qd, qdd, tau);
        let w = self.gate.as_ref().map_or(1.0, |g| g.weight(q, qd));
        for i in 0..n {
            tau[i] += w * r[i];
        }
    }

    /// The residual network's batch (by the evaluation `kind`: its velocity rows share its
    /// positions' work), gated, plus the physical model's.
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        let (n, len) = (self.dof(), states.len());
        states.check(n, tau);
        self.residual.evaluate_batch(kind, states, tau, scratch);
        // The residual is done with the scratch: it now holds the gate's weights.
        if scratch.len() < len {
            scratch.resize(len, 0.0);
        }
        let weights = &mut scratch[..len];
        match &self.gate {
            Some(g) => g.weights(&states, weights),
            None => weights.fill(1.0),
        }
        let mut state = [[0.0; MAX_JOINTS]; 4];
        for (s, &w) in weights.iter().enumerate() {
            let [sq, sqd, sqdd, st] = &mut state;
            states.state(s, &mut sq[..n], &mut sqd[..n], &mut sqdd[..n]);
            self.physical
                .inverse_dynamics(&sq[..n], &sqd[..n], &sqdd[..n], &mut st[..n]);
            for i in 0..n {
                tau[i * len + s] = st[i] + w * tau[i * len + s];
            }
        }
    }
}
