//! Forward kinematics of standard (distal) D-H chains.
//!
//! `T_i = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)` maps frame i to frame i-1, so
//! `^0T_i = T_1 T_2 ... T_i` and the flange is frame n (the tool, if any, is applied by
//! [`fk`](super::fk), not here). The dynamics ([`crate::dynamics`]) use the same frames.

use nalgebra::{Matrix3, Translation3, Vector3};

use crate::robot::{DhRow, Robot};

/// A rigid transform: `p_parent = rotation * p_child + translation`.
pub type Transform = nalgebra::IsometryMatrix3<f64>;

/// The D-H constants of one joint, precomputed for the hot loops.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DhConst {
    pub sin_alpha: f64,
    pub cos_alpha: f64,
    pub d: f64,
    pub a: f64,
    pub offset: f64,
    /// Origin of frame i seen from frame i-1, expressed in frame i: `[a, d sin(alpha), d cos(alpha)]`.
    pub p_star: Vector3<f64>,
}

impl DhConst {
    pub fn new(dh: &DhRow) -> Self {
        let (sin_alpha, cos_alpha) = dh.alpha.sin_cos();
        Self {
            sin_alpha,
            cos_alpha,
            d: dh.d,
            a: dh.a,
            offset: dh.offset,
            p_star: Vector3::new(dh.a, dh.d * sin_alpha, dh.d * cos_alpha),
        }
    }

    /// `^{i-1}R_i = Rz(theta) Rx(alpha)` for `theta = q + offset`, given `sin/cos(theta)`.
    #[inline]
    pub fn rotation(&self, st: f64, ct: f64) -> Matrix3<f64> {
        let (sa, ca) = (self.sin_alpha, self.cos_alpha);
        Matrix3::new(ct, -st * ca, st * sa, st, ct * ca, -ct * sa, 0.0, sa, ca)
    }

    /// `^{i-1}T_i` at joint angle `q`.
    pub fn transform(&self, q: f64) -> Transform {
        let (st, ct) = (q + self.offset).sin_cos();
        let r = self.rotation(st, ct);
        Transform::from_parts(
            Translation3::new(self.a * ct, self.a * st, self.d),
            nalgebra::Rotation3::from_matrix_unchecked(r),
        )
    }
}

/// Forward kinematics of a robot's D-H chain (to the flange).
#[derive(Debug, Clone)]
pub struct Kinematics {
    dh: Vec<DhConst>,
}

impl Kinematics {
    pub fn new(robot: &Robot) -> Self {
        Self {
            dh: robot.joints().iter().map(|j| DhConst::new(&j.dh)).collect(),
        }
    }

    pub fn dof(&self) -> usize {
        self.dh.len()
    }

    /// The precomputed D-H constants of joint `i` (0-based).
    pub(crate) fn dh_const(&self, i: usize) -> DhConst {
        self.dh[i]
    }

    /// Poses `^0T_1 .. ^0T_n` of every D-H frame in the base frame.
    ///
    /// # Panics
    /// If `q.len()` differs from the joint count (a programming error: callers check lengths).
    pub fn frames(&self, q: &[f64]) -> Vec<Transform> {
        assert_eq!(q.len(), self.dof(), "joint vector length");
        let mut out = Vec::with_capacity(self.dof());
        let mut t = Transform::identity();
        for (dh, &qi) in self.dh.iter().zip(q) {
            t *= dh.transform(qi);
            out.push(t);
        }
        out
    }

    /// Transform of the end effector (frame n) in the base frame.
    pub fn end_effector(&self, q: &[f64]) -> Transform {
        self.frames(q).pop().unwrap_or_else(Transform::identity)
    }
}
