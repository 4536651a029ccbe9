//! Forward and inverse kinematics: joint vectors to tool poses and back.
//!
//! # Pose conventions
//!
//! Stated once here and used everywhere (robot documents, the API, the CLI):
//!
//! * a pose is `{"position_m": [x, y, z], "quaternion_wxyz": [w, x, y, z]}`: position in
//!   metres and orientation as a unit quaternion, scalar first;
//! * both are expressed in the **base frame of the D-H chain** (frame 0, in which gravity is
//!   given);
//! * the pose is that of the **tool centre point** (TCP): the robot's optional `tool` is the
//!   transform from the flange (the last D-H frame, frame n) to the TCP, in the flange's frame;
//!   without a tool the TCP is the flange itself;
//! * a quaternion whose norm is 1 within [`QUATERNION_NORM_TOLERANCE`] is accepted and
//!   normalised; `q` and `-q` are the same rotation, and poses are printed with `w >= 0`.
//!
//! So `T_tcp(q) = ^0T_1(q_1) ... ^{n-1}T_n(q_n) T_tool`, with the D-H transforms of
//! [`chain`].
//!
//! # Inverse kinematics
//!
//! [`Arm::ik`] returns every distinct joint vector inside the position limits that puts the TCP
//! at a pose. The reference robot's wrist is not spherical (`a4`, `a5` are not zero), so there
//! is no closed form; the solver is numerical and deterministic (see [`ik`](mod@ik) for the
//! method). It serves 6-joint robots: with fewer joints a pose is generically unreachable, with
//! more the solutions form a continuum.
//!
//! This module is numeric core: no HTTP, no async runtime, no storage.

pub mod chain;
pub mod ik;
mod pose;

use thiserror::Error;

use crate::field::FieldPath;
use crate::robot::Robot;
pub use chain::{Kinematics, Transform};
pub use ik::{IkSettings, IkSolution};
pub use pose::{Pose, PoseSpec, QUATERNION_NORM_TOLERANCE};

/// Why a kinematics call failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum KinematicsError {
    /// An input field is invalid (wrong length, not finite, not a unit quaternion).
    #[error("{field}: {reason}")]
    Invalid { field: FieldPath, reason: String },
    /// The robot is not one the solver serves (inverse kinematics needs 6 joints).
    #[error("{0}")]
    Unsupported(String),
    /// No joint vector inside the limits reaches the pose. `distance_m` and `angle_rad` are the
    /// position and orientation residuals of the closest configuration the solver found
    /// (`closest_q`), the amount by which the pose is missed.
    #[error(
        "the pose is unreachable within the joint limits: the closest configuration found misses \
         it by {distance_m:.6} m and {angle_rad:.6} rad"
    )]
    Unreachable {
        distance_m: f64,
        angle_rad: f64,
        closest_q: Vec<f64>,
    },
}

/// The error of [`ik()`]: the same type as for [`fk()`].
pub type IkError = KinematicsError;

impl KinematicsError {
    pub(crate) fn invalid(field: FieldPath, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field,
            reason: reason.into(),
        }
    }
}

/// A robot's kinematic chain with its tool and position limits, ready for [`fk`](Arm::fk)
/// and [`ik`](Arm::ik) (build it once for many calls).
#[derive(Debug, Clone)]
pub struct Arm {
    chain: Kinematics,
    tool: Transform,
    q_min: Vec<f64>,
    q_max: Vec<f64>,
}

impl Arm {
    pub fn new(robot: &Robot) -> Self {
        let (q_min, q_max) = robot.position_limits();
        Self {
            chain: Kinematics::new(robot),
            tool: robot.tool().to_transform(),
            q_min,
            q_max,
        }
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.chain.dof()
    }

    /// Position limits `(q_min, q_max)`, rad.
    pub fn limits(&self) -> (&[f64], &[f64]) {
        (&self.q_min, &self.q_max)
    }

    /// Checks that `q` has one finite entry per joint; `field` names it in the error. The
    /// position limits are not checked: forward kinematics is defined everywhere.
    pub fn check_q(&self, field: &FieldPath, q: &[f64]) -> Result<(), KinematicsError> {
        if q.len() != self.dof() {
            return Err(KinematicsError::invalid(
                field.clone(),
                format!(
                    "has {} entries, the robot has {} joints",
                    q.len(),
                    self.dof()
                ),
            ));
        }
        if let Some(i) = q.iter().position(|v| !v.is_finite()) {
            return Err(KinematicsError::invalid(
                field.index(i),
                format!("must be a finite number, got {}", q[i]),
            ));
        }
        Ok(())
    }

    /// The TCP pose at joint vector `q` (rad), in the base frame; `q` is named `q` in errors.
    pub fn fk(&self, q: &[f64]) -> Result<Pose, KinematicsError> {
        self.check_q(&FieldPath::key("q"), q)?;
        Ok(Pose::from_transform(&self.tcp(q)))
    }

    /// The TCP transform at a joint vector of the right length (checked by the callers).
    pub(crate) fn tcp(&self, q: &[f64]) -> Transform {
        self.chain.end_effector(q) * self.tool
    }

    pub(crate) fn chain(&self) -> &Kinematics {
        &self.chain
    }

    pub(crate) fn tool(&self) -> &Transform {
        &self.tool
    }
}

/// The TCP pose of `robot` at `q` (see [`Arm::fk`]).
pub fn fk(robot: &Robot, q: &[f64]) -> Result<Pose, KinematicsError> {
    Arm::new(robot).fk(q)
}

/// Every distinct joint vector inside the limits that reaches `pose` (see [`Arm::ik`]).
pub fn ik(
    robot: &Robot,
    pose: &Pose,
    seed: Option<&[f64]>,
    settings: &IkSettings,
) -> Result<Vec<IkSolution>, IkError> {
    Arm::new(robot).ik(pose, seed, settings)
}

#[cfg(test)]
mod tests;
