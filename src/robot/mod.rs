//! The validated robot model.
//!
//! A [`Robot`] is built only from a [`RobotSpec`] document by [`Robot::from_spec`] (or
//! [`Robot::from_json`]), which checks every field, so a `Robot` that exists is valid and no
//! later layer re-checks it. Every rejection names the field (`joints[3].q_max`) and the reason.
//!
//! Kinematics are standard (distal) Denavit-Hartenberg rows, `T_i = Rz(q_i + offset_i) Tz(d_i)
//! Tx(a_i) Rx(alpha_i)`; link i is the body carried by joint i and is described in frame i. The
//! optional `tool` is the pose of the tool centre point in the flange frame (frame n); the pose
//! conventions are stated in [`crate::kinematics`].

pub mod spec;

use std::f64::consts::TAU;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::field::FieldPath;
use crate::kinematics::{KinematicsError, Pose};
pub use spec::{DriveSpec, JointSpec, KnownDynamicsSpec, LinkSpec, RobotSpec};

/// The most joints a robot may have.
pub const MAX_JOINTS: usize = 12;
/// Largest link dimension (|d|, |a|, |com|) accepted, m: anything larger is a unit mistake.
pub const MAX_LENGTH_M: f64 = 50.0;
/// Largest gravity magnitude accepted, m/s^2.
pub const MAX_GRAVITY: f64 = 100.0;

/// The longest joint name, characters.
pub const MAX_JOINT_NAME_CHARS: usize = 64;
/// The longest robot name, characters (after trimming white space).
pub const MAX_NAME_CHARS: usize = 200;
/// The longest robot description, characters.
pub const MAX_DESCRIPTION_CHARS: usize = 4096;

/// Why a robot description was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RobotError {
    /// The document is not valid JSON or does not match the schema.
    #[error("{field}: {reason}")]
    Syntax { field: FieldPath, reason: String },
    /// A field has a value the model cannot accept.
    #[error("{field}: {reason}")]
    Invalid { field: FieldPath, reason: String },
}

impl RobotError {
    /// The offending field.
    pub fn field(&self) -> &FieldPath {
        match self {
            Self::Syntax { field, .. } | Self::Invalid { field, .. } => field,
        }
    }

    fn invalid(field: FieldPath, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field,
            reason: reason.into(),
        }
    }
}

/// One standard D-H row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhRow {
    pub d: f64,
    pub a: f64,
    pub alpha: f64,
    pub offset: f64,
}

/// Limits of one joint; position limits are always present.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub q_min: f64,
    pub q_max: f64,
    pub qd_max: Option<f64>,
    pub qdd_max: Option<f64>,
    pub jerk_max: Option<f64>,
    pub tau_max: Option<f64>,
}

impl JointLimits {
    /// Whether `q` lies within the position limits.
    pub fn contains(&self, q: f64) -> bool {
        q >= self.q_min && q <= self.q_max
    }
}

/// The paper's power-model constants of one drive (2): `p = U D tau / K`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drive {
    /// `U`, V.
    pub voltage: f64,
    /// `D`, motor torque per joint torque.
    pub transmission: f64,
    /// `K`, N*m/A.
    pub torque_constant: f64,
    /// Winding resistance, ohm.
    pub resistance: Option<f64>,
}

impl Drive {
    /// The factor `U D / K` of the paper's energy model, W per N*m.
    pub fn power_factor(&self) -> f64 {
        self.voltage * self.transmission / self.torque_constant
    }
}

/// One joint of a robot.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    pub name: String,
    pub dh: DhRow,
    pub limits: JointLimits,
    pub drive: Drive,
}

/// Inertial and friction parameters of one link and its joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkInertia {
    /// kg.
    pub mass: f64,
    /// Centre of mass in frame i, m.
    pub com: Vector3<f64>,
    /// Inertia about the centre of mass in the axes of frame i, kg*m^2 (symmetric, positive-definite).
    pub inertia: Matrix3<f64>,
    /// Reflected rotor inertia, kg*m^2.
    pub armature: f64,
    /// Viscous friction, N*m*s/rad.
    pub viscous_friction: f64,
    /// Coulomb friction, N*m.
    pub coulomb_friction: f64,
}

/// A validated robot description.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    name: String,
    description: Option<String>,
    gravity: Vector3<f64>,
    joints: Vec<Joint>,
    links: Option<Vec<LinkInertia>>,
    /// The TCP in the flange frame, when the document gives one.
    tool: Option<Pose>,
}

impl Robot {
    /// Parses and validates a JSON robot document.
    pub fn from_json(text: &str) -> Result<Self, RobotError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let spec: RobotSpec = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = FieldPath::parse_dotted(&e.path().to_string());
            RobotError::Syntax {
                field,
                reason: e.into_inner().to_string(),
            }
        })?;
        Self::from_spec(spec)
    }

    /// Validates a robot document.
    pub fn from_spec(spec: RobotSpec) -> Result<Self, RobotError> {
        let name = spec.name.trim().to_owned();
        if name.is_empty() || name.chars().count() > MAX_NAME_CHARS {
            return Err(RobotError::invalid(
                FieldPath::key("name"),
                format!("must be 1 to {MAX_NAME_CHARS} characters"),
            ));
        }
        if let Some(d) = &spec.description
            && d.chars().count() > MAX_DESCRIPTION_CHARS
        {
            return Err(RobotError::invalid(
                FieldPath::key("description"),
                format!("must be at most {MAX_DESCRIPTION_CHARS} characters"),
            ));
        }
        let gravity = Vector3::from(spec.gravity);
        for (i, g) in spec.gravity.iter().enumerate() {
            finite(FieldPath::key("gravity").index(i), *g)?;
        }
        if gravity.norm() > MAX_GRAVITY {
            return Err(RobotError::invalid(
                FieldPath::key("gravity"),
                format!("magnitude {} m/s^2 exceeds {MAX_GRAVITY}", gravity.norm()),
            ));
        }
        let n = spec.joints.len();
        if n == 0 || n > MAX_JOINTS {
            return Err(RobotError::invalid(
                FieldPath::key("joints"),
                format!("a robot has 1 to {MAX_JOINTS} joints, got {n}"),
            ));
        }
        let mut joints = Vec::with_capacity(n);
        for (i, js) in spec.joints.iter().enumerate() {
            let joint = validate_joint(FieldPath::key("joints").index(i), i, js)?;
            if joints.iter().any(|j: &Joint| j.name == joint.name) {
                return Err(RobotError::invalid(
                    FieldPath::key("joints").index(i).at("name"),
                    format!("duplicate joint name {:?}", joint.name),
                ));
            }
            joints.push(joint);
        }
        let links = match &spec.known_dynamics {
            None => None,
            Some(kd) => {
                let path = FieldPath::key("known_dynamics").at("links");
                if kd.links.len() != n {
                    return Err(RobotError::invalid(
                        path,
                        format!(
                            "{} links for {n} joints: give one link per joint",
                            kd.links.len()
                        ),
                    ));
                }
                let mut links = Vec::with_capacity(n);
                for (i, ls) in kd.links.iter().enumerate() {
                    links.push(validate_link(path.index(i), ls)?);
                }
                Some(links)
            }
        };
        let tool = spec
            .tool
            .as_ref()
            .map(|t| validate_tool(&FieldPath::key("tool"), t))
            .transpose()?;
        Ok(Self {
            name,
            description: spec.description,
            gravity,
            joints,
            links,
            tool,
        })
    }

    /// The document this robot was built from (angles in rad).
    pub fn to_spec(&self) -> RobotSpec {
        RobotSpec {
            name: self.name.clone(),
            description: self.description.clone(),
            gravity: self.gravity.into(),
            joints: self
                .joints
                .iter()
                .map(|j| JointSpec {
                    name: Some(j.name.clone()),
                    d: j.dh.d,
                    a: j.dh.a,
                    alpha: j.dh.alpha,
                    offset: j.dh.offset,
                    q_min: j.limits.q_min,
                    q_max: j.limits.q_max,
                    qd_max: j.limits.qd_max,
                    qdd_max: j.limits.qdd_max,
                    jerk_max: j.limits.jerk_max,
                    tau_max: j.limits.tau_max,
                    drive: DriveSpec {
                        voltage: j.drive.voltage,
                        transmission: j.drive.transmission,
                        torque_constant: j.drive.torque_constant,
                        resistance: j.drive.resistance,
                    },
                })
                .collect(),
            known_dynamics: self.links.as_ref().map(|links| KnownDynamicsSpec {
                links: links
                    .iter()
                    .map(|l| LinkSpec {
                        mass: l.mass,
                        com: l.com.into(),
                        inertia: [
                            l.inertia[(0, 0)],
                            l.inertia[(1, 1)],
                            l.inertia[(2, 2)],
                            l.inertia[(0, 1)],
                            l.inertia[(0, 2)],
                            l.inertia[(1, 2)],
                        ],
                        armature: l.armature,
                        viscous_friction: l.viscous_friction,
                        coulomb_friction: l.coulomb_friction,
                    })
                    .collect(),
            }),
            tool: self.tool.map(|t| t.to_spec()),
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn description(&self) -> Option<&str> {
        self.description.as_deref()
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// Gravity acceleration in the base frame, m/s^2.
    pub fn gravity(&self) -> Vector3<f64> {
        self.gravity
    }

    /// Link inertias and friction, when the robot's dynamics are known.
    pub fn links(&self) -> Option<&[LinkInertia]> {
        self.links.as_deref()
    }

    /// The tool centre point in the flange frame (the identity when the document has no
    /// `tool`).
    pub fn tool(&self) -> Pose {
        self.tool.unwrap_or_default()
    }

    /// Whether the robot carries known dynamics (a simulator can run it).
    pub fn has_known_dynamics(&self) -> bool {
        self.links.is_some()
    }

    /// Position limits as two vectors `(q_min, q_max)`.
    pub fn position_limits(&self) -> (Vec<f64>, Vec<f64>) {
        (
            self.joints.iter().map(|j| j.limits.q_min).collect(),
            self.joints.iter().map(|j| j.limits.q_max).collect(),
        )
    }

    /// Checks a joint vector given by a client: its length and that every entry is finite and
    /// within the position limits. `field` names the vector in error messages.
    pub fn check_configuration(&self, field: &FieldPath, q: &[f64]) -> Result<(), RobotError> {
        if q.len() != self.dof() {
            return Err(RobotError::invalid(
                field.clone(),
                format!(
                    "has {} entries, the robot has {} joints",
                    q.len(),
                    self.dof()
                ),
            ));
        }
        for (i, (&qi, j)) in q.iter().zip(&self.joints).enumerate() {
            finite(field.index(i), qi)?;
            if !j.limits.contains(qi) {
                return Err(RobotError::invalid(
                    field.index(i),
                    format!(
                        "{qi} rad is outside joint {}'s limits [{}, {}] rad",
                        j.name, j.limits.q_min, j.limits.q_max
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl Serialize for Robot {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_spec().serialize(s)
    }
}

impl<'de> Deserialize<'de> for Robot {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let spec = RobotSpec::deserialize(d)?;
        Robot::from_spec(spec).map_err(serde::de::Error::custom)
    }
}

pub(crate) fn finite(field: FieldPath, v: f64) -> Result<f64, RobotError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(RobotError::invalid(
            field,
            format!("must be a finite number, got {v}"),
        ))
    }
}

fn positive(field: FieldPath, v: f64) -> Result<f64, RobotError> {
    finite(field.clone(), v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(RobotError::invalid(
            field,
            format!("must be positive, got {v}"),
        ))
    }
}

pub(crate) fn non_negative(field: FieldPath, v: f64) -> Result<f64, RobotError> {
    finite(field.clone(), v)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(RobotError::invalid(
            field,
            format!("must not be negative, got {v}"),
        ))
    }
}

pub(crate) fn bounded(field: FieldPath, v: f64, limit: f64, unit: &str) -> Result<f64, RobotError> {
    finite(field.clone(), v)?;
    if v.abs() <= limit {
        Ok(v)
    } else {
        Err(RobotError::invalid(
            field,
            format!("|{v}| {unit} exceeds the physically meaningful {limit} {unit}"),
        ))
    }
}

fn validate_joint(path: FieldPath, i: usize, js: &JointSpec) -> Result<Joint, RobotError> {
    let name = match &js.name {
        Some(n) if n.trim().is_empty() => {
            return Err(RobotError::invalid(path.at("name"), "must not be empty"));
        }
        Some(n) if n.trim().chars().count() > MAX_JOINT_NAME_CHARS => {
            return Err(RobotError::invalid(
                path.at("name"),
                format!("must be at most {MAX_JOINT_NAME_CHARS} characters"),
            ));
        }
        Some(n) => n.trim().to_owned(),
        None => format!("j{}", i + 1),
    };
    let dh = DhRow {
        d: bounded(path.at("d_m"), js.d, MAX_LENGTH_M, "m")?,
        a: bounded(path.at("a"), js.a, MAX_LENGTH_M, "m")?,
        alpha: bounded(path.at("alpha"), js.alpha, TAU, "rad")?,
        offset: bounded(path.at("offset"), js.offset, TAU, "rad")?,
    };
    let q_min = bounded(path.at("q_min"), js.q_min, TAU, "rad")?;
    let q_max = bounded(path.at("q_max"), js.q_max, TAU, "rad")?;
    if q_min >= q_max {
        return Err(RobotError::invalid(
            path.at("q_max"),
            format!("must be greater than q_min ({q_min} rad), got {q_max} rad"),
        ));
    }
    let opt = |name: &str, v: Option<f64>| v.map(|v| positive(path.at(name), v)).transpose();
    let limits = JointLimits {
        q_min,
        q_max,
        qd_max: opt("qd_max", js.qd_max)?,
        qdd_max: opt("qdd_max", js.qdd_max)?,
        jerk_max: opt("jerk_max", js.jerk_max)?,
        tau_max: opt("tau_max", js.tau_max)?,
    };
    let dp = path.at("drive");
    let drive = Drive {
        voltage: positive(dp.at("voltage"), js.drive.voltage)?,
        transmission: positive(dp.at("transmission"), js.drive.transmission)?,
        torque_constant: positive(dp.at("torque_constant"), js.drive.torque_constant)?,
        resistance: js
            .drive
            .resistance
            .map(|r| non_negative(dp.at("resistance"), r))
            .transpose()?,
    };
    Ok(Joint {
        name,
        dh,
        limits,
        drive,
    })
}

fn validate_tool(path: &FieldPath, spec: &crate::kinematics::PoseSpec) -> Result<Pose, RobotError> {
    for (k, v) in spec.position_m.iter().enumerate() {
        bounded(path.at("position_m").index(k), *v, MAX_LENGTH_M, "m")?;
    }
    Pose::from_spec(spec, path).map_err(|e| match e {
        KinematicsError::Invalid { field, reason } => RobotError::Invalid { field, reason },
        other => RobotError::invalid(path.clone(), other.to_string()),
    })
}

fn validate_link(path: FieldPath, ls: &LinkSpec) -> Result<LinkInertia, RobotError> {
    let mass = positive(path.at("mass"), ls.mass)?;
    for (k, c) in ls.com.iter().enumerate() {
        bounded(path.at("com").index(k), *c, MAX_LENGTH_M, "m")?;
    }
    for (k, v) in ls.inertia.iter().enumerate() {
        finite(path.at("inertia").index(k), *v)?;
    }
    let [ixx, iyy, izz, ixy, ixz, iyz] = ls.inertia;
    let inertia = Matrix3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz);
    check_inertia(&path.at("inertia"), &inertia)?;
    Ok(LinkInertia {
        mass,
        com: Vector3::from(ls.com),
        inertia,
        armature: non_negative(path.at("armature"), ls.armature)?,
        viscous_friction: non_negative(path.at("viscous_friction"), ls.viscous_friction)?,
        coulomb_friction: non_negative(path.at("coulomb_friction"), ls.coulomb_friction)?,
    })
}

/// A rotational inertia about the centre of mass is physical when its principal moments are
/// positive and satisfy the triangle inequality (each at most the sum of the other two).
pub(crate) fn check_inertia(path: &FieldPath, inertia: &Matrix3<f64>) -> Result<(), RobotError> {
    let eig = SymmetricEigen::new(*inertia).eigenvalues;
    let mut p = [eig[0], eig[1], eig[2]];
    p.sort_by(f64::total_cmp);
    let scale = p[2].abs().max(f64::MIN_POSITIVE);
    if p[0] <= 0.0 {
        return Err(RobotError::invalid(
            path.clone(),
            format!(
                "is not positive-definite: principal moments {:.6e}, {:.6e}, {:.6e} kg*m^2",
                p[0], p[1], p[2]
            ),
        ));
    }
    if p[2] > (p[0] + p[1]) * (1.0 + 1e-9) + 1e-12 * scale {
        return Err(RobotError::invalid(
            path.clone(),
            format!(
                "breaks the triangle inequality: largest principal moment {:.6e} exceeds the sum \
                 of the others {:.6e} kg*m^2",
                p[2],
                p[0] + p[1]
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
