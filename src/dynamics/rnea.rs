//! Recursive Newton-Euler inverse dynamics on standard (distal) D-H frames.
//!
//! Every quantity of link i is expressed in its own frame i (Luh, Walker and Paul 1980). With
//! `R_i = ^{i-1}R_i = Rz(q_i + offset_i) Rx(alpha_i)`, `z = [0, 0, 1]` and
//! `p*_i = [a_i, d_i sin(alpha_i), d_i cos(alpha_i)]` (origin of frame i from frame i-1, in frame i):
//!
//! ```text
//! forward  w_i   = R_i^T (w_{i-1} + z qd_i)
//!          wd_i  = R_i^T (wd_{i-1} + z qdd_i + w_{i-1} x z qd_i)
//!          a_i   = R_i^T a_{i-1} + wd_i x p*_i + w_i x (w_i x p*_i)          a_0 = -g
//! wrench   F_i   = m_i a_i + wd_i x h_i + w_i x (w_i x h_i)                   h_i = m_i c_i
//!          N_i   = I_i wd_i + w_i x (I_i w_i) + h_i x a_i                    (about o_i)
//! backward f_i   = F_i + R_{i+1} f_{i+1}
//!          n_i   = N_i + R_{i+1} n_{i+1} + p*_i x f_i                        (about o_{i-1})
//!          tau_i = n_i . (R_i^T z) = n_i . [0, sin(alpha_i), cos(alpha_i)]
//! ```
//!
//! The link parameters enter as `(m, h = m c, I_o)` with `I_o` the inertia about the frame
//! origin, in which inverse dynamics is linear; the physical identifier builds its regressor from
//! that. Armature and friction are added per joint: `armature qdd + Fv qd + Fc sign(qd)`,
//! `sign(0) = 0`.

use nalgebra::{DMatrix, Matrix3, Vector3};

use super::kinematics::{DhConst, Kinematics};
use super::{DynamicsError, InverseDynamics};
use crate::robot::{MAX_JOINTS, Robot};

/// The ten inertial parameters of one link, in frame i, in the form inverse dynamics is linear in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkParams {
    /// Mass `m`, kg.
    pub mass: f64,
    /// First moment `h = m c`, kg*m.
    pub first_moment: Vector3<f64>,
    /// Inertia about the frame origin, `I_o = I_c + m (|c|^2 1 - c c^T)`, kg*m^2.
    pub inertia_origin: Matrix3<f64>,
}

impl LinkParams {
    /// Number of parameters per link in [`to_vec10`](Self::to_vec10) order.
    pub const COUNT: usize = 10;

    /// From mass, centre of mass and inertia about the centre of mass.
    pub fn from_com(mass: f64, com: &Vector3<f64>, inertia_com: &Matrix3<f64>) -> Self {
        let shift = Matrix3::identity() * com.norm_squared() - com * com.transpose();
        Self {
            mass,
            first_moment: com * mass,
            inertia_origin: inertia_com + shift * mass,
        }
    }

    /// Whether every parameter is zero (a link that adds no wrench).
    pub fn is_zero(&self) -> bool {
        self.mass == 0.0
            && self.first_moment.iter().all(|v| *v == 0.0)
            && self.inertia_origin.iter().all(|v| *v == 0.0)
    }

    /// `[Ixx, Ixy, Ixz, Iyy, Iyz, Izz, hx, hy, hz, m]` (about the frame origin).
    pub fn to_vec10(&self) -> [f64; 10] {
        let i = &self.inertia_origin;
        let h = &self.first_moment;
        [
            i[(0, 0)],
            i[(0, 1)],
            i[(0, 2)],
            i[(1, 1)],
            i[(1, 2)],
            i[(2, 2)],
            h.x,
            h.y,
            h.z,
            self.mass,
        ]
    }

    /// The inverse of [`to_vec10`](Self::to_vec10).
    pub fn from_vec10(p: &[f64; 10]) -> Self {
        Self {
            mass: p[9],
            first_moment: Vector3::new(p[6], p[7], p[8]),
            inertia_origin: Matrix3::new(p[0], p[1], p[2], p[1], p[3], p[4], p[2], p[4], p[5]),
        }
    }
}

/// Ground-truth dynamics of a robot with known inertial parameters.
#[derive(Debug, Clone)]
pub struct RigidBodyModel {
    dh: Vec<DhConst>,
    links: Vec<LinkParams>,
    armature: Vec<f64>,
    viscous: Vec<f64>,
    coulomb: Vec<f64>,
    gravity: Vector3<f64>,
    kinematics: Kinematics,
    /// Centres of mass, for the potential energy.
    com: Vec<Vector3<f64>>,
}

#[inline]
fn rot_t(dh: &DhConst, st: f64, ct: f64, v: &Vector3<f64>) -> Vector3<f64> {
    // R^T v with R = Rz(theta) Rx(alpha): first Rz^T, then Rx^T.
    let w0 = ct * v.x + st * v.y;
    let w1 = -st * v.x + ct * v.y;
    let w2 = v.z;
    Vector3::new(
        w0,
        dh.cos_alpha * w1 + dh.sin_alpha * w2,
        -dh.sin_alpha * w1 + dh.cos_alpha * w2,
    )
}

#[inline]
fn rot(dh: &DhConst, st: f64, ct: f64, v: &Vector3<f64>) -> Vector3<f64> {
    // R v = Rz(theta) (Rx(alpha) v).
    let w0 = v.x;
    let w1 = dh.cos_alpha * v.y - dh.sin_alpha * v.z;
    let w2 = dh.sin_alpha * v.y + dh.cos_alpha * v.z;
    Vector3::new(ct * w0 - st * w1, st * w0 + ct * w1, w2)
}

/// The rigid-body part of inverse dynamics for arbitrary link parameters.
///
/// `gravity` is the base-frame gravity vector (pass zero to drop it). No armature or friction.
///
/// # Panics
/// If the slices' lengths differ from `dh.len()` or exceed [`MAX_JOINTS`] (programming errors).
pub(crate) fn rnea(
    dh: &[DhConst],
    links: &[LinkParams],
    gravity: &Vector3<f64>,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    tau: &mut [f64],
) {
    let n = dh.len();
    assert!(n <= MAX_JOINTS && links.len() == n, "robot size");
    assert!(
        q.len() == n && qd.len() == n && qdd.len() == n && tau.len() == n,
        "state size"
    );
    let zero: Vector3<f64> = Vector3::zeros();
    let mut sc = [(0.0, 0.0); MAX_JOINTS];
    let mut force = [zero; MAX_JOINTS];
    let mut moment = [zero; MAX_JOINTS];

    let mut w = zero;
    let mut wd = zero;
    let mut acc = -gravity;
    for i in 0..n {
        let c = &dh[i];
        let (st, ct) = (q[i] + c.offset).sin_cos();
        sc[i] = (st, ct);
        let zqd = Vector3::new(0.0, 0.0, qd[i]);
        let wd_parent = wd + Vector3::new(w.y * qd[i], -w.x * qd[i], qdd[i]);
        let w_parent = w + zqd;
        w = rot_t(c, st, ct, &w_parent);
        wd = rot_t(c, st, ct, &wd_parent);
        acc = rot_t(c, st, ct, &acc) + wd.cross(&c.p_star) + w.cross(&w.cross(&c.p_star));
        let l = &links[i];
        if l.is_zero() {
            // No wrench (a payload's massless links, a regressor's other columns).
            force[i] = zero;
            moment[i] = zero;
            continue;
        }
        let h = &l.first_moment;
        force[i] = acc * l.mass + wd.cross(h) + w.cross(&w.cross(h));
        let iw = l.inertia_origin * w;
        moment[i] = l.inertia_origin * wd + w.cross(&iw) + h.cross(&acc);
    }

    let mut f = zero;
    let mut m = zero;
    for i in (0..n).rev() {
        let c = &dh[i];
        if i + 1 < n {
            let (st, ct) = sc[i + 1];
            f = force[i] + rot(&dh[i + 1], st, ct, &f);
            m = moment[i] + rot(&dh[i + 1], st, ct, &m) + c.p_star.cross(&f);
        } else {
            f = force[i];
            m = moment[i] + c.p_star.cross(&f);
        }
        tau[i] = m.y * c.sin_alpha + m.z * c.cos_alpha;
    }
}

impl RigidBodyModel {
    /// The ground-truth model of a robot with known dynamics.
    pub fn new(robot: &Robot) -> Result<Self, DynamicsError> {
        let links = robot
            .links()
            .ok_or_else(|| DynamicsError::NoKnownDynamics {
                robot: robot.name().to_owned(),
            })?;
        Ok(Self {
            dh: robot.joints().iter().map(|j| DhConst::new(&j.dh)).collect(),
            links: links
                .iter()
                .map(|l| LinkParams::from_com(l.mass, &l.com, &l.inertia))
                .collect(),
            armature: links.iter().map(|l| l.armature).collect(),
            viscous: links.iter().map(|l| l.viscous_friction).collect(),
            coulomb: links.iter().map(|l| l.coulomb_friction).collect(),
            gravity: robot.gravity(),
            kinematics: Kinematics::new(robot),
            com: links.iter().map(|l| l.com).collect(),
        })
    }

    pub fn dof(&self) -> usize {
        self.dh.len()
    }

    /// The link parameters in the linear form.
    pub fn link_params(&self) -> &[LinkParams] {
        &self.links
    }

    /// Base-frame gravity, m/s^2.
    pub fn gravity(&self) -> Vector3<f64> {
        self.gravity
    }

    /// Full joint torque: rigid body, armature and friction.
    pub fn torque(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.rigid_torque(q, qd, qdd, tau);
        for i in 0..self.dof() {
            tau[i] +=
                self.armature[i] * qdd[i] + self.viscous[i] * qd[i] + self.coulomb[i] * sign(qd[i]);
        }
    }

    /// Rigid-body torque `M_rb(q) qdd + C(q, qd) qd + G(q)` (no armature, no friction).
    pub fn rigid_torque(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        rnea(&self.dh, &self.links, &self.gravity, q, qd, qdd, tau);
    }

    /// Friction torque `Fv qd + Fc sign(qd)`.
    pub fn friction_torque(&self, qd: &[f64], tau: &mut [f64]) {
        for i in 0..self.dof() {
            tau[i] = self.viscous[i] * qd[i] + self.coulomb[i] * sign(qd[i]);
        }
    }

    /// Gravity torque `G(q)`.
    pub fn gravity_torque(&self, q: &[f64]) -> Vec<f64> {
        let n = self.dof();
        let zero = vec![0.0; n];
        let mut tau = vec![0.0; n];
        rnea(
            &self.dh,
            &self.links,
            &self.gravity,
            q,
            &zero,
            &zero,
            &mut tau,
        );
        tau
    }

    /// Velocity-product torque `C(q, qd) qd` (Coriolis and centrifugal).
    pub fn velocity_torque(&self, q: &[f64], qd: &[f64]) -> Vec<f64> {
        let n = self.dof();
        let zero = vec![0.0; n];
        let mut tau = vec![0.0; n];
        rnea(
            &self.dh,
            &self.links,
            &Vector3::zeros(),
            q,
            qd,
            &zero,
            &mut tau,
        );
        tau
    }

    /// Joint-space mass matrix `M(q)`, armature on its diagonal.
    ///
    /// Column j is the torque for a unit acceleration of joint j with no velocity and no gravity.
    pub fn mass_matrix(&self, q: &[f64]) -> DMatrix<f64> {
        let n = self.dof();
        let zero = vec![0.0; n];
        let mut unit = vec![0.0; n];
        let mut col = vec![0.0; n];
        let mut m = DMatrix::zeros(n, n);
        for j in 0..n {
            unit[j] = 1.0;
            rnea(
                &self.dh,
                &self.links,
                &Vector3::zeros(),
                q,
                &zero,
                &unit,
                &mut col,
            );
            unit[j] = 0.0;
            for i in 0..n {
                m[(i, j)] = col[i];
            }
            m[(j, j)] += self.armature[j];
        }
        // Symmetric in exact arithmetic; average away round-off.
        (&m + m.transpose()) * 0.5
    }

    /// Potential energy `V(q) = -sum_i m_i g . p_ci(q)`, J (zero at the base origin).
    pub fn potential_energy(&self, q: &[f64]) -> f64 {
        self.kinematics
            .frames(q)
            .iter()
            .zip(&self.links)
            .zip(&self.com)
            .map(|((pose, link), com)| {
                -link.mass
                    * self
                        .gravity
                        .dot(&(pose * nalgebra::Point3::from(*com)).coords)
            })
            .sum()
    }

    /// Kinetic energy `0.5 qd^T M(q) qd`, J (armature included).
    pub fn kinetic_energy(&self, q: &[f64], qd: &[f64]) -> f64 {
        let m = self.mass_matrix(q);
        let v = nalgebra::DVector::from_column_slice(qd);
        0.5 * v.dot(&(&m * &v))
    }

    #[cfg(test)]
    pub(crate) fn dh_for_tests(&self) -> Vec<DhConst> {
        self.dh.clone()
    }

    /// The D-H kinematics of the same robot.
    pub fn kinematics(&self) -> &Kinematics {
        &self.kinematics
    }
}

impl InverseDynamics for RigidBodyModel {
    fn dof(&self) -> usize {
        self.dh.len()
    }

    /// `M(q)`, with the armature on its diagonal.
    fn symmetric_inertia(&self) -> bool {
        true
    }

    /// Each joint's `Fc sign(qd)`.
    fn coulomb_friction(&self) -> Option<super::CoulombFriction<'_>> {
        Some(super::CoulombFriction::Diagonal(&self.coulomb))
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.torque(q, qd, qdd, tau);
    }
}

/// `sign(x)` with `sign(0) = 0`, as friction sees it at rest.
#[inline]
pub fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Computes the regressor columns of the rigid-body dynamics by running RNEA with unit parameter
/// vectors: `tau = Y(q, qd, qdd) p` with `p` the links' [`LinkParams::to_vec10`] stacked.
///
/// Writes an `n x 10n` block row-major into `out`.
pub(crate) fn regressor_rows(
    dh: &[DhConst],
    gravity: &Vector3<f64>,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    out: &mut [f64],
) {
    let n = dh.len();
    let cols = n * LinkParams::COUNT;
    assert_eq!(out.len(), n * cols, "regressor block size");
    let zero = LinkParams::from_vec10(&[0.0; 10]);
    let mut links = vec![zero; n];
    let mut tau = vec![0.0; n];
    for link in 0..n {
        for p in 0..LinkParams::COUNT {
            let mut unit = [0.0; 10];
            unit[p] = 1.0;
            links[link] = LinkParams::from_vec10(&unit);
            rnea(dh, &links, gravity, q, qd, qdd, &mut tau);
            for (i, t) in tau.iter().enumerate() {
                out[i * cols + link * LinkParams::COUNT + p] = *t;
            }
        }
        links[link] = zero;
    }
}
