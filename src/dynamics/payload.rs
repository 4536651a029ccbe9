//! A payload carried by the flange: one more rigid body on the last link.
//!
//! A gripped product is a rigid body fixed to the last D-H frame (the flange). Inverse dynamics
//! is linear in the inertial parameters `(m, h = m c, I_o)` of every body ([`super::rnea`]), so
//! the torque of a robot carrying a payload is the torque without it plus the torque of a chain
//! whose links are all massless but the last, which is the payload:
//!
//! ```text
//! tau(q, qd, qdd) = model(q, qd, qdd) + tau_payload(q, qd, qdd)
//! ```
//!
//! `tau_payload` needs only the D-H kinematics and gravity that every robot description has, so
//! an identified model needs no retraining to carry a product, and known dynamics add it the same
//! way ([`WithPayload`]). The identity test merges the payload into the last link by the
//! parallel-axis theorem and compares the two.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::kinematics::DhConst;
use super::rnea::{LinkParams, rnea};
use super::{BatchKind, InverseDynamics, StateBatch};
use crate::field::FieldPath;
use crate::robot::{self, MAX_JOINTS, Robot, RobotError};

/// Largest payload mass accepted, kg: anything larger is a unit mistake for the robots served.
pub const MAX_PAYLOAD_KG: f64 = 10_000.0;

/// A rigid body fixed to the flange (the last D-H frame), SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    /// Mass, kg (0: no payload).
    pub mass_kg: f64,
    /// Centre of mass in the flange frame, m.
    #[serde(default)]
    #[schema(min_items = 3, max_items = 3)]
    pub com_m: [f64; 3],
    /// Inertia about the centre of mass, flange axes: `[Ixx, Iyy, Izz, Ixy, Ixz, Iyz]`, kg*m^2
    /// (all zero for a point mass).
    #[serde(default)]
    #[schema(min_items = 6, max_items = 6)]
    pub inertia_kg_m2: [f64; 6],
}

impl Payload {
    /// Checks the payload like a link: mass in `[0, MAX_PAYLOAD_KG]`, a centre of mass within
    /// reach, and an inertia that is zero (a point mass) or positive-definite with principal
    /// moments that satisfy the triangle inequality.
    ///
    /// # Errors
    /// [`RobotError::Invalid`] naming the field under `path`.
    pub fn validate(&self, path: &FieldPath) -> Result<(), RobotError> {
        let mass = robot::non_negative(path.at("mass_kg"), self.mass_kg)?;
        if mass > MAX_PAYLOAD_KG {
            return Err(RobotError::Invalid {
                field: path.at("mass_kg"),
                reason: format!("must be at most {MAX_PAYLOAD_KG} kg, got {mass}"),
            });
        }
        for (k, c) in self.com_m.iter().enumerate() {
            robot::bounded(path.at("com_m").index(k), *c, robot::MAX_LENGTH_M, "m")?;
        }
        for (k, v) in self.inertia_kg_m2.iter().enumerate() {
            robot::finite(path.at("inertia_kg_m2").index(k), *v)?;
        }
        if self.inertia_kg_m2.iter().any(|v| *v != 0.0) {
            robot::check_inertia(&path.at("inertia_kg_m2"), &self.inertia_com())?;
        }
        Ok(())
    }

    /// The inertia about the centre of mass as a matrix.
    #[must_use]
    pub fn inertia_com(&self) -> Matrix3<f64> {
        let [ixx, iyy, izz, ixy, ixz, iyz] = self.inertia_kg_m2;
        Matrix3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz)
    }

    /// The payload's inertial parameters in the flange frame, in the linear form.
    #[must_use]
    pub fn link_params(&self) -> LinkParams {
        LinkParams::from_com(
            self.mass_kg,
            &Vector3::from(self.com_m),
            &self.inertia_com(),
        )
    }

    /// Whether the payload has no mass (and so no effect).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.mass_kg == 0.0
    }
}

/// A model of the robot plus a payload on its flange (see the module docs).
pub struct WithPayload<'a> {
    inner: &'a dyn InverseDynamics,
    dh: Vec<DhConst>,
    /// Zero for every link but the last, which holds the payload.
    links: Vec<LinkParams>,
    gravity: Vector3<f64>,
}

impl<'a> WithPayload<'a> {
    /// `inner` carrying `payload` on the flange of `robot`'s D-H chain. The payload must have
    /// been validated ([`Payload::validate`]).
    #[must_use]
    pub fn new(inner: &'a dyn InverseDynamics, robot: &Robot, payload: &Payload) -> Self {
        let n = robot.dof();
        let zero = LinkParams {
            mass: 0.0,
            first_moment: Vector3::zeros(),
            inertia_origin: Matrix3::zeros(),
        };
        let mut links = vec![zero; n];
        if let Some(last) = links.last_mut() {
            *last = payload.link_params();
        }
        Self {
            inner,
            dh: robot.joints().iter().map(|j| DhConst::new(&j.dh)).collect(),
            links,
            gravity: robot.gravity(),
        }
    }

    /// The payload's own torque at one state (the second term of the module docs' sum).
    pub fn payload_torque(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        rnea(&self.dh, &self.links, &self.gravity, q, qd, qdd, tau);
    }
}

impl InverseDynamics for WithPayload<'_> {
    fn dof(&self) -> usize {
        self.inner.dof()
    }

    fn domain(&self) -> Option<&dyn super::Domain> {
        self.inner.domain()
    }

    fn physical_away_from_data(&self) -> bool {
        self.inner.physical_away_from_data()
    }

    /// The model's plus the payload's rigid-body inertia.
    fn symmetric_inertia(&self) -> bool {
        self.inner.symmetric_inertia()
    }

    /// The model's: a payload is a rigid body, without friction.
    fn coulomb_friction(&self) -> Option<super::CoulombFriction<'_>> {
        self.inner.coulomb_friction()
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.inner.inverse_dynamics(q, qd, qdd, tau);
        let n = self.dh.len();
        let mut extra = [0.0; MAX_JOINTS];
        self.payload_torque(q, qd, qdd, &mut extra[..n]);
        for (t, e) in tau.iter_mut().zip(&extra[..n]) {
            *t += e;
        }
    }

    /// The inner model's batch (by the evaluation `kind`) plus the payload's.
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.inner.evaluate_batch(kind, states, tau, scratch);
        let (n, len) = (self.dh.len(), states.len());
        let mut state = [[0.0; MAX_JOINTS]; 4];
        for s in 0..len {
            let [a, b, c, t] = &mut state;
            states.state(s, &mut a[..n], &mut b[..n], &mut c[..n]);
            self.payload_torque(&a[..n], &b[..n], &c[..n], &mut t[..n]);
            for i in 0..n {
                tau[i * len + s] += t[i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::RigidBodyModel;
    use crate::robot::Robot;

    fn reference() -> Robot {
        let text = include_str!("../../fixtures/robots/food-robot-6dof.json");
        Robot::from_json(text).unwrap()
    }

    fn payload() -> Payload {
        Payload {
            mass_kg: 2.0,
            com_m: [0.03, -0.02, 0.12],
            inertia_kg_m2: [0.012, 0.010, 0.006, 0.001, -0.0005, 0.0008],
        }
    }

    /// The robot with the payload merged into its last link by the parallel-axis theorem.
    fn merged(robot: &Robot, p: &Payload) -> Robot {
        let mut spec = robot.to_spec();
        let links = &mut spec.known_dynamics.as_mut().unwrap().links;
        let last = links.last_mut().unwrap();
        let (m1, m2) = (last.mass, p.mass_kg);
        let c1 = Vector3::from(last.com);
        let c2 = Vector3::from(p.com_m);
        let m = m1 + m2;
        let c = (c1 * m1 + c2 * m2) / m;
        let [ixx, iyy, izz, ixy, ixz, iyz] = last.inertia;
        let i1 = Matrix3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz);
        let shift = |d: Vector3<f64>| Matrix3::identity() * d.norm_squared() - d * d.transpose();
        let i = i1 + shift(c1 - c) * m1 + p.inertia_com() + shift(c2 - c) * m2;
        last.mass = m;
        last.com = [c.x, c.y, c.z];
        last.inertia = [
            i[(0, 0)],
            i[(1, 1)],
            i[(2, 2)],
            i[(0, 1)],
            i[(0, 2)],
            i[(1, 2)],
        ];
        Robot::from_spec(spec).unwrap()
    }

    #[test]
    fn payload_torque_equals_the_merged_last_link() {
        let robot = reference();
        let p = payload();
        p.validate(&FieldPath::key("payload")).unwrap();
        let plain = RigidBodyModel::new(&robot).unwrap();
        let carrying = WithPayload::new(&plain, &robot, &p);
        let truth = RigidBodyModel::new(&merged(&robot, &p)).unwrap();
        let mut worst = 0.0f64;
        let mut largest = 0.0f64;
        for k in 0..50 {
            let x = k as f64;
            let q: Vec<f64> = (0..6).map(|i| (0.7 * x + 1.3 * i as f64).sin()).collect();
            let qd: Vec<f64> = (0..6).map(|i| 1.5 * (0.3 * x - i as f64).cos()).collect();
            let qdd: Vec<f64> = (0..6)
                .map(|i| 4.0 * (1.1 * x + 0.5 * i as f64).sin())
                .collect();
            let (mut a, mut b) = ([0.0; 6], [0.0; 6]);
            carrying.inverse_dynamics(&q, &qd, &qdd, &mut a);
            truth.torque(&q, &qd, &qdd, &mut b);
            for (x, y) in a.iter().zip(&b) {
                worst = worst.max((x - y).abs());
                largest = largest.max(y.abs());
            }
        }
        assert!(largest > 10.0, "the states load the robot: {largest}");
        assert!(worst < 1e-9, "payload torque differs by {worst} N*m");
    }

    #[test]
    fn the_batch_path_agrees_with_the_single_state_path() {
        let robot = reference();
        let plain = RigidBodyModel::new(&robot).unwrap();
        let carrying = WithPayload::new(&plain, &robot, &payload());
        let len = 7;
        let states: Vec<f64> = (0..6 * len).map(|k| (0.37 * k as f64).sin()).collect();
        let mut batch = vec![0.0; 6 * len];
        let mut scratch = Vec::new();
        let batch_of = StateBatch::new(6, len, &states, &states, &states);
        carrying.inverse_dynamics_batch(batch_of, &mut batch, &mut scratch);
        for s in 0..len {
            let x: Vec<f64> = (0..6).map(|i| states[i * len + s]).collect();
            let mut one = [0.0; 6];
            carrying.inverse_dynamics(&x, &x, &x, &mut one);
            for i in 0..6 {
                assert!((one[i] - batch[i * len + s]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_massless_payload_changes_nothing() {
        let robot = reference();
        let plain = RigidBodyModel::new(&robot).unwrap();
        let none = Payload {
            mass_kg: 0.0,
            com_m: [0.0; 3],
            inertia_kg_m2: [0.0; 6],
        };
        none.validate(&FieldPath::key("payload")).unwrap();
        let carrying = WithPayload::new(&plain, &robot, &none);
        let q = [0.1, -0.4, 0.8, 0.2, -0.3, 0.5];
        let (mut a, mut b) = ([0.0; 6], [0.0; 6]);
        carrying.inverse_dynamics(&q, &q, &q, &mut a);
        plain.inverse_dynamics(&q, &q, &q, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn bad_payloads_are_rejected_with_the_field_named() {
        let at = FieldPath::key("payload");
        let mut p = payload();
        p.mass_kg = -1.0;
        assert!(p.validate(&at).unwrap_err().to_string().contains("mass_kg"));
        let mut p = payload();
        p.mass_kg = f64::NAN;
        assert!(p.validate(&at).is_err());
        let mut p = payload();
        p.inertia_kg_m2 = [0.01, 0.01, 0.05, 0.0, 0.0, 0.0];
        let e = p.validate(&at).unwrap_err().to_string();
        assert!(e.contains("inertia_kg_m2") && e.contains("triangle"), "{e}");
        let mut p = payload();
        p.inertia_kg_m2 = [-0.01, 0.01, 0.01, 0.0, 0.0, 0.0];
        assert!(
            p.validate(&at)
                .unwrap_err()
                .to_string()
                .contains("positive")
        );
        let mut p = payload();
        p.com_m = [0.0, f64::INFINITY, 0.0];
        assert!(p.validate(&at).unwrap_err().to_string().contains("com_m"));
    }
}
