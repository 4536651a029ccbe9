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
pub mod ramp;
pub mod rnea;

/// The D-H chain's forward kinematics, which live in [`crate::kinematics`].
pub use crate::kinematics::chain as kinematics;
pub use kinematics::{Kinematics, Transform};
pub use payload::{Payload, WithPayload};
pub use ramp::ReversalRamp;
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

    /// [`distance`](Self::distance) of every state of `states` into `out` (one per state; the
    /// accelerations are not read). The default asks state by state; a domain with a faster
    /// batch overrides it with the same values.
    fn distances(&self, states: &StateBatch<'_>, out: &mut [f64]) {
        let n = states.dof();
        let mut state = [[0.0; crate::robot::MAX_JOINTS]; 3];
        for (s, o) in out[..states.len()].iter_mut().enumerate() {
            let [q, qd, qdd] = &mut state;
            states.state(s, &mut q[..n], &mut qd[..n], &mut qdd[..n]);
            *o = self.distance(&q[..n], &qd[..n]);
        }
    }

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

    /// Whether the torque's derivative with respect to the accelerations, `d tau / d qdd`, is a
    /// symmetric matrix at every state: the mass matrix `M(q)` of a rigid-body model (any
    /// inertial parameters, so the linear-in-parameters identifier's too) or the RBF
    /// identifier's `M^`, which is built from its upper triangle. A gradient search then gets
    /// every acceleration derivative at a state from one difference along a direction
    /// (`M^T u = M u`) instead of one per joint. `false` (the default) for models with no such
    /// structure (an MLP's is a general matrix).
    fn symmetric_inertia(&self) -> bool {
        false
    }

    /// The Coulomb friction the torques contain, if the dynamics knows it: `tau_i` holds
    /// `sum_k F_ik sign(qd_k)` ([`CoulombFriction`]). The gradient searches ramp it across a
    /// band around zero velocity ([`ReversalRamp`]), where it jumps. `None` (the default): no
    /// such term is known.
    fn coulomb_friction(&self) -> Option<CoulombFriction<'_>> {
        None
    }

    /// Joint torques for the state `(q, qd, qdd)`, written into `tau` (all slices of length
    /// [`dof`](Self::dof)). Must not allocate: it is the planner's inner loop.
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]);

    /// Joint torques for a batch of states by the evaluation `kind`: the one batch method an
    /// implementation overrides, and the one a wrapper (a payload, a friction ramp, a grey-box
    /// model's residual) forwards, `kind` and all. The three named batch methods below call it
    /// and are not overridden.
    ///
    /// States are a [`StateBatch`] (joint-major, entry `(joint i, state s)` at `i * len + s`);
    /// the torques go into `tau` in the same layout (at least `dof() * len` values). `scratch`
    /// is working memory the implementation may grow; passing the same buffer again makes
    /// repeated calls allocation-free. Results must not depend on `len` or on a state's
    /// position in the batch beyond floating-point reassociation inside one state's sums.
    ///
    /// The default evaluates the states one by one with
    /// [`inverse_dynamics`](Self::inverse_dynamics), whatever the kind. Models whose evaluation
    /// is a sequence of dense products (the RBF identifier) override it to evaluate the whole
    /// batch as matrix products, and use what each kind allows (see [`BatchKind`]).
    ///
    /// # Panics
    ///
    /// If the states are not of this model's joints or `tau` is shorter than theirs (a
    /// caller's bug, as for slices), and (in debug builds) if the rows of a
    /// [`BatchKind::VelocityRows`] do not repeat row 0's positions and accelerations exactly.
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        let _ = (kind, scratch);
        let (n, len) = (self.dof(), states.len());
        states.check(n, tau);
        let mut state = [[0.0; crate::robot::MAX_JOINTS]; 4];
        for s in 0..len {
            let [a, b, c, t] = &mut state;
            states.state(s, &mut a[..n], &mut b[..n], &mut c[..n]);
            self.inverse_dynamics(&a[..n], &b[..n], &c[..n], &mut t[..n]);
            for i in 0..n {
                tau[i * len + s] = t[i];
            }
        }
    }

    /// Joint torques for a batch of states, exactly: [`evaluate_batch`](Self::evaluate_batch)
    /// with [`BatchKind::Plain`].
    fn inverse_dynamics_batch(
        &self,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.evaluate_batch(BatchKind::Plain, states, tau, scratch);
    }

    /// The torques of a batch whose rows repeat the positions and accelerations of the first
    /// (a gradient's velocity differences): [`evaluate_batch`](Self::evaluate_batch) with
    /// [`BatchKind::VelocityRows`].
    fn inverse_dynamics_batch_velocity_rows(
        &self,
        states: StateBatch<'_>,
        rows: VelocityRows,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.evaluate_batch(BatchKind::VelocityRows(rows), states, tau, scratch);
    }

    /// The torques of a batch for ranking candidates in a gradient-free search:
    /// [`evaluate_batch`](Self::evaluate_batch) with [`BatchKind::Ranking`].
    fn inverse_dynamics_batch_ranking(
        &self,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        self.evaluate_batch(BatchKind::Ranking, states, tau, scratch);
    }
}

/// The Coulomb friction of a dynamics ([`InverseDynamics::coulomb_friction`]), N*m: joint
/// `i`'s torque holds `sum_k F_ik sign(qd_k)`.
#[derive(Debug, Clone, Copy)]
pub enum CoulombFriction<'a> {
    /// `F_ii`, one per joint (a rigid-body model's joint friction).
    Diagonal(&'a [f64]),
    /// `F` row-major, `n x n` (the RBF identifier's friction extension).
    Matrix(&'a [f64]),
}

impl CoulombFriction<'_> {
    /// `F_ik` of a dynamics of `n` joints.
    #[inline]
    pub fn coefficient(&self, n: usize, i: usize, k: usize) -> f64 {
        match self {
            Self::Diagonal(d) if i == k => d[i],
            Self::Diagonal(_) => 0.0,
            Self::Matrix(m) => m[i * n + k],
        }
    }
}

/// Rows of a [`StateBatch`] that differ from its first row in their velocities only
/// ([`InverseDynamics::inverse_dynamics_batch_velocity_rows`]): with the batch's states in rows
/// of `group` (state `r * group + m` is row `r`'s `m`-th), every row `r` in `start..end` has
/// the positions and accelerations of row 0, state by state, bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VelocityRows {
    /// States per row.
    pub group: usize,
    /// The first row that repeats row 0 (at least 1).
    pub start: usize,
    /// One past the last.
    pub end: usize,
}

impl VelocityRows {
    /// Whether these rows are a valid description of a batch of `len` states with at least
    /// one repeating row: rows of `group > 0` states, `1 <= start < end`, inside the batch.
    pub fn fits(&self, len: usize) -> bool {
        self.group > 0
            && 1 <= self.start
            && self.start < self.end
            && self.end.checked_mul(self.group).is_some_and(|e| e <= len)
    }

    /// Debug check that `states` hold what these rows claim.
    pub fn debug_check(&self, states: &StateBatch<'_>) {
        if cfg!(debug_assertions) && self.fits(states.len()) {
            let len = states.len();
            for i in 0..states.dof() {
                let [q, _, qdd] = states.joint(i, 0, len);
                for r in self.start..self.end {
                    for m in 0..self.group {
                        let s = r * self.group + m;
                        debug_assert!(
                            q[s].to_bits() == q[m].to_bits()
                                && qdd[s].to_bits() == qdd[m].to_bits(),
                            "velocity rows: state {s} does not repeat state {m}'s q and qdd"
                        );
                    }
                }
            }
        }
    }
}

/// Which evaluation a batch asks for ([`InverseDynamics::evaluate_batch`]). Every kind gives
/// the same torques up to what its own entry allows; an implementation may ignore the kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchKind {
    /// The model's torques, to the last digit: for results, and for objectives that are
    /// differenced.
    Plain,
    /// For ranking candidates in a gradient-free search: an implementation may trade the last
    /// digits and smoothness in the state for speed, so callers never difference it, and they
    /// evaluate their final choice with [`Plain`](Self::Plain). The RBF identifier evaluates in
    /// single precision here, every step (about 1e-4 of `1 + |tau|`, an eighth of its test
    /// error).
    Ranking,
    /// The same torques as [`Plain`](Self::Plain), where some rows of states are known to repeat
    /// the positions and accelerations of the first ([`VelocityRows`]: a gradient's velocity
    /// differences). An implementation whose work is mostly in `q` (the RBF identifier's G and
    /// M networks) does that work once for them.
    VelocityRows(VelocityRows),
}

/// `len` joint states of `dof` joints in joint-major layout: entry `(joint i, state s)` of
/// `q`, `qd` and `qdd` is at `i * len + s` (rad, rad/s, rad/s^2). The input of
/// [`InverseDynamics::inverse_dynamics_batch`]; one state's vectors are the batch of one.
#[derive(Debug, Clone, Copy)]
pub struct StateBatch<'a> {
    dof: usize,
    len: usize,
    q: &'a [f64],
    qd: &'a [f64],
    qdd: &'a [f64],
}

impl<'a> StateBatch<'a> {
    /// # Panics
    ///
    /// If a slice holds fewer than `dof * len` values (a caller's bug, as for slices).
    pub fn new(dof: usize, len: usize, q: &'a [f64], qd: &'a [f64], qdd: &'a [f64]) -> Self {
        let need = dof * len;
        assert!(
            q.len() >= need && qd.len() >= need && qdd.len() >= need,
            "inverse_dynamics_batch: slices shorter than dof * len"
        );
        Self {
            dof,
            len,
            q,
            qd,
            qdd,
        }
    }

    /// One state: its vectors are the batch of one.
    ///
    /// # Panics
    ///
    /// If the three vectors differ in length.
    pub fn one(q: &'a [f64], qd: &'a [f64], qdd: &'a [f64]) -> Self {
        assert!(
            qd.len() == q.len() && qdd.len() == q.len(),
            "inverse_dynamics: q, qd and qdd differ in length"
        );
        Self::new(q.len(), 1, q, qd, qdd)
    }

    /// Number of states.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.dof
    }

    /// Joint `i`'s positions, velocities and accelerations of states `s0 .. s0 + s`.
    pub(crate) fn joint(&self, i: usize, s0: usize, s: usize) -> [&'a [f64]; 3] {
        let r = i * self.len + s0..i * self.len + s0 + s;
        [&self.q[r.clone()], &self.qd[r.clone()], &self.qdd[r]]
    }

    /// State `s`'s vectors into `q`, `qd` and `qdd` (`dof` values each).
    pub fn state(&self, s: usize, q: &mut [f64], qd: &mut [f64], qdd: &mut [f64]) {
        for i in 0..self.dof {
            let at = i * self.len + s;
            (q[i], qd[i], qdd[i]) = (self.q[at], self.qd[at], self.qdd[at]);
        }
    }

    /// Checks that these are states of a model of `dof` joints and that `tau` holds their
    /// torques.
    ///
    /// # Panics
    ///
    /// Otherwise (a caller's bug).
    pub fn check(&self, dof: usize, tau: &[f64]) {
        assert!(
            self.dof == dof && dof <= crate::robot::MAX_JOINTS && tau.len() >= dof * self.len,
            "inverse_dynamics_batch: states of {} joints, tau of {} values, for a model of {dof} joints",
            self.dof,
            tau.len()
        );
    }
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
    fn symmetric_inertia(&self) -> bool {
        (**self).symmetric_inertia()
    }
    fn coulomb_friction(&self) -> Option<CoulombFriction<'_>> {
        (**self).coulomb_friction()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        (**self).inverse_dynamics(q, qd, qdd, tau);
    }
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        (**self).evaluate_batch(kind, states, tau, scratch);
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
    fn symmetric_inertia(&self) -> bool {
        self.0.symmetric_inertia()
    }
    fn coulomb_friction(&self) -> Option<CoulombFriction<'_>> {
        self.0.coulomb_friction()
    }
    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        self.0.inverse_dynamics(q, qd, qdd, tau);
    }
    /// Every kind is the wrapped model's [`BatchKind::Ranking`].
    fn evaluate_batch(
        &self,
        kind: BatchKind,
        states: StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
    ) {
        let _ = kind;
        self.0
            .evaluate_batch(BatchKind::Ranking, states, tau, scratch);
    }
}

#[cfg(test)]
pub(crate) mod tests;
