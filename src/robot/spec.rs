//! The robot description document: what clients send and what the fixtures hold.
//!
//! These are plain serde types with no invariants; [`Robot::from_spec`](super::Robot::from_spec)
//! turns one into a validated [`Robot`](super::Robot). Units are SI throughout (m, rad, kg,
//! kg*m^2, s, N*m, V, N*m/A, ohm).
//!
//! They derive `utoipa::ToSchema`, a compile-time schema annotation (no HTTP), so the service's
//! OpenAPI document describes exactly the type the core reads.
//!
//! ```json
//! {
//!   "name": "food-robot-6dof",
//!   "gravity": [0.0, 0.0, -9.81],
//!   "joints": [
//!     {"d_m": 0.0, "a": 0.1172, "alpha": 1.5707963267948966, "offset": 0.0,
//!      "q_min": -0.5235987755982988, "q_max": 1.5707963267948966,
//!      "qd_max": 2.0, "qdd_max": 5.0, "tau_max": 150.0,
//!      "drive": {"voltage": 48.0, "transmission": 0.01, "torque_constant": 0.12}}
//!   ],
//!   "known_dynamics": {
//!     "links": [
//!       {"mass": 6.0, "com": [-0.0586, 0.0, 0.0], "inertia": [0.03, 0.04, 0.035, 0.0, 0.0, 0.0],
//!        "armature": 0.3, "viscous_friction": 1.5, "coulomb_friction": 2.0}
//!     ]
//!   },
//!   "tool": {"position_m": [0.0, 0.0, 0.12], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
//! }
//! ```

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::kinematics::PoseSpec;

/// A robot description as a document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// A human-readable name (the service's ids are separate).
    pub name: String,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Gravity acceleration in the base frame, m/s^2. Default `[0, 0, -9.81]`.
    #[serde(default = "default_gravity")]
    #[schema(min_items = 3, max_items = 3)]
    pub gravity: [f64; 3],
    /// One entry per joint, base to tip.
    pub joints: Vec<JointSpec>,
    /// Masses, inertias and friction, when known (a simulator); absent in the paper's case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub known_dynamics: Option<KnownDynamicsSpec>,
    /// The tool centre point (TCP) relative to the flange (the last D-H frame), in the
    /// flange's frame: position, m, and unit quaternion `[w, x, y, z]`. Absent: the TCP is the
    /// flange. Poses given to and returned by `fk` and `ik` are the TCP's, in the base frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<PoseSpec>,
}

fn default_gravity() -> [f64; 3] {
    [0.0, 0.0, -9.81]
}

/// One revolute joint: its standard (distal) D-H row, limits and drive.
///
/// `T_i = Rz(q_i + offset) Tz(d) Tx(a) Rx(alpha)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JointSpec {
    /// Optional joint name (default `j1`, `j2`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Link offset along z_{i-1}, m. Documents used to call it `d`, which is still read
    /// (deprecated: it will stop being read in the next release); they are written `d_m`.
    #[serde(rename = "d_m", alias = "d")]
    pub d: f64,
    /// Link length along x_i, m.
    pub a: f64,
    /// Link twist about x_i, rad.
    pub alpha: f64,
    /// Constant added to the joint angle, rad.
    #[serde(default)]
    pub offset: f64,
    /// Lower position limit, rad.
    pub q_min: f64,
    /// Upper position limit, rad.
    pub q_max: f64,
    /// Velocity rating, rad/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qd_max: Option<f64>,
    /// Acceleration rating, rad/s^2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qdd_max: Option<f64>,
    /// Jerk rating, rad/s^3 (enforced on plans exactly like the other ratings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jerk_max: Option<f64>,
    /// Torque rating at the joint, N*m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau_max: Option<f64>,
    /// The drive's power-model constants.
    pub drive: DriveSpec,
}

/// The paper's power-model constants of one drive, `p = U D tau / K` (2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DriveSpec {
    /// Supply voltage `U`, V.
    pub voltage: f64,
    /// Transmission coefficient `D` (motor torque = D * joint torque, i.e. 1 / gear ratio).
    pub transmission: f64,
    /// Motor torque constant `K`, N*m/A.
    pub torque_constant: f64,
    /// Winding resistance, ohm (for the electrical energy model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resistance: Option<f64>,
}

/// Known inertial and friction parameters, one entry per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct KnownDynamicsSpec {
    pub links: Vec<LinkSpec>,
}

/// Link i is the body carried by joint i, described in D-H frame i (at its distal end).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    /// Mass, kg.
    pub mass: f64,
    /// Centre of mass in frame i, m.
    #[schema(min_items = 3, max_items = 3)]
    pub com: [f64; 3],
    /// Inertia about the centre of mass, axes of frame i: `[Ixx, Iyy, Izz, Ixy, Ixz, Iyz]`, kg*m^2.
    #[schema(min_items = 6, max_items = 6)]
    pub inertia: [f64; 6],
    /// Rotor inertia reflected to the joint, kg*m^2 (added to M's diagonal).
    #[serde(default)]
    pub armature: f64,
    /// Viscous friction `Fv`, N*m*s/rad.
    #[serde(default)]
    pub viscous_friction: f64,
    /// Coulomb friction `Fc`, N*m.
    #[serde(default)]
    pub coulomb_friction: f64,
}
