//! Kinematics and ground-truth rigid-body dynamics.
//!
//! [`RigidBodyModel`] is the simulator that stands in for the real robot: it produces the
//! identification data and scores planned trajectories by their true energy. It implements
//! `tau = M(q) qdd + C(q, qd) qd + G(q) + armature * qdd + Fv qd + Fc sign(qd)` by the recursive
//! Newton-Euler algorithm (Luh, Walker and Paul 1980) on standard D-H frames, see [`rnea`].
//!
//! The planner and the identifiers see dynamics only through the [`InverseDynamics`] trait, so a
//! plan can be made from the ground truth or from an identified model alike.

pub mod kinematics;
pub mod rnea;

pub use kinematics::{Kinematics, Pose};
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

/// Anything that maps a joint state to joint torques: the ground truth or an identified model.
pub trait InverseDynamics: Send + Sync {
    /// Number of joints.
    fn dof(&self) -> usize;

    /// Joint torques for the state `(q, qd, qdd)`, written into `tau` (all slices of length
    /// [`dof`](Self::dof)). Must not allocate: it is the planner's inner loop.
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]);
}

#[cfg(test)]
mod tests;
