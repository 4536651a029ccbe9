//! Kinematics and ground-truth rigid-body dynamics.
//!
//! [`RigidBodyModel`] is the simulator that stands in for the real robot: it produces the
//! identification data and scores planned trajectories by their true energy. It implements
//! `tau = M(q) qdd + C(q, qd) qd + G(q) + armature * qdd + Fv qd + Fc sign(qd)` by the recursive
//! Newton-Euler algorithm (Luh, Walker and Paul 1980) on standard D-H frames, see [`rnea`].
//!
//! The planner and the identifiers see dynamics only through the [`InverseDynamics`] trait, so a
//! plan can be made from the ground truth or from an identified model alike.

pub mod payload;
pub mod rnea;

/// The D-H chain's forward kinematics, which live in [`crate::kinematics`].
pub use crate::kinematics::chain as kinematics;
pub use kinematics::{Kinematics, Transform};
pub use payload::{Payload, WithPayload};
pub use rnea::{LinkParams, RigidBodyModel, sign};

use thiserror::Error;

/// Errors of the dynamics layer.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DynamicsError {
    /// The robot description has no masses and inertias.
    #[error("robot {robot:?} has no known dynamics (known_dynamics is absent)")]
    NoKnownDynamics { robot: String },
    /// A vector had the wrong number of entries.
    #[error("{what} has {got} entries, expected {expected}")]
    SizeMismatch {
        what: &'static str,
        got: usize,
        expected: usize,
    },
}

/// A model's domain of validity: how far a state lies outside the region its data covered.
pub trait Domain: Send + Sync {
    /// Dimensionless distance of `(q, qd)` beyond the covered region; 0 inside.
    fn distance(&self, q: &[f64], qd: &[f64]) -> f64;

    /// Per joint the `[min, max]` of `q`, `qd` and `qdd` the model has seen, if it knows them.
    fn ranges(&self) -> Option<DomainRanges<'_>> {
        None
    }
}

/// Per-joint ranges of a model's training data (rad, rad/s, rad/s^2), one `[min, max]` per
/// joint each.
#[derive(Debug, Clone, Copy)]
pub struct DomainRanges<'a> {
    pub q: &'a [[f64; 2]],
    pub qd: &'a [[f64; 2]],
    pub qdd: &'a [[f64; 2]],
}

/// Anything that maps a joint state to joint torques: the ground truth or an identified model.
pub trait InverseDynamics: Send + Sync {
    /// Number of joints.
    fn dof(&self) -> usize;

    /// Where the model can be trusted, if it knows: an identified model's training data
    /// coverage. `None` (the default) for models valid everywhere, such as known dynamics.
    fn domain(&self) -> Option<&dyn Domain> {
        None
    }

    /// Whether the model is a physical model away from its data: a rigid-body model (known
    /// dynamics, the linear-in-parameters identifier) or one that fades to such a model outside
    /// its training data's coverage (the grey-box identifier). `false` for black-box models
    /// (RBF networks, MLPs), whose predictions off the data are extrapolation with nothing to
    /// hold them. The planner's default domain policy keeps plans made from a black-box model
    /// inside its coverage and lets the others leave it.
    fn physical_away_from_data(&self) -> bool {
        true
    }

    /// Joint torques for the state `(q, qd, qdd)`, written into `tau` (all slices of length
    /// [`dof`](Self::dof)). Must not allocate: it is the planner's inner loop.
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]);

    /// Joint torques for a batch of `len` states in joint-major layout: entry `(joint i, state
    /// s)` of `q`, `qd`, `qdd` and `tau` is at `i * len + s` (every slice holds `dof() * len`
    /// values). `scratch` is working memory the implementation may grow; passing the same
    /// buffer again makes repeated calls allocation-free.
    ///
    /// The default evaluates the states one by one. Models whose evaluation is a sequence of
    /// dense products (the RBF identifier) override it to evaluate the whole batch as matrix
    /// products. Results must not depend on `len` or on a state's position in the batch beyond
    /// floating-point reassociation inside one state's sums.
    fn inverse_dynamics_batch(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        let _ = scratch;
        let n = self.dof();
        assert!(
            n <= crate::robot::MAX_JOINTS
                && q.len() >= n * len
                && qd.len() >= n * len
                && qdd.len() >= n * len
                && tau.len() >= n * len,
            "inverse_dynamics_batch: slices shorter than dof * len"
        );
        let mut state = [[0.0; crate::robot::MAX_JOINTS]; 4];
        for s in 0..len {
            for i in 0..n {
                state[0][i] = q[i * len + s];
                state[1][i] = qd[i * len + s];
                state[2][i] = qdd[i * len + s];
            }
            let [a, b, c, t] = &mut state;
            self.inverse_dynamics(&a[..n], &b[..n], &c[..n], &mut t[..n]);
            for i in 0..n {
                tau[i * len + s] = t[i];
            }
        }
    }

    /// The torques of a batch as [`inverse_dynamics_batch`](Self::inverse_dynamics_batch),
    /// for ranking candidates in a gradient-free search: an implementation may trade the last
    /// digits and smoothness in the state for speed, so callers never difference it, and they
    /// evaluate their final choice with `inverse_dynamics_batch`. The RBF identifier evaluates
    /// its Gaussians in single precision here (about 2e-5 of `1 + |tau|`, a hundredth of its
    /// test error); the default is `inverse_dynamics_batch`.
    fn inverse_dynamics_batch_ranking(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.inverse_dynamics_batch(len, q, qd, qdd, tau, scratch);
    }
}

/// A batch of states in the joint-major layout of
/// [`InverseDynamics::inverse_dynamics_batch`], for the helpers of its implementations.
#[derive(Clone, Copy)]
pub(crate) struct StateSlices<'a> {
    pub len: usize,
    pub q: &'a [f64],
    pub qd: &'a [f64],
    pub qdd: &'a [f64],
}

/// A borrowed model is a model (a segment without payload boxes its cycle's model so).
impl<T: InverseDynamics + ?Sized> InverseDynamics for &T {
    fn dof(&self) -> usize {
        (**self).dof()
    }
    fn domain(&self) -> Option<&dyn Domain> {
        (**self).domain()
    }
    fn physical_away_from_data(&self) -> bool {
        (**self).physical_away_from_data()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        (**self).inverse_dynamics(q, qd, qdd, tau);
    }
    fn inverse_dynamics_batch(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        (**self).inverse_dynamics_batch(len, q, qd, qdd, tau, scratch);
    }
    fn inverse_dynamics_batch_ranking(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        (**self).inverse_dynamics_batch_ranking(len, q, qd, qdd, tau, scratch);
    }
}

/// A model whose batches are its ranking evaluations
/// ([`InverseDynamics::inverse_dynamics_batch_ranking`]): for the objective of a
/// gradient-free search, never for one that is differenced or for a final result.
pub struct Ranking<'a>(pub &'a dyn InverseDynamics);

impl InverseDynamics for Ranking<'_> {
    fn dof(&self) -> usize {
        self.0.dof()
    }
    fn domain(&self) -> Option<&dyn Domain> {
        self.0.domain()
    }
    fn physical_away_from_data(&self) -> bool {
        self.0.physical_away_from_data()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.0.inverse_dynamics(q, qd, qdd, tau);
    }
    fn inverse_dynamics_batch(
        &self,
        len: usize,
        q: &[f64],
        qd: &[f64],
        qdd: &[f64],
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.0
            .inverse_dynamics_batch_ranking(len, q, qd, qdd, tau, scratch);
    }
}

#[cfg(test)]
mod tests;
